# ruff: noqa: E501  (a measurement script of a closing note)
"""Are a thin part's failed poses half-turns of the truth? Per query with a known camera:
the full detection's pose error and agreement; for each failure (rotation error >= 0.1
rad), the part's motion from the truth to the pose found (angle, |cos| of its axis with the
cloud's long / middle / short principal axis, and the share of its translation that a
rotation about the cloud's centroid does not explain), then each half-turn of the found
pose about a principal axis through the centroid (:func:`core.pose.long_axis.turned`),
refined through the masked working-size levels and through the whole pyramid: its error and
photometric loss, against the found pose's loss.

    python bench/issue17_flip_diagnosis.py MODEL CLASS LIMIT
"""
import math
import os
import sys

import torch

from core.anomaly import Detector
from core.anomaly.agreement import pose_agreement
from core.evaluation.evaluate import subset
from core.geometry.se3 import pose_errors, so3_log
from core.io.layouts import load_test_items
from core.pose.lm import refine_lm
from core.pose.long_axis import principal_axes, turned, working_size_run

torch.set_num_threads(int(os.environ.get("T", "2")))
det = Detector.load(sys.argv[1])
items = subset(load_test_items(sys.argv[2], det.working_size), int(sys.argv[3]))
cloud, cfg = det.cloud, det.config.refine
centre, eigval, eigvec = principal_axes(cloud)  # ascending
axes = {"long": eigvec[:, 2], "mid": eigvec[:, 1], "short": eigvec[:, 0]}
print("principal variances (short, mid, long)", [round(float(v), 4) for v in eigval])
inv = lambda m: torch.linalg.inv(m.double().cpu())  # noqa: E731
for it in items:
    query = det.working_image(it.image)
    pose, c, _, _ = det.locate_photo(query)
    truth = it.camera.cam_to_world.double()
    rot, trans = pose_errors(pose.cam_to_world, truth)
    agree = pose_agreement(c.query, c.rendered)
    head = f"{it.name:22s} rot {rot:.4f} trans {trans:.4f} agreement {agree:.3f} (uncertain below {det.uncertain_below:.3f})"
    if rot < 0.1:
        print(head, flush=True)
        continue
    motion = inv(it.camera.world_to_cam) @ pose.world_to_cam.double().cpu()
    omega = so3_log(motion[:3, :3])
    angle = float(omega.norm())
    cos = "/".join(f"{abs(float(omega @ a)) / max(angle, 1e-9):.2f}" for a in axes.values())
    off = float((motion[:3, 3] - (centre - motion[:3, :3] @ centre)).norm())
    print(f"{head} FAILED: motion {angle:.3f} rad, |cos| long/mid/short {cos}, "
          f"unexplained translation {off:.3f}, loss {pose.loss:.5f}", flush=True)
    cam = det.pose_camera(pose)
    full = working_size_run(cfg, max(cam.width, cam.height))
    for name, axis in axes.items():
        start = cam.with_pose(turned(pose.world_to_cam, centre.float(), axis.float(), math.pi))
        out = [f"   half-turn about {name}: start {pose_errors(inv(start.world_to_cam), truth)[0]:.3f} rad"]
        for label, config in (("working levels", full), ("pyramid", cfg)):
            r = refine_lm(cloud, [start], query.to(cloud.device), config, det.background)
            out.append(f"{label} {pose_errors(inv(r.world_to_cam), truth)[0]:.4f} rad, loss {r.loss:.5f}")
        print(" -> ".join(out[:1]) + " -> " + " | ".join(out[1:]), flush=True)
