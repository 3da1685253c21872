"""The inspection service through HTTP (httpx, against the real app and real training on a
tiny synthetic class: 32 px, 30 iterations)."""

from __future__ import annotations

import asyncio
import io
import json
import shutil
import tarfile
import time
import zipfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from service.main import create_app
from service.openapi import PATH as OPENAPI_PATH
from tests.service.helpers import (
    TRAIN,
    client,
    decode_png,
    image_parts,
    is_problem,
    png,
    settings,
    transforms_part,
    upload,
    wait_job,
    zip_bytes,
)


# --- fixtures -----------------------------------------------------------------------------
# --- the document -------------------------------------------------------------------------
def test_openapi_file_is_what_the_app_serves(tmp_path):
    with client(tmp_path) as c:
        served = c.get("/openapi.json").json()
    assert json.loads(OPENAPI_PATH.read_text()) == served, \
        "openapi/openapi.json is stale: run python -m service.openapi"
    paths = served["paths"]
    for path, method in [("/models", "post"), ("/models", "get"), ("/models/{model_id}", "get"),
                         ("/models/{model_id}", "patch"), ("/models/{model_id}", "delete"),
                         ("/models/{model_id}/cloud.ply", "get"),
                         ("/models/{model_id}/detect", "post"), ("/detect", "post"),
                         ("/jobs", "get"), ("/jobs/{job_id}", "get"),
                         ("/jobs/{job_id}/cancel", "post"), ("/v2/health/live", "get"),
                         ("/v2/health/ready", "get"), ("/v2", "get"),
                         ("/v2/models/{name}", "get"), ("/v2/models/{name}/ready", "get"),
                         ("/v2/models/{name}/infer", "post"), ("/metrics", "get")]:
        op = paths[path][method]
        assert op.get("summary"), (path, method)
    assert {"Problem", "InferenceError", "InferenceRequest"} <= set(served["components"]["schemas"])


# --- health, ids, errors ------------------------------------------------------------------
def test_health_request_id_and_unknown_route(tmp_path):
    with client(tmp_path, preload=True) as c:
        assert c.get("/v2/health/live").json() == {"live": True}
        for _ in range(50):
            r = c.get("/v2/health/ready")
            if r.status_code == 200:
                break
            time.sleep(0.1)
        assert r.json() == {"ready": True, "models": 0, "loaded_models": []}
        r = c.get("/v2/health/live", headers={"X-Request-ID": "line-7.cam-2"})
        assert r.headers["x-request-id"] == "line-7.cam-2"
        r = c.get("/v2/health/live", headers={"X-Request-ID": "bad id with spaces"})
        assert r.headers["x-request-id"] != "bad id with spaces"
        is_problem(c.get("/nowhere"), 404)
        is_problem(c.get("/models/nope"), 404)
        is_problem(c.get("/jobs/nope"), 404)
        is_problem(c.post("/jobs/nope/cancel"), 404)
        is_problem(c.delete("/models/nope"), 404)
        is_problem(c.get("/models/nope/cloud.ply"), 404)
        is_problem(c.post("/models/nope/detect", content=b"x",
                          headers={"content-type": "image/png"}), 404)
        is_problem(c.get("/jobs", params={"status": "sleeping"}), 422)


