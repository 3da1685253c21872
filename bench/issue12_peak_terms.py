# ruff: noqa: E501, E702  (a measurement script of a closing note)
"""What makes an image's score: the calibrated map's peak split into its terms (RGB, then
each feature layer; the field divides them alike, so they sum to the score), with the raw
map there, the normal-error field and its level.

    python bench/issue12_peak_terms.py MODEL CLASS_DIR IMAGE [IMAGE ...]   (IMAGE: test/good/5.png)
"""
import sys

import torch

from core.anomaly import Detector
from core.anomaly.score import combine_terms
from core.io.images import read_image

torch.set_num_threads(1)
det = Detector.load(sys.argv[1])
w = det.term_weights
for name in sys.argv[3:]:
    img = read_image(f"{sys.argv[2]}/{name}")
    pose, c, _, _ = det.locate_photo(det.working_image(img))
    amap = det.anomaly_map(c, pose)
    idx = int(amap.argmax()); S = amap.shape[-1]; y, x = divmod(idx, S)
    parts = []
    for k in range(c.terms.shape[1]):
        ws = [0.0] * len(w); ws[k] = w[k]
        m = combine_terms(c.terms, ws[0], ws[1:], det.config.blur_sigma)[0]
        if det.normal_error is not None:
            m = det.normal_error.normalise(m, det.pose_camera(pose).to(det.device))
        parts.append(float(m[y, x]))
    raw = det.combine(c.terms)
    f = det.normal_error.at(det.pose_camera(pose).to(det.device), S) if det.normal_error is not None else None
    extra = f" raw {float(raw[y, x]):.3f} rawmax {float(raw.max()):.3f} field {float(f[y, x]):.3f} level {det.normal_error.level:.3f} fieldmed {float(f[raw > 0.1 * raw.max()].median()):.3f}" if f is not None else ""
    print(extra)
    print(f"{name:24s} score {float(amap.max()):6.2f} at ({x},{y}) terms " + " ".join(f"{p:5.2f}" for p in parts), flush=True)
