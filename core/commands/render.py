"""``splatpose render MODEL_DIR --transforms FILE.json --size PX --out DIR``: render every
frame of a NeRF-style transforms file, e.g. to compare with held-out images."""

from __future__ import annotations

import argparse
import json
from pathlib import Path, PurePosixPath

import cv2
import numpy as np
import torch

from ..camera import Camera
from ..model import ProductModel
from ..raster import render


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", help="model directory written by `splatpose train`")
    p.add_argument("--transforms", required=True,
                   help="NeRF-style JSON: camera_angle_x, frames[{file_path, transform_matrix}]")
    p.add_argument("--size", type=int, default=128, help="output width and height in pixels")
    p.add_argument("--out", required=True, help="directory for the PNGs")


def frame_stem(file_path: str) -> str:
    """``./test/r_7`` and ``./test/r_7.png`` both give ``r_7``."""
    name = PurePosixPath(file_path.replace("\\", "/")).name
    for ext in (".png", ".jpg", ".jpeg"):
        if name.lower().endswith(ext):
            return name[: -len(ext)]
    return name


def run(args: argparse.Namespace) -> int:
    model = ProductModel.load(args.model)
    meta = json.loads(Path(args.transforms).read_text())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    white = torch.ones(3)
    with torch.no_grad():
        for frame in meta["frames"]:
            cam = Camera.from_nerf(frame["transform_matrix"], meta["camera_angle_x"],
                                   args.size, args.size)
            img = render(model.cloud, cam, white).image.clamp(0, 1)
            arr = (img.permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)
            cv2.imwrite(str(out / f"{frame_stem(frame['file_path'])}.png"),
                        cv2.cvtColor(arr, cv2.COLOR_RGB2BGR))
    print(f"rendered {len(meta['frames'])} frames into {out}")
    return 0