# --- the whole flow -----------------------------------------------------------------------
def test_trained_model_is_listed_downloadable_and_counted(trained, synth_class):
    with client(trained["root"]) as c:
        models = c.get("/models").json()["models"]
        assert [m["id"] for m in models] == [trained["model_id"]]
        m = c.get(f"/models/{trained['model_id']}").json()
        assert m["product"] == "gear" and m["version"] == 1 and m["status"] == "ready"
        assert m["gaussians"] > 0 and m["training_psnr"] > 5 and m["size"] == 32
        assert m["job_id"] == trained["job"]["id"] and m["created"]
        assert m["thresholds"]["calibrated_image_threshold"] is not None
        job = c.get(f"/jobs/{trained['job']['id']}").json()
        assert job["status"] == "succeeded" and job["progress"] == 1.0
        assert job["holdout_psnr"] is not None and job["stage"] == "done"
        assert c.get("/jobs", params={"product": "gear"}).json()["jobs"][0]["id"] == job["id"]

        r = c.get(f"/models/{trained['model_id']}/cloud.ply")
        assert r.status_code == 200 and r.content.startswith(b"ply\n")
        assert b"f_dc_0" in r.content[:2000] and b"rot_3" in r.content[:2000]

        text = c.get("/metrics").text
        assert 'splatpose_training_jobs{status="succeeded"} 1.0' in text
        assert "splatpose_models 1.0" in text
        assert 'splatpose_build_info{' in text
        assert 'splatpose_http_requests_total{method="GET",route="/models/{model_id}",' \
               'status="200"}' in text
        assert "splatpose_http_request_duration_seconds_bucket" in text


def test_archive_upload_long_job_conflicts_queue_and_cancel(tmp_path, synth_class, trained):
    """A zip of the class folder: the product defaults to the folder's name. While that long
    job runs: 409 for the same product, 503 when the queue is full, detection answers;
    then cancel."""
    root = tmp_path / "svc"
    shutil.copytree(trained["root"], root)
    with client(root, queue_size=0) as c:
        r = c.post("/models", files={"archive": ("class.zip", zip_bytes(synth_class),
                                                 "application/zip")},
                   data={**TRAIN, "iterations": "100000"})
        assert r.status_code == 202, r.text
        job = r.json()
        assert job["product"] == synth_class.name and job["source"] == "archive"
        running = wait_job(c, job["id"], until=lambda j: j["stage"] == "training"
                           and j["iteration"] > 0 or j["status"] not in ("pending", "running"))
        assert running["status"] == "running", running
        assert 0 < running["progress"] < 0.9 and running["eta_s"] > 0

        body = is_problem(upload(c, synth_class, product=synth_class.name), 409)
        assert body["job_id"] == job["id"]
        r = upload(c, synth_class, product="other")
        is_problem(r, 503)
        assert int(r.headers["retry-after"]) > 0

        detection = None
        # a detection while the job trains: both make progress
        img = (synth_class / "test" / "good" / "0.png").read_bytes()
        pool = ThreadPoolExecutor(1)
        detection = pool.submit(c.post, f"/models/{trained['model_id']}/detect",
                                files={"image": ("q.png", img)})
        later = wait_job(c, job["id"], timeout=60, until=lambda j: detection.done()
                         or j["iteration"] > running["iteration"])
        assert later["iteration"] > running["iteration"] or detection.done()

        r = c.post(f"/jobs/{job['id']}/cancel")
        assert r.status_code == 202 and r.json()["cancel_requested"]
        done = wait_job(c, job["id"], timeout=60)
        assert done["status"] == "cancelled", done
        if detection is not None:
            r = detection.result(timeout=300)
            assert r.status_code == 200, r.text
            pool.shutdown()
        is_problem(c.post(f"/jobs/{job['id']}/cancel"), 409)
        assert not (root / "models" / job["model_id"]).exists()
        text = c.get("/metrics").text
        assert 'splatpose_training_jobs{status="cancelled"} 1.0' in text


