"""``splatpose eval-render MODEL_DIR DATASET_DIR [--split test]``: PSNR and SSIM of renders
at the known poses of a NeRF split (e.g. lego's 200 test views), white background."""

from __future__ import annotations

import argparse

import torch

from core.io import ProductModel, load_nerf_split
from core.io.jsonio import json_text
from core.training import render_quality

from ..main import existing_path, positive_int


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", type=existing_path, help="model directory")
    p.add_argument("dataset", type=existing_path, help="NeRF-synthetic scene folder")
    p.add_argument("--split", default="test")
    p.add_argument("--size", type=positive_int,
                   help="render size (default: the model's working size)")


def run(args: argparse.Namespace) -> int:
    model = ProductModel.load(args.model)
    size = args.size or model.train_views[0].camera.width
    views = load_nerf_split(args.dataset, args.split, size)
    psnr, ssim = render_quality(model.cloud, views, torch.ones(3))
    print(json_text({"split": args.split, "views": len(views), "size": size,
                     "psnr": psnr, "ssim": ssim, "gaussians": len(model.cloud),
                     "train_seconds": model.metadata["training"]["seconds"]}))
    return 0
