"""Issue 13: seconds per detection of one source tree, for an interleaved before/after run.

    python bench/issue13_timing.py SRC_TREE MODEL CLASS [N]

imports ``core`` from SRC_TREE (a checkout: ``git worktree add /tmp/before <commit>``),
detects the first N test images of CLASS (after one warm-up) and prints the median seconds
per image as JSON. Run it alternately for the two trees, alone on the machine:

    for r in 1 2 3; do for t in /tmp/before /work/main; do
        python bench/issue13_timing.py $t MODEL CLASS 12; done; done
"""

from __future__ import annotations

import json
import statistics
import sys
import time


def main(tree: str, model: str, dataset: str, n: int = 12) -> None:
    sys.path.insert(0, tree)
    from core.anomaly import Detector
    from core.io import load_test_items

    det = Detector.load(model)
    items = load_test_items(dataset, det.working_size)
    step = max(1, len(items) // n)
    items = items[::step][:n]
    det.detect(items[0].image)  # warm-up
    secs = []
    for it in items:
        t0 = time.perf_counter()
        det.detect(it.image)
        secs.append(time.perf_counter() - t0)
    import core

    print(json.dumps({"tree": tree, "core": core.__file__, "images": len(secs),
                      "median_s": round(statistics.median(secs), 3),
                      "mean_s": round(statistics.fmean(secs), 3)}), flush=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3], *(int(a) for a in sys.argv[4:5]))
