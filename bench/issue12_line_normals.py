# ruff: noqa: E501  (a measurement script of a closing note)
"""More normals for the image threshold from the line: defect-free photos of the part at
unknown, random poses, scored as detection scores them, next to the held-out views.

For a generated class, COUNT good photos of its intact object are drawn at random poses (its
own camera band, a random stream apart from the test set's: ``default_rng([seed, index, 3])``)
and detected with the calibrated model; their scores go to OUT.json (the field and weights
are the calibration's, so a line photo scores as it would at the line).

    python bench/issue12_line_normals.py MODEL CLASS COUNT OUT.json
"""
import json
import sys
from dataclasses import fields
from pathlib import Path

import numpy as np
import torch

from core.anomaly import Detector
from core.synth.cameras import random_camera
from core.synth.config import SynthConfig
from core.synth.defects import build_scene
from core.synth.raycast import ray_cast
from core.synth.writer import load_creature, load_look

torch.set_num_threads(2)
model, cls, count, out = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
meta = json.loads((cls / "synth.json").read_text())
names = {f.name for f in fields(SynthConfig)}
config = SynthConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in meta["config"].items() if k in names})
scene, look = build_scene(load_creature(cls)), load_look(cls)
rng = np.random.default_rng([meta["seed"], meta["class_index"], 3])
det = Detector.load(model)
rows = []
for i in range(count):
    cam = random_camera(rng, config)
    rgb = np.round(np.clip(ray_cast(scene, cam, config.ss, look).rgb, 0, 1) * 255) / 255  # as a PNG
    image = torch.from_numpy(np.ascontiguousarray(rgb)).float().permute(2, 0, 1)
    r = det.detect(image)
    rows.append({"score": r.score, "verdict": r.label, "agreement": r.pose_agreement})
    print(f"{i + 1}/{count} score {r.score:.3f} {r.label} agreement {r.pose_agreement:.3f}", file=sys.stderr, flush=True)
json.dump(rows, open(out, "w"), indent=1)
