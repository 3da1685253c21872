# ruff: noqa: E501, E702  (a measurement script of a closing note)
"""Image AUROC of a class at the found poses and at the true cameras, with every test image's
score at both, its rotation error and its mask area:

    python bench/issue12_auroc_at_truth.py MODEL CLASS
"""
import sys
from dataclasses import replace

import torch

from core.anomaly import Detector
from core.evaluation.metrics import image_auroc
from core.geometry.se3 import pose_errors
from core.io.layouts import load_test_items

det = Detector.load(sys.argv[1])
rows = []
for it in load_test_items(sys.argv[2], det.working_size):
    work = det.working_image(it.image)
    query, alpha, _ = det.isolate(work)
    pose, c, _, _ = det.locate_photo(work)
    tp = replace(pose, world_to_cam=torch.linalg.inv(it.camera.cam_to_world.double()).to(pose.world_to_cam))
    ct = det.compare(query, tp, alpha)
    f = float(det.anomaly_map(c, pose).max()); t = float(det.anomaly_map(ct, tp).max())
    rot = pose_errors(torch.linalg.inv(pose.world_to_cam.double()), torch.linalg.inv(tp.world_to_cam.double()))[0]
    rows.append((it.name, it.label, f, t, rot, int(it.mask[0].sum())))
    print(f"{it.name:12s} {it.label} found {f:6.2f} truth {t:6.2f} rot {rot:.4f} area {rows[-1][5]}", flush=True)
lab = [r[1] for r in rows]
print("thr", det.image_threshold, "AUROC found", image_auroc([r[2] for r in rows], lab), "truth", image_auroc([r[3] for r in rows], lab))
