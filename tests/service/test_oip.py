"""The Open Inference Protocol (KServe v2): the protocol's own request and response forms,
its errors, and a real OIP client (tritonclient's HTTP client) against a served model."""

from __future__ import annotations

import base64
import json
import shutil
import struct

import numpy as np
import pytest

from tests.service.helpers import client, serve


@pytest.fixture()
def svc(tmp_path, trained):
    root = tmp_path / "svc"
    shutil.copytree(trained["root"], root)
    return root


def _infer_doc(image: bytes, outputs=None, **extra) -> dict:
    doc = {"id": "req-1", "inputs": [{"name": "image", "shape": [1], "datatype": "BYTES",
                                      "data": [base64.b64encode(image).decode()]}], **extra}
    if outputs is not None:
        doc["outputs"] = [{"name": n} for n in outputs]
    return doc


def _is_error(r, status: int) -> str:
    assert r.status_code == status, r.text
    body = r.json()
    assert set(body) == {"error"} and body["error"], body
    return body["error"]


def test_health_and_metadata_have_the_protocol_bodies(svc, trained):
    mid = trained["model_id"]
    with client(svc) as c:
        assert c.get("/v2/health/live").json() == {"live": True}
        r = c.get("/v2/health/ready")
        assert r.status_code == 200 and r.json()["ready"] is True
        meta = c.get("/v2").json()
        assert meta["name"] == "splatpose" and "binary_tensor_data" in meta["extensions"]
        for name in (mid, "gear"):  # a model id, or a product name
            m = c.get(f"/v2/models/{name}").json()
            assert m["name"] == name and m["versions"] == ["1"]
            assert m["inputs"] == [{"name": "image", "datatype": "BYTES", "shape": [1]}]
            outs = {o["name"]: o for o in m["outputs"]}
            assert outs["score"]["datatype"] == "FP32"
            assert outs["mask"] == {"name": "mask", "datatype": "UINT8", "shape": [-1, -1]}
            assert c.get(f"/v2/models/{name}/ready").json() == {"name": name, "ready": True}
        assert c.get("/v2/models/gear/versions/1").status_code == 200
        assert c.get("/v2/models/gear/versions/1/ready").json()["ready"] is True
        _is_error(c.get("/v2/models/gear/versions/7"), 404)
        _is_error(c.get("/v2/models/nope"), 404)
        _is_error(c.get("/v2/models/nope/ready"), 404)
        # loading a model shows in readiness
        good = (trained["class"] / "test" / "good" / "0.png").read_bytes()
        assert c.post(f"/v2/models/{mid}/infer", json=_infer_doc(good, ["score"])).status_code == 200
        assert c.get("/v2/health/ready").json()["loaded_models"] == [mid]


def test_infer_json_matches_the_native_detection(svc, trained):
    mid = trained["model_id"]
    image = next((trained["class"] / "test").glob("Stains/*.png")).read_bytes()
    with client(svc) as c:
        native = c.post(f"/models/{mid}/detect", files={"image": ("q.png", image)}).json()
        r = c.post(f"/v2/models/{mid}/infer", json=_infer_doc(image))
        assert r.status_code == 200, r.text
        body = r.json()
    assert body["model_name"] == mid and body["model_version"] == "1" and body["id"] == "req-1"
    out = {o["name"]: o for o in body["outputs"]}
    assert set(out) == {"score", "normalized_score", "label", "reason", "pose_agreement",
                        "cam_to_world", "mask", "anomaly_map"}
    assert out["score"]["datatype"] == "FP32" and out["score"]["shape"] == [1]
    assert out["score"]["data"][0] == pytest.approx(native["score"], rel=1e-5)
    assert out["label"] == {"name": "label", "shape": [1], "datatype": "BYTES",
                            "data": [native["label"]]}
    assert np.allclose(np.reshape(out["cam_to_world"]["data"], (4, 4)),
                       native["pose"]["cam_to_world"], atol=1e-5)
    assert out["mask"]["shape"] == [32, 32] and set(out["mask"]["data"]) <= {0, 1}
    amap = np.reshape(out["anomaly_map"]["data"], out["anomaly_map"]["shape"])
    assert amap.shape == (32, 32) and amap.max() == pytest.approx(native["anomaly_map_max"],
                                                                  rel=1e-4)
    assert (np.asarray(out["mask"]["data"]).mean() == pytest.approx(native["anomalous_fraction"]))


