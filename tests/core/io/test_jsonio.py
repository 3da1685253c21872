import json
import math
import os

import pytest

from core.io.jsonio import json_text, parse_json, shared_mode, write_json_atomic


def test_atomic_json_round_trips_with_the_umask_mode(tmp_path):
    old = os.umask(0o027)
    try:
        write_json_atomic(tmp_path / "sub" / "a.json", {"x": [1, 2]})
        path = tmp_path / "sub" / "a.json"
        assert (path.stat().st_mode & 0o777) == 0o640  # readable by the store's group
        assert shared_mode(directory=True) == 0o750
    finally:
        os.umask(old)
    assert parse_json(path.read_bytes()) == {"x": [1, 2]}
    assert [p.name for p in path.parent.iterdir()] == ["a.json"]  # no temporary left


def test_json_text_writes_an_undefined_figure_as_null():
    # e.g. `eval --json` on a scan with only good views: recall and F1 are undefined
    text = json_text({"recall": math.nan, "per": [math.inf, 0.5, (1, -math.inf)], "n": 3})
    assert json.loads(text, parse_constant=pytest.fail) == {
        "recall": None, "per": [None, 0.5, [1, None]], "n": 3}
