"""``splatpose render MODEL_DIR --transforms FILE.json --out DIR``: render every frame of a
NeRF-style transforms file, e.g. to compare with held-out images."""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from core.io import ProductModel, write_png
from core.io.transforms import frame_camera, frame_stem, read_transforms
from core.splat import render

from ..main import existing_path, positive_int


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", type=existing_path, help="model directory written by `splatpose train`")
    p.add_argument("--transforms", required=True, type=existing_path,
                   help="NeRF-style JSON: camera_angle_x, frames[{file_path, transform_matrix}]")
    p.add_argument("--size", type=positive_int,
                   help="output width in pixels (default: the model's working size)")
    p.add_argument("--out", required=True, help="directory for the PNGs")


def run(args: argparse.Namespace) -> int:
    model = ProductModel.load(args.model)
    working = model.train_views[0].camera
    width = args.size or working.width
    height = max(1, round(working.height * width / working.width))
    angle, frames = read_transforms(Path(args.transforms))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    white = torch.ones(3)
    with torch.no_grad():
        for frame in frames:
            cam = frame_camera(frame, angle, width, height, width, height)
            write_png(out / f"{frame_stem(frame.file_path)}.png",
                      render(model.cloud, cam, white).image)
    print(f"rendered {len(frames)} frames of {width}x{height} px into {out}")
    return 0
