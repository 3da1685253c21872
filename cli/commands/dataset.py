"""``splatpose dataset PATH``: read a dataset folder completely and summarise it."""

from __future__ import annotations

import argparse

import torch

from core.io import detect_layout, load_test_items, load_train_views

from ..main import existing_path, positive_int


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", type=existing_path,
                   help="a dataset folder: MAD-Sim class, NeRF-synthetic scene, or a capture "
                        "(nerfstudio transforms.json, COLMAP sparse model, NeuS)")
    p.add_argument("--size", type=positive_int, default=None, help="resize to this width on load")


def run(args: argparse.Namespace) -> int:
    layout = detect_layout(args.path)
    train = load_train_views(args.path, args.size)
    test = load_test_items(args.path, args.size)
    radii = torch.stack([v.camera.center.norm() for v in train])
    c = train[0].camera
    print(f"{args.path}: {layout} layout, {len(train)} training views "
          f"{c.width}x{c.height}, fov_x {c.fov_x:.4f} rad, camera radius "
          f"{radii.min():.3f}-{radii.max():.3f}")
    counts: dict[str, list[int]] = {}
    for t in test:
        n = counts.setdefault(t.defect_type, [0, 0, 0])
        n[0] += 1
        n[1] += int(t.mask.any())
        n[2] += int(t.camera is not None)
    for k, (n, masked, posed) in counts.items():
        print(f"  test/{k}: {n} images, {masked} with a non-empty mask, {posed} with a pose")
    return 0
