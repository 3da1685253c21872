"""Hostile input: every hole an attack found (issue 14), kept as a test. Each answers a 4xx
problem document, never a 500, and reads nothing outside the upload."""

from __future__ import annotations

import io
import json
import re
import zipfile
from pathlib import Path

import numpy as np
import pytest

from service.domain.load import DetectionLoad
from tests.service.helpers import TRAIN, client, image_parts, is_problem, png, transforms_part


def archive(files: dict[str, bytes], method: int = zipfile.ZIP_DEFLATED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", method) as zf:
        for name, data in files.items():
            zf.writestr(name, data)
    return buf.getvalue()


def nerf_archive(synth_class: Path, frames: list[dict], extra: dict | None = None) -> bytes:
    files = {f"scene/train/{p.name}": p.read_bytes()
             for p in sorted((synth_class / "train" / "good").glob("*.png"))}
    files["scene/transforms_train.json"] = json.dumps(
        {"camera_angle_x": 0.69, "frames": frames}).encode()
    files.update(extra or {})
    return archive(files)


def frames_of(synth_class: Path, n: int = 6) -> list[dict]:
    meta = json.loads((synth_class / "transforms.json").read_text())
    return [{"file_path": f"train/{Path(f['file_path']).name}",
             "transform_matrix": f["transform_matrix"]} for f in meta["frames"][:n]]


def post_archive(c, data: bytes, **form):
    return c.post("/models", files={"archive": ("data.zip", data, "application/zip")},
                  data={**TRAIN, **form})


@pytest.mark.parametrize("path", ["/etc/passwd", "../../secret.png", "/proc/self/environ",
                                  "train/\x00.png", "x" * 300 + "/a.png",
                                  "transforms_train.json/a.png"])
def test_archive_file_paths_stay_inside_the_archive(tmp_path, synth_class, path):
    secret = tmp_path / "secret.png"
    secret.write_bytes((synth_class / "train" / "good" / "0.png").read_bytes())
    frames = frames_of(synth_class)
    frames[0]["file_path"] = path
    with client(tmp_path) as c:
        body = is_problem(post_archive(c, nerf_archive(synth_class, frames)), 422)
        assert not re.search(r"\d+ bytes;", body["detail"])  # nothing told of the file
        assert c.get("/jobs").json()["jobs"] == []


def test_a_link_out_of_the_archive_is_not_followed(tmp_path, synth_class):
    """A file_path that resolves through a symlink inside the staged folder to outside."""
    from core.io import DatasetError
    from core.io.transforms import resolve

    outside = tmp_path / "outside.png"
    outside.write_bytes(b"x")
    root = tmp_path / "root"
    root.mkdir()
    (root / "link.png").symlink_to(outside)
    assert resolve(root, "link.png") is None
    with pytest.raises(ValueError):
        resolve(root, "../outside.png")
    assert issubclass(DatasetError, ValueError)


def test_bzip2_and_lzma_zips_are_refused_before_unpacking(tmp_path):
    bomb = archive({"scene/a.bin": b"\0" * 10_000_000}, zipfile.ZIP_BZIP2)
    assert len(bomb) < 2000
    with client(tmp_path) as c:
        body = is_problem(post_archive(c, bomb), 415)
        assert "compression method" in body["detail"]
        is_problem(post_archive(c, archive({"a": b"x"}, zipfile.ZIP_LZMA)), 415)


def test_declared_sizes_are_checked_before_unpacking(tmp_path):
    with client(tmp_path, max_extracted_mb=1) as c:
        big = archive({"scene/a.bin": b"\0" * 3_000_000})
        assert "declares" in is_problem(post_archive(c, big), 413)["detail"]


@pytest.mark.parametrize("where", ["file", "field", "archive"])
def test_deeply_nested_json_is_a_422(tmp_path, synth_class, where):
    deep = "[" * 100_000 + "]" * 100_000
    with client(tmp_path) as c:
        if where == "archive":
            data = nerf_archive(synth_class, frames_of(synth_class))
            data = archive({"scene/transforms_train.json": deep.encode(),
                            "scene/train/0.png": (synth_class / "train/good/0.png").read_bytes()})
            r = post_archive(c, data)
        elif where == "file":
            r = c.post("/models", files=[*image_parts(synth_class), transforms_part(deep.encode())],
                       data=TRAIN)
        else:
            r = c.post("/models", files=image_parts(synth_class),
                       data={**TRAIN, "transforms": '{"frames": [], "x": ' + deep + "}"})
        is_problem(r, 422)


def test_huge_matrix_entries_are_a_422(tmp_path, synth_class):
    frames = frames_of(synth_class)
    frames[1]["transform_matrix"] = [[1e300, 0, 0, 0], [0, 1e300, 0, 0], [0, 0, 1e300, 0],
                                     [0, 0, 0, 1]]
    with client(tmp_path) as c:
        body = is_problem(post_archive(c, nerf_archive(synth_class, frames)), 422)
        assert "transform_matrix" in body["detail"]


def test_size_is_capped_by_the_images_own_size(tmp_path, synth_class):
    with client(tmp_path) as c:
        r = post_archive(c, nerf_archive(synth_class, frames_of(synth_class)), size="4096",
                         product="capped")
        assert r.status_code == 202, r.text
        job = r.json()
        assert job["config"]["size"] == 32  # the images are 32 px wide
        c.post(f"/jobs/{job['id']}/cancel")


def test_loose_contracts_are_tight(tmp_path):
    with client(tmp_path) as c:
        for value in (True, False, "0.5", 1e300, -1.0, 0.0):
            is_problem(c.patch("/models/x", json={"image_threshold": value}), 422)
        is_problem(c.patch("/models/x", json={"sensitivity": "0.5"}), 422)

        def chunks():  # a chunked JSON body (no Content-Length) over the 1 MiB limit
            for _ in range(1200):
                yield b" " * 1024
        r = c.patch("/models/x", content=chunks(), headers={"content-type": "application/json"})
        is_problem(r, 413)
        r = c.options("/models")
        is_problem(r, 405)
        assert r.headers["allow"] == "GET, POST"
        small = png(np.full((12, 40, 3), 200, np.uint8))
        assert "at least 16" in is_problem(
            c.post("/detect", files={"image": ("s.png", small)}, data={"model": "m"}),
            422)["detail"]
        doc = c.get("/openapi.json").json()
        patch = doc["components"]["schemas"]["ModelPatch"]["properties"]["image_threshold"]
        assert "1e-9" in json.dumps(patch) or "minimum" in json.dumps(patch)
        assert "16 px" in json.dumps(doc["paths"]["/detect"])


def test_readiness_with_load_tells_the_truth(tmp_path):
    with client(tmp_path, detect_wait_s=5) as c:
        assert c.get("/v2/health/ready?load=true").status_code == 200
        load: DetectionLoad = c.app.state.detect_load
        load.seconds = 3.0
        load.waiting, load.running = 6, 2  # 6 ahead for 2 slots: about 9 s
        r = c.get("/v2/health/ready?load=true")
        assert r.status_code == 503 and "overloaded" in r.json()["error"]  # the protocol's form
        assert int(r.headers["retry-after"]) >= 9
        assert c.get("/v2/health/ready").status_code == 200  # the plain check: store loaded


def test_expected_wait_follows_the_queue():
    load = DetectionLoad(slots=2, initial_seconds=2.0)
    assert load.expected_wait() == 0.0
    for _ in range(2):
        load.queued()
        load.started()
    assert load.expected_wait() == 2.0  # both slots busy: the next one waits one round
    for _ in range(4):
        load.queued()
    assert load.expected_wait() == 6.0  # 4 waiting ahead: three rounds
    load.finished(4.0)
    assert load.seconds == pytest.approx(2.4)


def test_api_keys_separate_detect_from_manage(tmp_path):
    with client(tmp_path, detect_keys="line-key", manage_keys="admin-key") as c:
        is_problem(c.get("/models"), 401)
        assert c.get("/models", headers={"X-API-Key": "line-key"}).status_code == 200
        assert c.get("/models", headers={"Authorization": "Bearer admin-key"}).status_code == 200
        is_problem(c.get("/jobs", headers={"X-API-Key": "line-key"}), 403)
        is_problem(c.get("/jobs", headers={"X-API-Key": "wrong"}), 401)
        assert c.get("/jobs", headers={"X-API-Key": "admin-key"}).status_code == 200
        is_problem(c.delete("/models/x", headers={"X-API-Key": "line-key"}), 403)
        assert c.get("/v2/health/live").status_code == 200  # probes need no key
    with client(tmp_path) as c:  # no keys configured: open
        assert c.get("/jobs").status_code == 200
