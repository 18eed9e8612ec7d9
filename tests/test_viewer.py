"""The viewer's routes without a browser: the page and its files, POST /v1/demo/frames (what it
returns, its bounds, the API keys), --no-viewer. The browser test is test_viewer_browser.py."""

from __future__ import annotations

import base64
import json
import re

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from prismad.checkpoint import save_checkpoint
from prismad.config import CAMERA_NAMES
from prismad.preprocess import preprocess_frame
from prismad.planner import TorchPlanner
from serving import config as serving_config
from serving.app import create_app
from serving.config import ServingConfig
from serving.schemas import FrameMeta
from serving.viewer import STATIC
from tests.serving_helpers import multipart_files


@pytest.fixture(scope="module")
def ckpt(xs_model, tmp_path_factory):
    return save_checkpoint(xs_model, tmp_path_factory.mktemp("xs_ckpt_viewer"))


def make_config(ckpt, **kw) -> ServingConfig:
    base = dict(model=str(ckpt), backend="torch", max_batch_size=4, max_queue_delay_ms=2,
                threads=1, warmup=False)
    base.update(kw)
    return ServingConfig(**base)


@pytest.fixture(scope="module")
def client(ckpt):
    app = create_app(make_config(ckpt))
    with TestClient(app) as c:
        assert app.state.service.wait_ready(60)
        yield c


def demo(client, headers=None, **body):
    return client.post("/v1/demo/frames", json=body, headers=headers)


def decode(b64: str) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(base64.b64decode(b64), np.uint8), cv2.IMREAD_COLOR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def test_page_and_its_files_come_from_this_server_only(client):
    r = client.get("/viewer")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    csp = r.headers["content-security-policy"]
    assert "default-src 'none'" in csp and "script-src 'self'" in csp and "connect-src 'self'" in csp
    html = r.text
    refs = re.findall(r'(?:src|href)="([^"]*)"', html)
    assert refs and all(u.startswith("/viewer/") or u == "data:," for u in refs), refs
    assert "<script>" not in html and "style=" not in html  # nothing inline (the CSP forbids it)
    for name, ctype in (("viewer.js", "text/javascript"), ("viewer.css", "text/css")):
        a = client.get(f"/viewer/{name}")
        assert a.status_code == 200 and a.headers["content-type"].startswith(ctype)
        assert not re.search(r"https?://", a.text), f"{name} refers to another site"
    for bad in ("/viewer/viewer.html.bak", "/viewer/..%2Fapp.py", "/viewer/%2E%2E/config.py"):
        assert client.get(bad).status_code == 404, bad
    # the six image elements are in the camera order of docs/ARCHITECTURE.md §2
    assert re.findall(r'id="cam-(CAM_[A-Z_]+)"', html) == list(CAMERA_NAMES)
    assert (STATIC / "viewer.html").is_file()


def test_demo_frames_are_client_frames_with_ground_truth(client):
    r = demo(client, split="val", scene=1, start=3, count=3, width=320)
    assert r.status_code == 200, r.text
    doc = r.json()
    assert doc["frames_in_scene"] == 40 and (doc["width"], doc["height"]) == (320, 180)
    assert doc["cameras"] == list(CAMERA_NAMES)
    assert [f["index"] for f in doc["frames"]] == [3, 4, 5]
    stamps = [f["meta"]["timestamp_us"] for f in doc["frames"]]
    assert np.diff(stamps).tolist() == [500_000, 500_000]
    for f in doc["frames"]:
        meta = FrameMeta.model_validate(f["meta"])  # what /v1/plan accepts, as is
        assert set(meta.calibration) == set(CAMERA_NAMES)
        assert list(f["images"]) == list(CAMERA_NAMES)
        for b64 in f["images"].values():
            assert decode(b64).shape == (180, 320, 3)
        gt = f["ground_truth"]
        assert {"ego_future", "boxes", "map", "must_slow", "hazard", "turning"} <= set(gt)
        assert all(len(p) == 2 for p in gt["ego_future"])
    # the same request twice: the same frames (deterministic world, cached scene)
    again = demo(client, split="val", scene=1, start=3, count=1, width=320).json()["frames"][0]
    assert again["meta"] == doc["frames"][0]["meta"]


