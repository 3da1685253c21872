# ruff: noqa: E501  (a measurement script of a closing note)
"""How a good image's score depends on where the camera looks from, on
``bench/issue12_term_dump.py``'s records: for the good test images and line photos whose
pose was found, the Spearman correlation of the score with the camera's distance in
elevation from ``ELEVATION`` degrees (default 5: side views) and with the angle to the
nearest training view; the median of that angle for them and for the held-out views; the
four highest scores with their elevation and angle.

    python bench/issue12_score_by_view.py DUMP_DIR [...] [--elevation DEG]
"""
import sys

import numpy as np
import torch
from scipy.stats import spearmanr

from core.io import ProductModel

args = sys.argv[1:]
side = 5.0
if "--elevation" in args:
    i = args.index("--elevation")
    side, args = float(args[i + 1]), args[:i] + args[i + 2:]


def direction(camera):
    """Unit direction ``[3]`` from the origin to ``camera``'s centre."""
    c = camera.center.double()
    return c / c.norm()


print(f"| dump | rho(score, elevation off {side:g} deg) | rho(score, angle to nearest training view) | nearest training view, good images / held-out views (median deg) | four highest: score, elevation, nearest |")
print("|---|---|---|---|---|")
for d in args:
    data = torch.load(f"{d}/terms.pt", weights_only=False)
    model = ProductModel.load(f"{d}/model")
    train = torch.stack([direction(v.camera) for v in model.train_views])

    def nearest(u, train=train):
        return float(torch.rad2deg(torch.arccos((train @ u).clamp(-1, 1))).min())

    rows = []
    for e in data["test"] + data["line"]:
        if not e.get("label") and e["verdict"] != "uncertain":
            u = direction(model.train_views[0].camera.with_pose(e["world_to_cam"]))
            rows.append((e["score"], float(torch.rad2deg(torch.asin(u[2]))), nearest(u)))
    score, elevation, angle = map(np.array, zip(*rows))
    held = np.median([nearest(direction(v.camera)) for v in model.holdout_views])
    top = np.argsort(-score)[:4]
    print(f"| {d} | {spearmanr(score, np.abs(elevation - side))[0]:+.2f} | {spearmanr(score, angle)[0]:+.2f} | "
          f"{np.median(angle):.1f} / {held:.1f} | " + "; ".join(f"{score[i]:.2f}, {elevation[i]:+.0f}, {angle[i]:.1f}" for i in top) + " |")
