"""Dump per-image map terms of a model on its class: test items, calibration normals and
pseudo-defects (with the estimated pose ``w2c``), so that image-score variants can be
compared offline."""
import sys

import numpy as np
import torch

from core.anomaly import Detector
from core.anomaly.agreement import pose_agreement
from core.anomaly.calibrate import shifted
from core.anomaly.pseudo import KINDS, pseudo_defect
from core.io.layouts import load_test_items

model_dir, class_dir, out = sys.argv[1:4]
torch.set_num_threads(2)
det = Detector.load(model_dir)
det.apply_calibration({})  # uncalibrated: terms with the config's cosine distance
size = det.working_size
rng = np.random.default_rng(0)

def run(image):
    q = det.working_image(image)
    pose, c, _ = det.locate(q)  # as detection does (exposure corrected, refined again)
    return {"terms": c.terms.half(), "render": c.rendered.half(), "query": c.query.half(),
            "agreement": pose_agreement(c.query, c.rendered), "w2c": pose.world_to_cam}

rec = {"normals": [], "pseudo": [], "test": []}
views = det.model.holdout_views
for v in views:
    rec["normals"].append(run(v.image) | {"shift": False})
    dx, dy = (int(x) for x in rng.integers(-4, 5, 2))
    rec["normals"].append(run(shifted(v.image, dx, dy)) | {"shift": True})
cloud = det.cloud.to("cpu")
for v in views:
    for kind in KINDS:
        pd = pseudo_defect(cloud, v.camera.scaled(*size), v.image, kind, rng)
        if pd is None:
            continue
        rec["pseudo"].append(run(pd.image) | {"kind": kind, "mask": pd.mask, "area": pd.area})
print("calibration done", flush=True)
for it in load_test_items(class_dir, det.working_size):
    rec["test"].append(run(it.image) | {"label": it.label, "type": it.defect_type,
                                        "mask": it.mask[0].bool()})
torch.save(rec, out)
print("saved", out)
