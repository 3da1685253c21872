"""The model store shared by replicas, and its memory bound: two registries over one
directory see each other's creations, threshold changes and deletions; at most N
detectors stay in memory (least recently used out)."""

from __future__ import annotations

import shutil
import time

import pytest

from service.domain.errors import NotFound
from service.domain.registry import CHECK_S, ModelRegistry


def _copies(trained, root, n: int) -> list[str]:
    src = trained["root"] / "models" / trained["model_id"]
    ids = [f"m{i:03d}" for i in range(n)]
    for mid in ids:
        shutil.copytree(src, root / mid)
    return ids


def test_lru_keeps_at_most_n_detectors(tmp_path, trained):
    ids = _copies(trained, tmp_path, 3)
    reg = ModelRegistry(tmp_path, max_models=2)
    assert reg.scan() == 3
    for mid in ids:
        assert reg.detector(reg.get(mid)) is not None
    assert reg.loaded_ids() == ids[1:] and reg.evictions == 1
    assert reg.get(ids[0]).detector is None  # dropped, reloaded on the next use
    reg.detector(reg.get(ids[1]))  # used: now the most recent
    reg.detector(reg.get(ids[0]))
    assert reg.loaded_ids() == [ids[1], ids[0]] and reg.evictions == 2
    assert 0 < reg.loaded_mb() < 500


def test_memory_bound_in_mib(tmp_path, trained):
    ids = _copies(trained, tmp_path, 3)
    reg = ModelRegistry(tmp_path)
    reg.scan()
    one = reg.get(ids[0])
    reg.detector(one)
    bounded = ModelRegistry(tmp_path, max_mb=1.5 * one.loaded_mb)
    bounded.scan()
    for mid in ids:
        bounded.detector(bounded.get(mid))
    assert bounded.loaded_ids() == [ids[2]]  # two never fit


def test_replicas_see_each_others_changes(tmp_path, trained):
    a, b = ModelRegistry(tmp_path), ModelRegistry(tmp_path)
    a.scan(), b.scan()
    assert b.count() == 0
    (mid,) = _copies(trained, tmp_path, 1)  # written by a worker, or by replica A
    assert b.get(mid).id == mid  # unknown to B a moment ago: read from the store on demand
    assert b.resolve("gear").id == mid
    det_b = b.detector(b.get(mid))
    base = det_b.effective_thresholds()[0]
    entry_a = a.get(mid)
    a.update_thresholds(entry_a, {"image_threshold": 3 * base})
    time.sleep(CHECK_S + 0.05)
    entry_b = b.get(mid)  # checked against the store before use
    assert b.detector(entry_b).effective_thresholds()[0] == pytest.approx(3 * base)
    assert b.thresholds(entry_b)["overridden"]
    a.update_thresholds(entry_a, {"image_threshold": None})  # back to the calibration
    time.sleep(CHECK_S + 0.05)
    assert b.detector(b.get(mid)).effective_thresholds()[0] == pytest.approx(base)
    a.delete(mid)
    time.sleep(CHECK_S + 0.05)
    with pytest.raises(NotFound):
        b.get(mid)
    with pytest.raises(NotFound):
        b.resolve("gear")
    assert b.loaded_ids() == [] and b.count() == 0


def test_refresh_lists_what_others_wrote(tmp_path, trained):
    reg = ModelRegistry(tmp_path)
    reg.scan()
    ids = _copies(trained, tmp_path, 2)
    assert reg.refresh() == {"added": 2, "removed": 0, "changed": 0}
    shutil.rmtree(tmp_path / ids[0])
    assert reg.refresh()["removed"] == 1
    assert [e.id for e in reg.list()] == [ids[1]]
