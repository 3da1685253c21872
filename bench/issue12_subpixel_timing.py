# ruff: noqa: E501  (a measurement script of a closing note)
"""Median detection time per image with the RGB error matched in whole pixels and in thirds
(``DetectConfig.rgb_subpixel`` 1 and 3), interleaved per image on one calibrated detector:
the looks of the pose search depend on the pose agreement, not on the map, so both settings
do the same work but the comparison. Every ``STEP``-th test image of the class:

    python bench/issue12_subpixel_timing.py MODEL CLASS [STEP]
"""
import statistics
import sys
import time

import torch

from core.anomaly import Detector
from core.io.layouts import load_test_items

torch.set_num_threads(2)
det = Detector.load(sys.argv[1])
items = load_test_items(sys.argv[2], det.working_size)[::int(sys.argv[3]) if len(sys.argv) > 3 else 4]
seconds = {1: [], 3: []}
for i, it in enumerate(items):
    for k in ((1, 3) if i % 2 == 0 else (3, 1)):
        det.rgb_subpixel = k
        t0 = time.perf_counter()
        det.detect(it.image)
        seconds[k].append(time.perf_counter() - t0)
print({f"rgb_subpixel={k}": f"{statistics.median(v):.3f} s" for k, v in seconds.items()}, len(items), "images")
