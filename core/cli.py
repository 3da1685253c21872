"""The ``splatpose`` command line. Each subcommand lives next to what it runs; this module
only wires them up, importing each lazily so that ``splatpose --help`` stays fast."""

from __future__ import annotations

import argparse
import importlib
import sys

import torch

# subcommand -> (module that defines ``add_arguments(parser)`` and ``run(args)``, help)
COMMANDS: dict[str, tuple[str, str]] = {
    "bench": ("core.bench", "benchmarks: raster, mad"),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="splatpose", description=__doc__)
    parser.add_argument("--threads", type=int, default=None,
                        help="torch intra-op threads (default: torch's choice)")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        p.set_defaults(_module=module)
        importlib.import_module(module).add_arguments(p)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    return int(importlib.import_module(args._module).run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
