# ruff: noqa: E501  (a measurement script of a closing note)
"""Train a short run (the 64 px newcomer's ``--size 64 --iterations 1100``) under a variant
of the densification schedule, calibrate and save it; one JSON line with the held-out PSNR.

    python bench/issue12_short_schedule.py CLASS_DIR OUT SIZE ITERATIONS VARIANT

VARIANT: ``default`` (the cpu preset scaled to the run), ``noreset`` (no opacity reset),
``reset1`` (one reset, at a third of the run), ``stopK`` (densify until K % of the run).
OMP_NUM_THREADS sets the torch threads (2 when unset).
"""
import json
import os
import sys
from dataclasses import replace

import torch

from core.io import load_train_views
from core.training import TrainConfig, build_model

torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", 2)))
data, out, size, its, variant = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
cfg = TrainConfig.cpu(size=size, iterations=its)
d = cfg.densify
if variant == "noreset":
    d = replace(d, reset_every=its + 1)
elif variant == "reset1":
    d = replace(d, reset_every=its // 3, stop=min(d.stop, 2 * (its // 3) - 1))
elif variant.startswith("stop"):
    d = replace(d, stop=round(its * int(variant[4:]) / 100))
elif variant != "default":
    raise SystemExit(f"unknown variant {variant}")
cfg = replace(cfg, densify=d)
model = build_model(load_train_views(data, size), cfg)
model.save(out)
t = model.metadata["training"]
print(json.dumps({"variant": variant, "densify": vars(d), "holdout_psnr": t["holdout_psnr"],
                  "gaussians": t["gaussians"], "seconds": t["seconds"],
                  "threshold": model.metadata["calibration"]["image_threshold"]}))
