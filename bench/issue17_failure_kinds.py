# ruff: noqa: E501  (a measurement script of a closing note)
"""Which failed poses could a better search fix? Per query with a known camera: the pose the
detection finds (``Detector.locate_photo``), and the pose that the working-size levels reach
from the *true* camera (masked from the first step, as a restart refines:
:func:`core.pose.long_axis.working_size_run`), with the errors, photometric loss and pose
agreement of both. Each query falls in one kind:

- ``ok``: the found pose succeeds (SUCCESS_ROTATION_RAD and SUCCESS_TRANSLATION);
- ``precision``: the found pose is in the truth's basin (within COARSE_HIT_ROTATION_RAD)
  but fails, and refined from the truth the pose fails too: the cost's own optimum next to
  the truth lies outside the bounds (the model and the image do not pin the pose that
  closely at this size), and no search of that cost can be expected to succeed;
- ``choice``: otherwise, where the truth's refinement agrees no better than the found pose,
  so the detector's rule (a look is kept only where it agrees at least as well) would keep
  the wrong pose even if a start reached the right one;
- ``search``: otherwise: the truth's refinement agrees better, so a right answer that the
  choice would take exists, and no start of the search reached it.
``wrong basin`` marks the failures farther than COARSE_HIT_ROTATION_RAD. The last line also
gives the success a search would reach at best: the ``ok`` queries and the ``search`` ones
whose refinement from the truth succeeds.

    python bench/issue17_failure_kinds.py MODEL DATA

DATA: a class directory (MAD layout) or a NeRF scene (its test split). ``LIMIT`` in the
environment: the first images only (spread evenly); OMP_NUM_THREADS: torch threads (2).
"""
import collections
import os
import sys
from pathlib import Path

import torch

from core.anomaly import Detector
from core.anomaly.agreement import pose_agreement
from core.evaluation.evaluate import (
    COARSE_HIT_ROTATION_RAD,
    SUCCESS_ROTATION_RAD,
    SUCCESS_TRANSLATION,
    subset,
)
from core.geometry.se3 import pose_errors
from core.io.layouts import load_nerf_test, load_test_items
from core.pose.lm import refine_lm
from core.pose.long_axis import working_size_run
from core.splat import render

torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", 2)))
det = Detector.load(sys.argv[1])
data = sys.argv[2]
size = det.working_size
items = (load_nerf_test(data, size) if (Path(data) / "transforms_test.json").exists()
         else load_test_items(data, size))
items = subset(items, int(os.environ.get("LIMIT", 0)))
inv = lambda m: torch.linalg.inv(m.double().cpu())  # noqa: E731
ok = lambda e: e[0] < SUCCESS_ROTATION_RAD and e[1] < SUCCESS_TRANSLATION  # noqa: E731
kinds = collections.Counter()
for it in items:
    work = det.working_image(it.image)
    pose, c, _, _ = det.locate_photo(work)
    truth = it.camera.cam_to_world.double()
    found = pose_errors(pose.cam_to_world, truth)
    query = c.query.to(det.cloud.device)
    cam = det.pose_camera(pose)
    config = working_size_run(det.config.refine, max(cam.width, cam.height))
    start = cam.with_pose(torch.linalg.inv(truth).to(cam.world_to_cam))
    r = refine_lm(det.cloud, [start], query, config, det.background)
    from_truth = pose_errors(inv(r.world_to_cam), truth)
    with torch.no_grad():
        shown = render(det.cloud, cam.with_pose(r.world_to_cam), det.background).image
    agree_found, agree_truth = pose_agreement(c.query, c.rendered), pose_agreement(c.query, shown)
    basin = found[0] < COARSE_HIT_ROTATION_RAD
    kind = ("ok" if ok(found) else "precision" if basin and not ok(from_truth)
            else "choice" if agree_truth <= agree_found else "search")
    kinds[kind] += 1
    kinds["wrong basin"] += not basin
    kinds["at best"] += kind == "ok" or (kind == "search" and ok(from_truth))
    print(f"{it.name:22s} {kind:12s} {'' if basin else 'wrong basin':11s} found {found[0]:.4f} rad / {found[1]:.4f}, agreement {agree_found:.3f}, "
          f"loss {pose.loss:.5f} | from the truth {from_truth[0]:.4f} rad / {from_truth[1]:.4f}, "
          f"agreement {agree_truth:.3f}, loss {r.loss:.5f}", flush=True)
print(f"{len(items)} queries:", ", ".join(f"{k} {kinds[k]}" for k in ("ok", "precision", "choice", "search", "wrong basin")),
      f"; success {kinds['ok'] / len(items):.3f}, at best {kinds['at best'] / len(items):.3f}")
