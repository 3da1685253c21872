# ruff: noqa: E501  (a measurement script of a closing note)
"""Is an image's score set by its pose or by the model? Per named test image of a class:
the rotation error of the found pose and the image score (the anomaly map's maximum) at the
found pose and at the true camera, against the calibrated image threshold.

    python bench/issue12_score_at_truth.py MODEL CLASS good/7,Stains/3
"""
import sys
from dataclasses import replace

import torch

from core.anomaly import Detector
from core.geometry.se3 import pose_errors
from core.io.layouts import load_test_items

torch.set_num_threads(2)
det = Detector.load(sys.argv[1])
names = sys.argv[3].split(",")
print(f"image threshold {det.image_threshold}")
for it in load_test_items(sys.argv[2], det.working_size):
    if not any(n in it.name for n in names):
        continue
    work = det.working_image(it.image)
    query, alpha, _ = det.isolate(work)
    pose, c, _, _ = det.locate_photo(work)
    true_pose = replace(pose, world_to_cam=torch.linalg.inv(
        it.camera.cam_to_world.double()).to(pose.world_to_cam))
    at_truth = det.compare(query, true_pose, alpha)
    found = float(det.anomaly_map(c, pose).max())
    true = float(det.anomaly_map(at_truth, true_pose).max())
    rot = pose_errors(pose.cam_to_world, it.camera.cam_to_world.double())[0]
    print(f"{it.name:20s} rot {rot:.4f} rad | score at the found pose {found:.3f}, at the true pose {true:.3f}", flush=True)
