# ruff: noqa: E501  (a measurement script of a closing note)
"""The best recall any image threshold on a term dump's scores allows (an upper bound for
every calibration rule: the threshold is chosen on the test data itself). Per class, the
recall of the defective test images above the k-th highest of its good images (the good
test images and the dump's line photos, uncertain ones left out), for k = 1, 2, 3: no,
one or two good images above the threshold; then the means per group.

    python bench/issue12_best_recall.py GROUP=DUMP[,DUMP...] [...]
"""
import sys

import numpy as np
import torch

for group in sys.argv[1:]:
    name, dirs = group.split("=", 1)
    rows = []
    for d in dirs.split(","):
        data = torch.load(f"{d}/terms.pt", weights_only=False)
        ok = [e for e in data["test"] + data["line"] if e["verdict"] != "uncertain"]
        goods = sorted(e["score"] for e in ok if not e.get("label"))
        defects = np.array([e["score"] for e in data["test"] if e["label"]])
        rows.append([float(np.mean(defects > goods[-k])) for k in (1, 2, 3)])
        print(f"{name} {d}: {len(goods)} good images; best recall with 0 / 1 / 2 above: " + " / ".join(f"{r:.1%}" for r in rows[-1]))
    m = np.mean(rows, 0)
    print(f"**{name}, mean of {len(rows)}**: best recall with 0 / 1 / 2 good images above: " + " / ".join(f"{r:.1%}" for r in m))