def test_a_demo_frame_plans_like_the_planner_on_the_same_pixels(ckpt, xs_cfg):
    """Sent to /v1/plan as the viewer sends it, a demo frame gets the planner's own answer on
    THE preprocessing of those images with the frame's calibration (full-size JPEG decoding
    here, so that the reference decodes the same pixels)."""
    app = create_app(make_config(ckpt, fast_decode=False))
    with TestClient(app) as client:
        assert app.state.service.wait_ready(60)
        f = demo(client, split="val", scene=0, start=0, count=1).json()["frames"][0]
        images = {n: base64.b64decode(b) for n, b in f["images"].items()}
        meta = dict(f["meta"], include=["agents", "map", "plan_modes"], top_k=2)
        r = client.post("/v1/plan", files=multipart_files(images, meta))
    assert r.status_code == 200, r.text
    body = r.json()
    assert len(body["agents"]) > 0 and len(body["map"]) > 0 and len(body["plan_modes"]) > 0

    decoded = [decode(f["images"][n]) for n in CAMERA_NAMES]
    cal = f["meta"]["calibration"]
    ks = np.array([cal[n]["intrinsics"] for n in CAMERA_NAMES])
    ts = np.array([cal[n]["camera2ego"] for n in CAMERA_NAMES])
    pix, ego2img = preprocess_frame(decoded, ks, ts, xs_cfg.image_height, xs_cfg.image_width)
    planner = TorchPlanner.from_checkpoint(ckpt)
    inputs = {"images": pix[None], "ego2img": ego2img[None],
              "command": np.array([f["meta"]["command"]], np.int64),
              "ego_status": np.array([f["meta"]["ego_status"]], np.float32),
              "ego2world": np.array([f["meta"]["ego2world"]], np.float32),
              "dt": np.zeros(1, np.float32), "top_k": np.array([2]),
              "expert_mask": np.ones((1, 3), bool)}
    out, _ = planner.plan(inputs, planner.initial_state(1))
    np.testing.assert_allclose(body["trajectory"], out["plan"][0], atol=1e-3)
    np.testing.assert_allclose(list(body["routing"]["planning"].values()), out["route_plan"][0],
                               atol=1e-4)


@pytest.mark.parametrize("body, status, field", [
    ({"count": 9}, 422, "count"),
    ({"count": 0}, 422, "count"),
    ({"split": "turning", "scene": 17}, 422, "scene"),
    ({"scene": 10_000}, 422, "scene"),
    ({"width": 4000}, 422, "width"),
    ({"start": 40}, 422, "start"),
    ({"split": "nowhere"}, 422, "split"),
    ({"colour": "red"}, 422, "colour"),
])
def test_demo_frames_are_bounded(client, body, status, field):
    r = demo(client, **body)
    assert r.status_code == status and field in r.json()["detail"], r.text


def test_demo_frames_refuse_bad_bodies_and_overload(client):
    r = client.post("/v1/demo/frames", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 400
    r = client.post("/v1/demo/frames", content=b" " * 5000, headers={"content-type": "application/json"})
    assert r.status_code == 413
    r = client.post("/v1/demo/frames", content=json.dumps([1, 2]).encode(),
                    headers={"content-type": "application/json"})
    assert r.status_code == 422
    # the end of a scene: fewer frames than asked
    assert [f["index"] for f in demo(client, start=38, count=5, width=160).json()["frames"]] == [38, 39]
    source = client.app.state.viewer_source
    source.in_flight = source.max_in_flight
    try:
        r = demo(client)
        assert r.status_code == 503 and "Retry-After" in r.headers
    finally:
        source.in_flight = 0


def test_demo_frames_are_behind_the_api_keys(ckpt, tmp_path):
    keys = tmp_path / "keys"
    keys.write_text("alice:secret-a\n")
    app = create_app(make_config(ckpt, api_key_file=str(keys)))
    with TestClient(app) as c:
        assert app.state.service.wait_ready(60)
        assert c.get("/viewer").status_code == 200  # the page holds no data
        assert demo(c, count=1).status_code == 401
        assert demo(c, headers={"Authorization": "Bearer wrong"}, count=1).status_code == 401
        assert demo(c, headers={"Authorization": "Bearer secret-a"}, count=1,
                    width=160).status_code == 200
        assert c.get("/v1/model").status_code == 401  # what the page asks first


def test_no_viewer_flag_and_environment(ckpt):
    import argparse

    parser = argparse.ArgumentParser()
    serving_config.add_arguments(parser)
    assert serving_config.from_args(parser.parse_args(["--no-viewer"]), environ={}).viewer is False
    assert serving_config.from_args(parser.parse_args([]), environ={}).viewer is True
    assert serving_config.from_env({"PRISMAD_VIEWER": "false"}).viewer is False
    app = create_app(make_config(ckpt, viewer=False))
    with TestClient(app) as c:
        assert app.state.service.wait_ready(60)
        assert c.get("/viewer").status_code == 404
        assert c.get("/viewer/viewer.js").status_code == 404
        assert demo(c).status_code == 404
        assert "/v1/demo/frames" not in c.get("/openapi.json").json()["paths"]


def test_openapi_documents_the_demo_endpoint(client):
    paths = client.get("/openapi.json").json()["paths"]
    assert "/v1/demo/frames" in paths and "/viewer" not in paths
    schema = paths["/v1/demo/frames"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    assert schema["properties"]["count"]["maximum"] == 8