def test_restart_keeps_models_and_jobs_and_fails_interrupted_jobs(tmp_path, trained):
    root = tmp_path / "svc"
    shutil.copytree(trained["root"], root)
    records = root / "jobs" / "records"
    done = json.loads((records / f"{trained['job']['id']}.json").read_text())
    crashed = {**done, "id": "crashed0000000001", "model_id": "neverwritten0001",
               "product": "crashed", "status": "running", "stage": "training",
               "progress": 0.4, "finished": None}
    (records / "crashed0000000001.json").write_text(json.dumps(crashed))
    (root / "jobs" / "uploads" / "crashed0000000001" / "data").mkdir(parents=True)
    (root / "models" / ".half-written.tmp").mkdir()  # an interrupted atomic save
    with client(root) as c:
        m = c.get(f"/models/{trained['model_id']}")
        assert m.status_code == 200 and m.json()["product"] == "gear"
        assert c.get(f"/jobs/{trained['job']['id']}").json()["status"] == "succeeded"
        j = c.get("/jobs/crashed0000000001").json()
        assert j["status"] == "failed" and "interrupted" in j["error"]
        assert not (root / "models" / ".half-written.tmp").exists()
        assert not (root / "jobs" / "uploads" / "crashed0000000001").exists()
        # a new version of the same product gets the next version number
        assert c.app.state.registry.next_version("gear") == 2


def test_patch_thresholds_persist_and_reset(tmp_path, trained):
    root = tmp_path / "svc"
    shutil.copytree(trained["root"], root)
    mid = trained["model_id"]
    with client(root) as c:
        is_problem(c.patch(f"/models/{mid}", content="image_threshold=2",
                           headers={"content-type": "text/plain"}), 415)
        is_problem(c.patch(f"/models/{mid}", json={"sensitivity": 3}), 422)
        is_problem(c.patch(f"/models/{mid}", json={"threshold": 3}), 422)
        is_problem(c.patch(f"/models/{mid}", json={}), 422)
        is_problem(c.patch("/models/nope", json={"image_threshold": 1.0}), 404)
        r = c.patch(f"/models/{mid}", json={"image_threshold": 123.5, "sensitivity": 0.5})
        assert r.status_code == 200, r.text
        th = r.json()["thresholds"]
        assert th["image_threshold"] == pytest.approx(123.5) and th["overridden"]
        is_problem(c.patch(f"/models/{mid}", json={"image_threshold": -1.0}), 422)
    with client(root) as c:  # persisted
        th = c.get(f"/models/{mid}").json()["thresholds"]
        assert th["image_threshold"] == pytest.approx(123.5) and th["sensitivity"] == 0.5
        r = c.patch(f"/models/{mid}", json={"image_threshold": None, "sensitivity": None})
        th = r.json()["thresholds"]
        assert not th["overridden"]
        assert th["image_threshold"] == th["calibrated_image_threshold"]


def test_delete_model(tmp_path, trained):
    root = tmp_path / "svc"
    shutil.copytree(trained["root"], root)
    with client(root) as c:
        r = c.delete(f"/models/{trained['model_id']}")
        assert r.status_code == 204 and r.headers.get("x-request-id")
        is_problem(c.get(f"/models/{trained['model_id']}"), 404)
        assert c.get("/models").json() == {"models": []}
    assert not any((root / "models").iterdir())


# --- bad training input -------------------------------------------------------------------
def _meta(cls: Path) -> dict:
    return json.loads((cls / "transforms.json").read_text())