def test_infer_binary_extension_by_hand(svc, trained):
    """The binary tensor extension as the protocol describes it: a JSON header of
    ``Inference-Header-Content-Length`` bytes, then the BYTES element with its 4-byte
    length; outputs asked for in binary come back after the header."""
    mid = trained["model_id"]
    image = (trained["class"] / "test" / "good" / "0.png").read_bytes()
    element = struct.pack("<I", len(image)) + image
    head = json.dumps({"inputs": [{"name": "image", "shape": [1], "datatype": "BYTES",
                                   "parameters": {"binary_data_size": len(element)}}],
                       "outputs": [{"name": "score"},
                                   {"name": "anomaly_map", "parameters": {"binary_data": True}},
                                   {"name": "label", "parameters": {"binary_data": True}}]}
                      ).encode()
    with client(svc) as c:
        r = c.post(f"/v2/models/{mid}/infer", content=head + element,
                   headers={"Inference-Header-Content-Length": str(len(head)),
                            "Content-Type": "application/octet-stream"})
    assert r.status_code == 200, r.text
    n = int(r.headers["inference-header-content-length"])
    doc = json.loads(r.content[:n])
    outs = {o["name"]: o for o in doc["outputs"]}
    assert "data" in outs["score"] and "data" not in outs["anomaly_map"]
    rest = r.content[n:]
    size = outs["anomaly_map"]["parameters"]["binary_data_size"]
    amap = np.frombuffer(rest[:size], np.float32).reshape(outs["anomaly_map"]["shape"])
    assert amap.shape == (32, 32) and np.isfinite(amap).all()
    label = rest[size:]
    (k,) = struct.unpack("<I", label[:4])
    assert label[4:4 + k].decode() in ("normal", "anomalous", "uncertain")


def test_infer_errors_are_protocol_errors(svc, trained):
    mid = trained["model_id"]
    image = (trained["class"] / "test" / "good" / "0.png").read_bytes()
    url = f"/v2/models/{mid}/infer"
    with client(svc) as c:
        _is_error(c.post(url, content=b"{not json", headers={"content-type": "application/json"}),
                  400)
        _is_error(c.post(url, json={"inputs": []}), 400)
        _is_error(c.post(url, json={"inputs": [{"name": "img", "shape": [1], "datatype": "BYTES",
                                                "data": ["eA=="]}]}), 400)
        doc = _infer_doc(image)
        doc["inputs"][0]["datatype"] = "FP32"
        _is_error(c.post(url, json=doc), 400)
        doc = _infer_doc(image)
        doc["inputs"][0]["data"] = ["%%% not base64 %%%"]
        _is_error(c.post(url, json=doc), 400)
        doc = _infer_doc(image)
        doc["inputs"][0]["shape"] = [2]
        _is_error(c.post(url, json=doc), 400)
        _is_error(c.post(url, json=_infer_doc(image, ["everything"])), 400)
        _is_error(c.post(url, json=_infer_doc(b"not an image at all")), 415)
        _is_error(c.post(url, json=_infer_doc(image, extra_field=1)), 400)
        _is_error(c.post("/v2/models/nope/infer", json=_infer_doc(image)), 404)
        head = b'{"inputs": [{"name": "image", "shape": [1], "datatype": "BYTES", ' \
               b'"parameters": {"binary_data_size": 999}}]}'
        _is_error(c.post(url, content=head + b"\x00" * 10,
                         headers={"Inference-Header-Content-Length": str(len(head))}), 400)
        _is_error(c.post(url, content=head, headers={"Inference-Header-Content-Length": "x"}),
                  400)
        _is_error(c.get("/v2/nowhere"), 404)


def test_auth_errors_are_protocol_errors(svc, trained):
    with client(svc, detect_keys="line-key") as c:
        assert c.get("/v2/health/live").status_code == 200  # probes need no key
        _is_error(c.get(f"/v2/models/{trained['model_id']}"), 401)
        r = c.get(f"/v2/models/{trained['model_id']}", headers={"X-API-Key": "line-key"})
        assert r.status_code == 200


def test_tritonclient_http_gets_a_valid_answer(svc, trained):
    """tritonclient's own HTTP client, unchanged, against a served model (binary tensors
    both ways, its default)."""
    httpclient = pytest.importorskip("tritonclient.http", reason="tritonclient is not installed")
    mid = trained["model_id"]
    image = next((trained["class"] / "test").glob("Missing/*.png")).read_bytes()
    proc, url = serve(svc)
    try:
        tc = httpclient.InferenceServerClient(url.removeprefix("http://"))
        assert tc.is_server_live() and tc.is_server_ready() and tc.is_model_ready(mid)
        meta = tc.get_model_metadata(mid)
        assert meta["inputs"][0]["name"] == "image"
        inp = httpclient.InferInput("image", [1], "BYTES")
        inp.set_data_from_numpy(np.array([image], dtype=object), binary_data=True)
        outs = [httpclient.InferRequestedOutput(n, binary_data=True)
                for n in ("score", "label", "mask", "anomaly_map", "cam_to_world")]
        res = tc.infer(mid, [inp], outputs=outs)
        assert res.as_numpy("score").shape == (1,) and np.isfinite(res.as_numpy("score")).all()
        assert res.as_numpy("label")[0].decode() in ("normal", "anomalous", "uncertain")
        assert res.as_numpy("mask").shape == (32, 32)
        assert res.as_numpy("anomaly_map").dtype == np.float32
        assert res.as_numpy("cam_to_world").shape == (4, 4)
        with pytest.raises(Exception, match="no model"):
            tc.get_model_metadata("nope")
        tc.close()
    finally:
        proc.terminate()
        proc.wait(30)
