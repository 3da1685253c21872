# ruff: noqa: E501  (a measurement script of a closing note)
"""Can the image tell a found pose from the truth? Per named test image of a class: the pose
errors, the axis of the rotation error against the cloud's long axis, the part's
displacement in the image (px), and the Cauchy cost of the last refinement level (working
size, no blur) at the found and at the true pose, over all pixels and outside the defect's
ground-truth mask. A found pose that costs less than the truth is the cost's own optimum:
no refinement of that cost can move it to the truth.

    python bench/issue17_pose_observability.py MODEL CLASS good/7,Missing/4
"""
import sys

import torch

from core.anomaly import Detector
from core.evaluation.evaluate import image_displacement_px
from core.geometry.se3 import pose_errors, so3_log
from core.io.layouts import load_test_items
from core.pose.lm import Level, robust_cost
from core.pose.long_axis import long_axis

torch.set_num_threads(2)
det = Detector.load(sys.argv[1])
names = sys.argv[3].split(",")
_, axis = long_axis(det.cloud)
axis = axis.double().cpu()
scale = det.config.refine.robust_scale
for it in load_test_items(sys.argv[2], det.working_size):
    if not any(n in it.name for n in names):
        continue
    pose, c, _, _ = det.locate_photo(det.working_image(it.image))
    truth = it.camera.cam_to_world.double()
    cam = det.pose_camera(pose)
    true_w2c = torch.linalg.inv(truth).to(cam.world_to_cam.dtype)
    rot, trans = pose_errors(pose.cam_to_world, truth)
    w = so3_log(pose.cam_to_world.double()[:3, :3] @ truth[:3, :3].T)  # world-frame error
    about_long = abs(float(w / w.norm().clamp_min(1e-12) @ axis))
    px = image_displacement_px(det.cloud, cam, true_w2c)
    level = Level(det.cloud, cam, c.query.to(det.cloud.device), max(cam.width, cam.height), 0.0,
                  det.background)
    mask = (it.mask[0] > 0).reshape(-1) if it.mask is not None else None
    costs = []
    with torch.no_grad():
        for viewmat in (cam.world_to_cam, true_w2c):
            r = level.residual(viewmat).view(3, -1)
            outside = (robust_cost(r[:, ~mask].reshape(-1), scale) * float((~mask).float().mean())
                       if mask is not None and mask.numel() == r.shape[1] else float("nan"))
            costs.append((robust_cost(r.reshape(-1), scale), outside))
    print(f"{it.name:20s} rot {rot:.4f} rad, trans {trans:.4f}, |cos(error axis, long axis)| {about_long:.3f}, "
          f"{px:.3f} px | cost found {costs[0][0]:.6f} truth {costs[1][0]:.6f} | outside the defect: found {costs[0][1]:.6f} truth {costs[1][1]:.6f}",
          flush=True)
