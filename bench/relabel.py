"""Shared by the threshold scripts: a stored evaluation labelled again at another image
threshold (the scores do not depend on it, so nothing is detected again)."""
from core.evaluation.evaluate import verdict_rates


def relabelled_rates(per_image: list, t: float) -> dict:
    """``core.evaluation.verdict_rates`` of ``per_image`` (``[name, score, label]`` rows of
    ``bench/issue12_rgb_shift.py``) with every image whose pose was found labelled again at
    threshold ``t``; uncertain images stay uncertain."""
    labels = [lab if lab == "uncertain" else ("anomalous" if s > t else "normal")
              for _, s, lab in per_image]
    return verdict_rates(labels, [0 if "/good/" in n else 1 for n, _, _ in per_image])
