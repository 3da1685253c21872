import os

from core.io.jsonio import parse_json, shared_mode, write_json_atomic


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
