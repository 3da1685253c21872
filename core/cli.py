"""The ``splatpose`` command line. Each subcommand lives next to what it runs; this module
only wires them up, importing each lazily so that ``splatpose --help`` stays fast."""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# subcommand -> (module that defines ``add_arguments(parser)`` and ``run(args)``, help)
COMMANDS: dict[str, tuple[str, str]] = {
    "bench": ("core.bench", "benchmarks: raster, mad"),
    "train": ("core.commands.train", "train a product model from posed defect-free views"),
    "render": ("core.commands.render", "render the frames of a transforms file with a model"),
    "calibrate": ("core.commands.calibrate", "derive a model's thresholds again from its held-out views"),
    "eval-render": ("core.commands.eval_render", "PSNR/SSIM of renders at a NeRF split's poses"),
    "eval-pose": ("core.commands.eval_pose", "pose accuracy on test views with known poses"),
    "eval": ("core.commands.eval", "MAD-style detection metrics of a model on a test class"),
    "detect": ("core.commands.detect", "detect anomalies in one image"),
    "synth": ("core.synth", "write procedural MAD-like brick creatures with 3D defects"),
    "dataset": ("core.datasets", "check a MAD-Sim or NeRF-synthetic folder and summarise it"),
    "serve": ("service.serve", "run the inspection service (HTTP API, uvicorn)"),
    "demo": ("service.demo", "generate a product, train it through the API, inspect two images"),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(prog="splatpose", description=__doc__)
    parser.add_argument("--threads", type=int, default=None,
                        help="torch intra-op threads (default: torch's choice)")
    sub = parser.add_subparsers(dest="command", required=True)
    chosen = next((a for a in argv if a in COMMANDS), None)
    if chosen in ("serve", "demo"):
        # training workers and detections share the cores: OpenMP's default spin-waiting
        # then stalls every multi-threaded torch op (set before torch is imported)
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        if name == chosen:  # import only the command that runs
            importlib.import_module(module).add_arguments(p)
    args = parser.parse_args(argv)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    return int(importlib.import_module(COMMANDS[args.command][0]).run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
