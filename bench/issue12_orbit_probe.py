# ruff: noqa: E501  (a measurement script of a closing note)
"""A ranking probe for ``DetectConfig.rgb_orbit`` on a term dump made without it: the RGB
term as the minimum over the render at the dump's pose and at that camera turned +-DELTA
(radians) about its x and y axes through the world origin (``core.geometry.se3.orbits``), the feature terms as they are,
the dump's calibration (weights, field) unchanged. On the test images and the dump's line
photos (drawn again from their random stream): the image AUROC of the test images and the
best recall with 0 / 1 / 2 of the good images above (``bench/issue12_best_recall.py``'s
bound). ``ORBIT_SHIFT`` / ``ORBIT_SUB`` (environment): the turned renders' shift and
sub-pixel steps (default the calibration's).

    python bench/issue12_orbit_probe.py DELTA[,DELTA...] CLASS_DIR:DUMP [...]
"""
import json
import os
import sys
from dataclasses import fields
from pathlib import Path

import numpy as np
import torch

from core.anomaly import Detector
from core.anomaly.score import rgb_error
from core.evaluation.metrics import image_auroc
from core.geometry.se3 import orbits
from core.io.layouts import load_test_items
from core.pose import PoseResult
from core.splat.raster import render
from core.synth.cameras import random_camera
from core.synth.config import SynthConfig
from core.synth.defects import build_scene
from core.synth.raycast import ray_cast
from core.synth.writer import load_creature, load_look

torch.set_num_threads(2)
deltas = [float(x) for x in sys.argv[1].split(",")]
summary = {d: [] for d in [0.0] + deltas}
for arg in sys.argv[2:]:
    cls, dump = arg.split(":")
    cls = Path(cls)
    det = Detector.load(dump + "/model")
    data = torch.load(dump + "/terms.pt", weights_only=False)
    items = {it.name: it for it in load_test_items(cls, det.working_size)}
    meta = json.loads((cls / "synth.json").read_text())
    names = {f.name for f in fields(SynthConfig)}
    config = SynthConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in meta["config"].items() if k in names})
    scene, look = build_scene(load_creature(cls)), load_look(cls)
    rng = np.random.default_rng([meta["seed"], meta["class_index"], 3])
    images = [items[e["name"]].image for e in data["test"]]
    for _ in data["line"]:
        cam = random_camera(rng, config)
        rgb = np.round(np.clip(ray_cast(scene, cam, config.ss, look).rgb, 0, 1) * 255) / 255
        images.append(torch.from_numpy(np.ascontiguousarray(rgb)).float().permute(2, 0, 1))
    entries = data["test"] + data["line"]
    labels = [e.get("label", 0) for e in entries]
    use = [e["verdict"] != "uncertain" for e in entries]
    size = data["test"][0]["terms"].shape[-1]
    scores = {d: [] for d in summary}
    maxdiff = 0.0
    for e, img in zip(entries, images):
        q = det.working_image(img)
        pose = PoseResult(e["world_to_cam"], 0.0, 0, True)
        c = det.compare(q, pose)
        maxdiff = max(maxdiff, float((c.terms[0].cpu() - e["terms"]).abs().max()))
        cam = det.pose_camera(pose)
        for d in summary:
            terms = c.terms.clone()
            if d > 0:
                for wj in orbits(e["world_to_cam"], torch.zeros(3), d):  # about the world origin
                    r = render(det.cloud, cam.with_pose(wj).to(det.device), det.background).image.clamp(0, 1)
                    rj = rgb_error(c.query[None], r[None], size, int(os.environ.get("ORBIT_SHIFT", det.rgb_shift)), int(os.environ.get("ORBIT_SUB", det.rgb_subpixel)))
                    terms[:, :1] = torch.minimum(terms[:, :1], rj.to(terms))
            amap = det.normal_error.normalise(det.combine(terms), cam.to(det.device))
            scores[d].append(float(amap.max()))
    for d in summary:
        s = np.array(scores[d])
        g = np.sort(s[[u and not lab for u, lab in zip(use, labels)]])
        dd = s[[bool(lab) for lab in labels]]
        r = [float(np.mean(dd > g[-k])) for k in (1, 2, 3)]
        summary[d].append([image_auroc(list(s[:len(data['test'])]), labels[:len(data['test'])])] + r)
        print(f"{dump.split('/')[-1]} delta {d}: AUROC(test) {summary[d][-1][0]:.3f}  best recall 0/1/2 of {len(g)} goods above {r[0]:.1%} / {r[1]:.1%} / {r[2]:.1%}   top goods {np.round(g[-3:], 2).tolist()}  (terms max diff {maxdiff:.2g})", flush=True)
for d, rows in summary.items():
    m = np.mean(rows, 0)
    print(f"MEAN delta {d}: AUROC {m[0]:.3f}  best recall 0/1/2 above {m[1]:.1%} / {m[2]:.1%} / {m[3]:.1%}")
