"""The ``splatpose`` command: every subcommand is a module of :mod:`cli.commands` with
``add_arguments(parser)`` and ``run(args) -> int``; this module wires them up, importing
only the one that runs so that ``splatpose --help`` stays fast.

Errors a user can cause (a missing or malformed file, a bad option) end as one line on
stderr, ``splatpose <command>: error: ...``, and exit code 2; never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from core import __version__

DESCRIPTION = """\
Pose-agnostic 3D anomaly detection with Gaussian splatting (SplatPose).

Learn a product from posed photos of defect-free parts, then inspect new photos of
parts lying in any pose: the pose is found, the defect-free part is rendered there,
and the two are compared. Run the same as an HTTP service with `splatpose serve`.
"""

EPILOG = """\
a first run (about 10 minutes on a 2-core CPU):
  splatpose synth data --classes 1 --size 64          generate a product with defects
  splatpose train data/00Brickling --out brick --size 64
  splatpose detect brick data/00Brickling/test/Missing/0.png
  splatpose eval brick data/00Brickling               AUROC, F1, per defect type
  splatpose demo                                      the whole service end to end

`splatpose COMMAND --help` tells more about each command.
"""

# subcommand -> (module under cli.commands, one-line help), in the order a user meets them
COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("synth", "write procedural MAD-like products with 3D defects"),
    "dataset": ("dataset", "check a MAD-Sim or NeRF-synthetic folder and summarise it"),
    "train": ("train", "train a product model from posed defect-free views"),
    "detect": ("detect", "inspect one image with a model"),
    "eval": ("eval", "detection metrics of a model on a MAD-style test folder"),
    "eval-pose": ("eval_pose", "pose accuracy on test views with known poses"),
    "eval-render": ("eval_render", "PSNR/SSIM of renders at a NeRF split's poses"),
    "render": ("render", "render the frames of a transforms file with a model"),
    "calibrate": ("calibrate", "derive a model's thresholds again from its held-out views"),
    "bench": ("bench", "benchmarks: raster (renderer speed), mad (the MAD-style table)"),
    "serve": ("serve", "run the inspection service (HTTP API)"),
    "worker": ("worker", "run training jobs from the Celery queue (job_engine=celery)"),
    "demo": ("demo", "generate a product, train it through the API, inspect two images"),
}


class UserError(Exception):
    """A problem the user can fix (a file, an option); printed as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    """argparse with its usage errors as one line (``prog: error: message``), exit 2."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def _subparsers(parser: argparse.ArgumentParser):
    return parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                 parser_class=_Parser)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = _Parser(prog="splatpose", description=DESCRIPTION, epilog=EPILOG,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"splatpose {__version__}")
    parser.add_argument("--threads", type=positive_int, default=None,
                        help="torch intra-op threads (default: torch's choice)")
    sub = _subparsers(parser)
    chosen = next((a for a in argv if a in COMMANDS), None)
    if chosen in ("serve", "demo", "worker"):
        # training workers and detections share the cores: OpenMP's default spin-waiting
        # then stalls every multi-threaded torch op (set before torch is imported)
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:  # import only the command that runs
            _module(module).add_arguments(p)
    args = parser.parse_args(argv)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    try:
        return int(_module(COMMANDS[args.command][0]).run(args) or 0)
    except (UserError, ValueError, OSError) as exc:
        # DatasetError, a bad model directory, a missing file: the message names it
        print(f"splatpose {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"splatpose {args.command}: interrupted", file=sys.stderr)
        return 130


def _module(name: str):
    return importlib.import_module(f"cli.commands.{name}")


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.filename and exc.strerror:
        return f"{exc.filename}: {exc.strerror}"
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text


# --- argument types (argparse turns their ValueError into a one-line usage error) -----------
def _int_at_least(minimum: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}, got {value}")
        return value

    return parse


positive_int = _int_at_least(1)  # an integer >= 1
non_negative_int = _int_at_least(0)  # an integer >= 0


def output_file(text: str) -> str:
    """A file to write, whose folder exists."""
    folder = os.path.dirname(os.path.abspath(text))
    if not os.path.isdir(folder):
        raise argparse.ArgumentTypeError(f"{text}: the folder {folder} does not exist")
    return text


def existing_path(text: str) -> str:
    """A file or folder that exists."""
    if not os.path.exists(text):
        raise argparse.ArgumentTypeError(f"{text}: no such file or folder")
    return text


if __name__ == "__main__":
    sys.exit(main())
