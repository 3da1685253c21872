# ruff: noqa: E501  (a measurement script of a closing note)
"""Calibrate a copy of a model and detect its class's test images and COUNT good line photos
(as ``bench/issue12_line_normals.py`` draws them), keeping every image's map terms before
weighting, its estimated camera and its pose agreement, so that a change of the map's
weights, blur or image score can be measured offline without locating anything again
(``bench/issue12_term_replay.py``). The poses do not depend on the map: the pose search and
its second looks use the photometric loss and the agreement only.

    python bench/issue12_term_dump.py MODEL CLASS_DIR COUNT OUT_DIR

OUT_DIR gets the calibrated model (``model/``) and ``terms.pt``: ``{"normals": [...],
"pseudo": [...], "test": [...], "line": [...]}``, each entry a dict with ``terms [1+L, S, S]``,
``world_to_cam [4, 4]``, ``agreement``, and ``view`` / ``kind`` / ``area`` (calibration),
``label`` / ``type`` / ``name`` / ``mask`` / ``score`` / ``verdict`` / ``region`` (test and
line: what detection answered, and the silhouette region where a station background was
taken away).
"""
import json
import shutil
import sys
from dataclasses import fields
from pathlib import Path

import numpy as np
import torch

from core.anomaly import Detector
from core.anomaly.agreement import pose_agreement
from core.anomaly.detect import NORMAL_ERROR, STATION_RULES, silhouette_region
from core.io import ProductModel
from core.io.layouts import load_test_items
from core.synth.cameras import random_camera
from core.synth.config import SynthConfig
from core.synth.defects import build_scene
from core.synth.raycast import ray_cast
from core.synth.writer import load_creature, load_look

calibration = sys.modules["core.anomaly.calibrate"]  # the package's name is the function

torch.set_num_threads(2)
model_dir, cls, count, out = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3]), Path(sys.argv[4])
out.mkdir(parents=True, exist_ok=True)
mdir = out / "model"
shutil.rmtree(mdir, ignore_errors=True)
shutil.copytree(model_dir, mdir)
model = ProductModel.load(mdir)
model.metadata.pop("calibration", None)
det = Detector(model)

calls, drawn = [], []
locate = det.locate


def recording_locate(query, *a, **k):
    pose, c, t = locate(query, *a, **k)
    calls.append({"terms": c.terms[0].cpu(), "world_to_cam": pose.world_to_cam.cpu(),
                  "agreement": pose_agreement(c.query, c.rendered)})
    return pose, c, t


draw = calibration.pseudo_defect


def recording_draw(cloud, camera, image, kind, rng):
    pd = draw(cloud, camera, image, kind, rng)
    drawn.append((kind, pd))
    return pd


det.locate, calibration.pseudo_defect = recording_locate, recording_draw
views = det.model.holdout_views or det.model.train_views
cal = calibration.calibrate(det, views)
det.model.save_extra(mdir, NORMAL_ERROR)
det.model.save_metadata(mdir)
n_normals = cal["normals"]
normals = calls[:n_normals]
for e, v in zip(normals, calibration.normal_view_of(len(views), n_normals)):
    e["view"] = v
view_of_draw = [vi for vi in range(len(views)) for _ in calibration.KINDS]
pseudo = []
for (kind, pd), vi in zip(drawn, view_of_draw):
    if pd is not None:
        pseudo.append({"view": vi, "kind": kind, "area": pd.area})
for e, rec in zip(pseudo, calls[n_normals:]):
    e.update(rec)
assert len(calls) == n_normals + len(pseudo), (len(calls), n_normals, len(pseudo))
print(f"calibrated: threshold {det.image_threshold:.4f}", file=sys.stderr, flush=True)


def detected(image):
    """Detection as the line runs it, with the terms kept."""
    work = det.working_image(image)
    pose, c, _, rule = det.locate_photo(work)
    amap = det.anomaly_map(c, pose)  # as Detector.detect scores it
    region = silhouette_region(c.alpha, amap.shape[-1]) if rule in STATION_RULES else None
    score = float((amap if region is None else amap * region).max())
    agreement = pose_agreement(c.query, c.rendered)
    verdict = ("uncertain" if agreement < det.uncertain_below else
               "anomalous" if score > det.effective_thresholds()[0] else "normal")
    return {"terms": c.terms[0].cpu(), "world_to_cam": pose.world_to_cam.cpu(),
            "agreement": agreement, "score": score, "verdict": verdict,
            "region": None if region is None else region.cpu()}


det.locate = locate
test = []
for k, it in enumerate(load_test_items(cls, det.working_size)):
    e = detected(it.image)
    e.update(label=it.label, type=it.defect_type, name=it.name, mask=it.mask[0])
    test.append(e)
    print(f"test {k + 1}: {it.name} {e['score']:.3f} {e['verdict']}", file=sys.stderr, flush=True)

meta = json.loads((cls / "synth.json").read_text())
names = {f.name for f in fields(SynthConfig)}
config = SynthConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in meta["config"].items() if k in names})
scene, look = build_scene(load_creature(cls)), load_look(cls)
rng = np.random.default_rng([meta["seed"], meta["class_index"], 3])
line = []
for i in range(count):
    cam = random_camera(rng, config)
    rgb = np.round(np.clip(ray_cast(scene, cam, config.ss, look).rgb, 0, 1) * 255) / 255
    e = detected(torch.from_numpy(np.ascontiguousarray(rgb)).float().permute(2, 0, 1))
    line.append(e)
    print(f"line {i + 1}: {e['score']:.3f} {e['verdict']}", file=sys.stderr, flush=True)
torch.save({"normals": normals, "pseudo": pseudo, "test": test, "line": line}, out / "terms.pt")