def test_bad_training_uploads(tmp_path, synth_class):
    cls = synth_class
    meta = _meta(cls)
    names = sorted(p.name for p in (cls / "train" / "good").glob("*.png"))
    first = (cls / "train" / "good" / names[0]).read_bytes()
    with client(tmp_path, max_upload_mb=2) as c:
        post = c.post
        is_problem(post("/models", json={"images": []}), 415)
        is_problem(post("/models", files=image_parts(cls), data=TRAIN), 422)  # no poses
        is_problem(post("/models", files=[transforms_part(meta)], data=TRAIN), 422)
        is_problem(post("/models", data=TRAIN), 415)  # urlencoded: not multipart
        is_problem(post("/models", files=image_parts(cls) + [transforms_part(b"{not json")],
                        data=TRAIN), 422)
        is_problem(post("/models", files=image_parts(cls) + [transforms_part(b"[1, 2]")],
                        data=TRAIN), 422)
        # a frame without its matrix: the dataset reader's message comes back
        broken = json.loads(json.dumps(meta))
        del broken["frames"][3]["transform_matrix"]
        body = is_problem(post("/models", files=image_parts(cls) + [transforms_part(broken)],
                               data=TRAIN), 422)
        assert "transform_matrix" in body["detail"] and "uploads" not in body["detail"]
        broken = json.loads(json.dumps(meta))
        broken["frames"][2]["transform_matrix"] = [[1, 0], [0, 1]]
        is_problem(post("/models", files=image_parts(cls) + [transforms_part(broken)],
                        data=TRAIN), 422)
        # an image whose pose is missing; a frame whose image is missing
        fewer = {**meta, "frames": meta["frames"][1:]}
        body = is_problem(post("/models", files=image_parts(cls) + [transforms_part(fewer)],
                               data=TRAIN), 422)
        assert "without a pose" in body["detail"]
        body = is_problem(post("/models", files=image_parts(cls, names[1:])
                               + [transforms_part(meta)], data=TRAIN), 422)
        assert "no uploaded image" in body["detail"]
        # undecodable, truncated and non-image parts
        files = image_parts(cls, names[1:]) + [("images", (names[0], first[: len(first) // 2],
                                                           "image/png")),
                                               transforms_part(meta)]
        assert "truncated" in is_problem(post("/models", files=files, data=TRAIN),
                                         422)["detail"]
        files = image_parts(cls, names[1:]) + [("images", (names[0], b"hello", "text/plain")),
                                               transforms_part(meta)]
        is_problem(post("/models", files=files, data=TRAIN), 415)
        # too few views
        few = {**meta, "frames": [f for f in meta["frames"]
                                  if Path(f["file_path"]).name in names[:3]]}
        body = is_problem(post("/models", files=image_parts(cls, names[:3])
                               + [transforms_part(few)], data=TRAIN), 422)
        assert "too few views" in body["detail"]
        # one image of another shape
        odd = np.full((16, 32, 3), 255, np.uint8)
        files = image_parts(cls, names[1:]) + [("images", (names[0], png(odd), "image/png")),
                                               transforms_part(meta)]
        is_problem(post("/models", files=files, data=TRAIN), 422)
        # bad settings, unknown fields
        for bad in ({"size": "huge"}, {"preset": "gpu-farm"}, {"iterations": "0"},
                    {"product": "../etc"}, {"colour": "red"}):
            is_problem(post("/models", files=image_parts(cls) + [transforms_part(meta)],
                            data={**TRAIN, **bad}), 422)
        # both kinds of data at once
        is_problem(post("/models", files=image_parts(cls) + [
            transforms_part(meta), ("archive", ("a.zip", zip_bytes(cls), "application/zip"))],
            data=TRAIN), 422)
        # over the size limit (2 MiB here)
        big = c.post("/models", files={"archive": ("big.zip", b"PK\x03\x04" + bytes(3 << 20))},
                     data=TRAIN)
        is_problem(big, 413)

        def chunks():  # no Content-Length: the limit applies as the body streams in
            for _ in range(40):
                yield b"x" * (100 * 1024)

        is_problem(c.post("/models", content=chunks(),
                          headers={"content-type": "multipart/form-data; boundary=abc"}), 413)
        assert c.get("/jobs").json() == {"jobs": []}  # nothing was queued
        assert list((tmp_path / "jobs" / "uploads").iterdir()) == []  # nothing left behind


def test_bad_archives(tmp_path, synth_class):
    def post(c, data: bytes, name="data.zip", **extra):
        return c.post("/models", files={"archive": (name, data, "application/octet-stream")},
                      data={**TRAIN, **extra})

    with client(tmp_path, job_timeout_s=4.0) as c:
        is_problem(post(c, b"just some text, not an archive"), 415)
        good = zip_bytes(synth_class)
        is_problem(post(c, good[: len(good) // 3]), 422)  # truncated zip
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as zf:
            zf.writestr("../../evil.txt", "x")
        body = is_problem(post(c, buf.getvalue()), 422)
        assert "outside" in body["detail"]
        buf = io.BytesIO()
        with tarfile.open(fileobj=buf, mode="w:gz") as tf:
            info = tarfile.TarInfo("cls/link")
            info.type = tarfile.SYMTYPE
            info.linkname = "/etc/passwd"
            tf.addfile(info)
        is_problem(post(c, buf.getvalue(), "cls.tar.gz"), 422)
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as zf:
            zf.writestr("notes/readme.txt", "no dataset here")
        assert "no dataset" in is_problem(post(c, buf.getvalue()), 422)["detail"]
        # a tar.gz of a valid class without its transforms: the reader's message
        buf = io.BytesIO()
        with tarfile.open(fileobj=buf, mode="w:gz") as tf:
            tf.add(synth_class / "train", arcname="cls/train")
            tf.add(synth_class / "transforms.json", arcname="cls/transforms.json")
        r = post(c, buf.getvalue(), "cls.tar.gz")
        assert r.status_code == 202, r.text
        assert r.json()["product"] == "cls"
        assert not list((tmp_path / "jobs" / "uploads").glob(".tmp-*"))
        # a worker that dies (killed, out of memory, ...) fails its job, and says so
        job = wait_job(c, r.json()["id"], until=lambda j: j["status"] == "running")
        manager = c.app.state.jobs
        with manager._lock:
            manager._running[job["id"]].process.kill()
        done = wait_job(c, job["id"], timeout=30)
        assert done["status"] == "failed" and "exited unexpectedly" in done["error"], done
        # a job that runs past the time limit is stopped and fails
        r = post(c, buf.getvalue(), "cls.tar.gz", iterations="100000")
        assert r.status_code == 202, r.text
        done = wait_job(c, r.json()["id"], timeout=60)
        assert done["status"] == "failed" and "timed out" in done["error"], done


# --- detection ----------------------------------------------------------------------------
def test_detect_bad_input(tmp_path, trained):
    root = tmp_path / "svc"
    shutil.copytree(trained["root"], root)
    mid = trained["model_id"]
    with client(root, max_image_mb=0.05) as c:
        url = f"/models/{mid}/detect"
        is_problem(c.post(url, json={"image": "x"}), 415)
        is_problem(c.post(url, content=b"GIF89a....", headers={"content-type": "image/gif"}),
                   415)
        is_problem(c.post(url, files={"image": ("x.txt", b"plain text")}), 415)
        is_problem(c.post(url, files={"picture": ("q.png", b"x")}), 422)
        is_problem(c.post(url, files={"image": ("q.png", b"")}), 422)
        good = png(np.full((32, 32, 3), 200, np.uint8))
        is_problem(c.post(url, files={"image": ("q.png", good[:-20])}), 422)  # truncated
        is_problem(c.post(url, files={"image": ("q.png", good[:30])}), 422)
        jpeg = cv2.imencode(".jpg", np.full((32, 32, 3), 200, np.uint8))[1].tobytes()
        is_problem(c.post(url, files={"image": ("q.jpg", jpeg[: len(jpeg) // 2])}), 422)
        is_problem(c.post(url, files={"image": ("q.png", png(np.zeros((4, 4, 3), np.uint8)))}),
                   422)  # too small
        big = png(np.random.default_rng(0).integers(0, 255, (200, 200, 3), dtype=np.uint8))
        is_problem(c.post(url, files={"image": ("q.png", big)}), 413)
        is_problem(c.post(url, files={"image": ("q.png", good)}, params={"include_map": "maybe"}),
                   422)
        is_problem(c.post("/detect", files={"image": ("q.png", good)}), 422)  # which model?
        is_problem(c.post("/detect", files={"image": ("q.png", good)}, data={"model": "nope"}),
                   404)
        # a shape the model cannot take
        wide = png(np.full((32, 96, 3), 255, np.uint8))
        is_problem(c.post(url, files={"image": ("q.png", wide)}), 422)


def test_detect_flow_and_concurrency(tmp_path, trained, synth_class):
    root = tmp_path / "svc"
    shutil.copytree(trained["root"], root)
    mid = trained["model_id"]
    good = (synth_class / "test" / "good" / "0.png").read_bytes()
    bad = next((synth_class / "test").glob("Stains/*.png")).read_bytes()
    app = create_app(settings(root, detect_concurrency=2, detect_wait_s=600))

    async def run():
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://svc",
                                         timeout=600) as c:
                r = await c.post(f"/models/{mid}/detect", files={"image": ("good.png", good)})
                assert r.status_code == 200, r.text
                first = r.json()
                assert first["label"] in ("normal", "anomalous", "uncertain")
                assert 0 <= first["normalized_score"] <= 1
                assert first["width"] == 32 and first["height"] == 32
                assert np.asarray(first["pose"]["cam_to_world"]).shape == (4, 4)
                assert len(first["pose"]["quaternion_wxyz"]) == 4
                assert len(first["pose"]["translation"]) == 3
                assert 0 < first["pose_agreement"] <= 1 and first["pose_residual"] >= 0
                margin = first["pose_margin"]  # null when every start found one basin
                assert margin is None or isinstance(margin, float)
                assert decode_png(first["mask_png"]).shape == (32, 32)
                assert decode_png(first["anomaly_map_png"]).shape == (32, 32)
                for stage in ("decode", "coarse", "refine", "score", "total"):
                    assert first["timings"][stage] >= 0
                assert "refine;dur=" in r.headers["server-timing"]

                # at once on one model: the same image twice (multipart, without the mask)
                # and a defective one (raw bytes, by product name, without the map)
                rs = await asyncio.gather(
                    c.post(f"/models/{mid}/detect", files={"image": ("a.png", good)},
                           params={"include_mask": "false"}),
                    c.post("/detect", content=bad, params={"model": "gear",
                                                           "include_map": "false"},
                           headers={"content-type": "image/png"}),
                    c.post("/detect", files={"image": ("b.png", good)}, data={"model": mid}))
                assert all(r.status_code == 200 for r in rs), [r.text for r in rs]
                a, d, b = (r.json() for r in rs)
                assert a["score"] == pytest.approx(first["score"], rel=1e-4)
                assert b["score"] == pytest.approx(first["score"], rel=1e-4)
                np.testing.assert_allclose(a["pose"]["cam_to_world"],
                                           first["pose"]["cam_to_world"], atol=1e-4)
                assert a["mask_png"] is None and a["anomaly_map_png"] is not None
                assert d["model_id"] == mid and d["anomaly_map_png"] is None
                assert d["mask_png"] is not None and d["score"] != first["score"]

                text = (await c.get("/metrics")).text
                assert 'splatpose_detection_stage_duration_seconds_count{stage="refine"} 4.0' \
                       in text
                assert 'splatpose_detections_total{label=' in text
                assert "splatpose_models_loaded 1.0" in text
                assert (await c.get(f"/models/{mid}")).json()["loaded"]

    asyncio.run(run())


def test_background_plate_is_stored_used_and_removed(tmp_path, trained, synth_class):
    """A station plate: stored with the model (PUT), used by every detection (the part told
    from a textured background), kept over a restart, removed (DELETE); bad plates are 4xx."""
    from tests.core.io.test_foreground import texture

    root = tmp_path / "svc"
    shutil.copytree(trained["root"], root)
    mid = trained["model_id"]
    good = cv2.imread(str(synth_class / "test" / "good" / "0.png"))[:, :, ::-1] / 255.0
    plate = texture(32, 32, seed=5).permute(1, 2, 0).numpy()
    part = (1 - good).max(axis=2, keepdims=True) > 0.04
    on_plate = np.where(part, good, plate)
    def to_png(rgb):
        return png((np.clip(rgb[:, :, ::-1], 0, 1) * 255 + 0.5).astype(np.uint8))

    with client(root) as c:
        is_problem(c.get(f"/models/{mid}/background"), 404)
        is_problem(c.delete(f"/models/{mid}/background"), 404)
        is_problem(c.put(f"/models/{mid}/background", content=b"not an image",
                         headers={"content-type": "image/png"}), 415)
        is_problem(c.put(f"/models/{mid}/background", content=to_png(np.ones((16, 40, 3))),
                         headers={"content-type": "image/png"}), 422)  # another aspect
        is_problem(c.put("/models/nope/background", content=to_png(plate),
                         headers={"content-type": "image/png"}), 404)
        r = c.post(f"/models/{mid}/detect", content=to_png(on_plate),
                   headers={"content-type": "image/png"})
        assert r.status_code == 200 and r.json()["background"] == "none"
        r = c.put(f"/models/{mid}/background", files={"image": ("plate.png", to_png(plate))})
        assert r.status_code == 200, r.text
        assert r.json()["background_plate"] == "32x32"
    with client(root) as c:  # kept over a restart
        assert c.get(f"/models/{mid}").json()["background_plate"] == "32x32"
        stored = c.get(f"/models/{mid}/background")
        assert stored.headers["content-type"] == "image/png"
        assert cv2.imdecode(np.frombuffer(stored.content, np.uint8), 1).shape == (32, 32, 3)
        r = c.post(f"/models/{mid}/detect", content=to_png(on_plate),
                   headers={"content-type": "image/png"})
        out = r.json()
        assert r.status_code == 200 and out["background"] == "plate", r.text
        assert out["exposure"] is not None and len(out["exposure"]["gain"]) == 3
        assert c.delete(f"/models/{mid}/background").status_code == 204
        assert c.get(f"/models/{mid}").json()["background_plate"] is None
        r = c.post(f"/models/{mid}/detect", content=to_png(on_plate),
                   headers={"content-type": "image/png"})
        assert r.json()["background"] == "none"


def test_good_photos_join_the_image_threshold_persist_and_are_forgotten(tmp_path, tiny_model,
                                                                       tiny_class):
    """Good line photos (POST): each is detected, one whose pose is found joins the normals
    of the image threshold, the new threshold is what detection uses and survives a restart;
    a photo of something else is not added; DELETE goes back to the held-out views. (The
    shared tiny model of the core tests: the service's 30-iteration model finds no pose.)"""
    from core.anomaly.calibrate import RECOMMENDED_LINE_PHOTOS, with_good_scores

    root = tmp_path / "svc"
    mid = "tiny"
    shutil.copytree(tiny_model, root / "models" / mid)
    model_json = root / "models" / mid / "model.json"
    cal = json.loads(model_json.read_text())["calibration"]
    good = (tiny_class / "test" / "good" / "0.png").read_bytes()
    noise = png(np.random.default_rng(0).integers(0, 256, (40, 40, 3), dtype=np.uint8))
    with client(root) as c:
        is_problem(c.post("/models/nope/good-photos", content=good,
                          headers={"content-type": "image/png"}), 404)
        is_problem(c.post(f"/models/{mid}/good-photos", content=b"not an image",
                          headers={"content-type": "image/png"}), 415)
        is_problem(c.delete(f"/models/{mid}/good-photos"), 404)  # none yet
        r = c.post(f"/models/{mid}/good-photos", files={"image": ("0.png", good)})
        assert r.status_code == 200, r.text
        out = r.json()
        assert out["added"] and out["reason"] is None, out
        th = out["thresholds"]
        assert th["good_photos"] == 1
        assert th["good_photos_recommended"] == RECOMMENDED_LINE_PHOTOS
        expected = with_good_scores(cal, [out["score"]])["image_threshold"]
        assert th["calibrated_image_threshold"] == pytest.approx(expected)
        assert th["image_threshold"] == pytest.approx(expected)  # sensitivity 0.5
        r = c.post(f"/models/{mid}/good-photos", content=noise,
                   headers={"content-type": "image/png"})
        out = r.json()
        assert r.status_code == 200 and not out["added"], out
        assert out["label_before"] == "uncertain" and out["reason"].startswith("not added")
        assert out["thresholds"]["good_photos"] == 1
        d = c.post(f"/models/{mid}/detect", content=good, headers={"content-type": "image/png"})
        assert d.json()["image_threshold"] == pytest.approx(expected)
        # several at once: none lost (each merged into the stored calibration under a lock)
        with ThreadPoolExecutor(3) as pool:
            outs = list(pool.map(lambda _: c.post(f"/models/{mid}/good-photos", content=good,
                                                  headers={"content-type": "image/png"}),
                                 range(3)))
        assert all(o.status_code == 200 and o.json()["added"] for o in outs)
        stored = json.loads(model_json.read_text())["calibration"]
        assert len(stored["line_scores"]) == 4 and stored["line_photos"] == 5
        scores = stored["line_scores"]
        expected = with_good_scores(cal, scores)["image_threshold"]
        assert c.get(f"/models/{mid}").json()["thresholds"]["good_photos"] == 4
        metrics = c.get("/metrics").text
        assert 'splatpose_good_photos_total{added="true"} 4.0' in metrics
        assert 'splatpose_good_photos_total{added="false"} 1.0' in metrics
    with client(root) as c:  # kept over a restart
        th = c.get(f"/models/{mid}").json()["thresholds"]
        assert th["good_photos"] == 4
        assert th["calibrated_image_threshold"] == pytest.approx(expected)
        assert c.delete(f"/models/{mid}/good-photos").status_code == 204
        th = c.get(f"/models/{mid}").json()["thresholds"]
        assert th["good_photos"] == 0
        assert th["calibrated_image_threshold"] == pytest.approx(cal["image_threshold"])
        is_problem(c.delete(f"/models/{mid}/good-photos"), 404)


def test_a_neus_capture_in_an_archive_trains_and_detects(tmp_path, synth_class):
    """A real-capture layout through the service: the class's views as a NeuS scene (K [R|t]
    projections, masks), zipped; the job trains it and the model inspects a view."""
    from core.io import load_train_views

    scene = tmp_path / "scan"
    (scene / "image").mkdir(parents=True)
    (scene / "mask").mkdir()
    arrays = {}
    for i, v in enumerate(load_train_views(synth_class)[:20]):
        img = (v.image.permute(1, 2, 0).numpy()[:, :, ::-1] * 255 + 0.5).astype(np.uint8)
        cv2.imwrite(str(scene / "image" / f"{i:06d}.png"), img)
        mask = ((255 - img.min(axis=2)) > 10).astype(np.uint8) * 255
        cv2.imwrite(str(scene / "mask" / f"{i:03d}.png"), mask)
        c = v.camera
        K = np.array([[c.fx, 0, c.cx - 0.5], [0, c.fy, c.cy - 0.5], [0, 0, 1.0]])
        P = np.eye(4)
        P[:3] = K @ c.world_to_cam.double().numpy()[:3]
        arrays[f"world_mat_{i}"], arrays[f"scale_mat_{i}"] = P, np.eye(4)
    np.savez(scene / "cameras_sphere.npz", **arrays)
    with client(tmp_path / "svc") as c:
        r = c.post("/models", files={"archive": ("scan.zip", zip_bytes(scene), "application/zip")},
                   data={**TRAIN, "product": "scan"})
        assert r.status_code == 202, r.text
        done = wait_job(c, r.json()["id"])
        assert done["status"] == "succeeded", done
        model = c.get(f"/models/{done['model_id']}").json()
        assert model["mode"] == "object" and model["views"] == 20 - 3  # 0, 8, 16 held out
        r = c.post(f"/models/{done['model_id']}/detect",
                   content=(scene / "image" / "000008.png").read_bytes(),
                   headers={"content-type": "image/png"})
        assert r.status_code == 200, r.text
        assert r.json()["background"] == "white"
