"""``splatpose synth OUT``: write procedural MAD-like classes (:mod:`core.synth`)."""

from __future__ import annotations

import argparse

from core.synth import SynthConfig, generate

from ..main import UserError, positive_int


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", help="output folder (one MAD-Sim class folder per class)")
    p.add_argument("--classes", type=positive_int, default=3)
    p.add_argument("--preset", choices=["cpu", "gpu"], default="cpu",
                   help="cpu: 128 px, 105 views; gpu: 400 px, 210 views (14 x 15)")
    p.add_argument("--size", type=positive_int, default=None, help="image size in pixels")
    p.add_argument("--train-views", type=positive_int, default=None,
                   help="this many training views (on elevation rings)")
    p.add_argument("--test-per-type", type=positive_int, default=None,
                   help="test images per defect type, and as many good ones")
    p.add_argument("--supersample", type=positive_int, default=None,
                   help="supersamples per axis")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--overwrite", action="store_true", help="replace existing class folders")
    p.add_argument("--kinds", default=None,
                   help="comma-separated creature kinds to draw from: quadruped, biped, bird, "
                        "crawler, and the parts hard for the pose search, bar (thin) and "
                        "totem (near-symmetric); default the four creatures")
    p.add_argument("--plain", action="store_true",
                   help="one colour per part, no surface grain (texture-poor parts)")
    p.add_argument("--background", choices=["white", "texture"], default=None,
                   help="texture: training views on textured backdrops with masks "
                        "(masks/), test views on the station plate background.png")


def run(args: argparse.Namespace) -> int:
    if args.size is not None and args.size < 16:
        raise UserError(f"--size {args.size}: images need at least 16 px per side")
    make = SynthConfig.gpu if args.preset == "gpu" else SynthConfig.cpu
    kinds = tuple(k.strip() for k in args.kinds.split(",") if k.strip()) if args.kinds else None
    config = make(size=args.size, train_views=args.train_views,
                  test_per_type=args.test_per_type, supersample=args.supersample,
                  kinds=kinds, plain=args.plain or None, background=args.background)
    try:
        generate(args.out, args.classes, args.seed, config, args.overwrite,
                 progress=lambda s: print(s, flush=True))
    except (FileExistsError, ValueError) as e:
        raise UserError(str(e)) from None
    return 0
