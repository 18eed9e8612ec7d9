"""The NeuroNCAP model-server endpoints over a real loopback server, with full-size frames."""

from __future__ import annotations

import base64
import io
import math
import pickle
import subprocess
import sys

import httpx
import numpy as np
import pytest
import torch

from prismad.config import CAMERA_NAMES, DET_CLASSES
from prismad.camera import default_rig
from prismad.preprocess import preprocess_frame
from serving.app import create_app
from serving.config import ServingConfig
from tests.serving_helpers import live_server, plan_direct

ATOL, RTOL = 1e-4, 1e-4
H, W = 900, 1600


@pytest.fixture(scope="module")
def server(xs_checkpoint):
    config = ServingConfig(model=str(xs_checkpoint), backend="torch", max_batch_size=4,
                           max_queue_delay_ms=2, threads=4, warmup=True)
    app = create_app(config)
    with live_server(app) as url:
        assert app.state.service.wait_ready(60)
        with httpx.Client(base_url=url, timeout=60) as http:
            yield app, http


def full_frame(seed: int, h: int = H, w: int = W) -> list[np.ndarray]:
    """Six smooth RGB images at NeuroNCAP's full size (cheap to make, differ by seed)."""
    rng = np.random.default_rng(seed)
    yy = np.arange(h, dtype=np.int32)[:, None]
    xx = np.arange(w, dtype=np.int32)[None, :]
    out = []
    for _ in CAMERA_NAMES:
        a, b, c = (int(v) for v in rng.integers(0, 256, 3))
        img = np.empty((h, w, 3), np.uint8)
        img[..., 0] = (a + xx // 3) % 256
        img[..., 1] = (b + yy // 2) % 256
        img[..., 2] = (c + (xx + yy) // 5) % 256
        out.append(img)
    return out


def blob(obj) -> str:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return base64.b64encode(buf.getvalue()).decode()


def rig():
    ks, ts = default_rig()
    ks = ks.copy()
    ks[:, 0, 2] += 7.0  # a calibration unlike the default rig: the server must use this one
    return ks, ts


def canbus(speed: float, yaw_rate: float) -> list[float]:
    return ([0.0] * 3 + [1.0, 0.0, 0.0, 0.0] + [0.3, 0.1, 9.81] + [0.0, 0.0, yaw_rate]
            + [speed, 0.0, 0.0])


def pose(x: float, yaw: float = 0.0) -> list[list[float]]:
    c, s = math.cos(yaw), math.sin(yaw)
    return [[c, -s, 0, x], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]


def payload(images, step: int, timestamp: int, command: int = 2) -> dict:
    ks, ts = rig()
    speed, yaw_rate = 5.0 + step, 0.05 * step
    return {
        "images": {n: blob(torch.from_numpy(im)) for n, im in zip(CAMERA_NAMES, images)},
        "ego2world": pose(2.5 * step, 0.02 * step),
        "canbus": canbus(speed, yaw_rate),
        "timestamp": timestamp,
        "command": command,
        "calibration": {"camera2image": {n: k.tolist() for n, k in zip(CAMERA_NAMES, ks)},
                        "camera2ego": {n: t.tolist() for n, t in zip(CAMERA_NAMES, ts)},
                        "lidar2ego": np.eye(4).tolist()},
    }


def reference_row(cfg, images, body) -> dict:
    """What the server should feed the model, written without the serving code."""
    ks, ts = rig()
    pix, ego2img = preprocess_frame(images, ks, ts, cfg.image_height, cfg.image_width)
    c = body["canbus"]
    steer = math.atan(2.588 * c[12] / c[13])
    return {"images": pix, "ego2img": ego2img, "command": np.int64(body["command"]),
            "ego_status": np.asarray(c[7:16] + [steer], np.float32),
            "ego2world": np.asarray(body["ego2world"], np.float32),
            "top_k": np.int64(cfg.default_top_k), "expert_mask": np.ones(3, bool)}


def test_runs_with_reset_equal_the_planner(server, xs_planner, xs_cfg):
    app, http = server
    assert http.get("/alive").json() is True
    runs = {"a": ([0, 500_000, 1_000_000], [2, 1, 2]), "b": ([0, 500_000], [0, 2])}
    for run, (stamps, commands) in runs.items():
        assert http.post("/reset").json() is True
        frames = [full_frame(10 * len(run) + i + ord(run)) for i in range(len(stamps))]
        bodies = [payload(f, i, t, cmd) for i, (f, t, cmd) in
                  enumerate(zip(frames, stamps, commands))]
        answers = []
        for body in bodies:
            r = http.post("/infer", json=body)
            assert r.status_code == 200, r.text
            answers.append(r.json())
        rows = [reference_row(xs_cfg, f, b) for f, b in zip(frames, bodies)]
        ref = plan_direct(xs_planner, rows, stamps)  # the run is one sequence, from a fresh state
        for ans, o in zip(answers, ref):
            traj = np.asarray(ans["trajectory"])
            assert traj.shape == (6, 2)
            # the plan in the ego frame, x forward / y left (no axis swap or flip)
            np.testing.assert_allclose(traj, o["plan"][0], atol=ATOL, rtol=RTOL)
            aux = ans["aux_outputs"]
            a = xs_cfg.planner.num_agents
            bev = np.asarray(aux["objects_in_bev"])
            assert bev.shape == (a, 5)
            box = o["agent_boxes"][0]
            np.testing.assert_allclose(bev[:, :4], box[:, [0, 1, 3, 4]], atol=ATOL, rtol=RTOL)
            np.testing.assert_allclose(bev[:, 4], np.arctan2(box[:, 6], box[:, 7]), atol=1e-3)
            assert np.asarray(aux["future_trajs"]).shape == (a, 6, 12, 2)
            assert set(aux["object_classes"]) <= set(DET_CLASSES)
            assert len(aux["object_scores"]) == len(aux["object_ids"]) == a
    # the second run started afresh (its timestamps went back to 0 without a 409) and the
    # history mattered within a run: frame 1 differs from the same frame without a state
    fresh = plan_direct(xs_planner, rows, fresh_each=True)
    assert not np.allclose(np.asarray(answers[1]["aux_outputs"]["object_scores"]),
                           fresh[1]["agent_scores"][0], atol=1e-6)


class Evil:
    """Unpickling this creates a file: a payload that must never run."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def small_payload(images=None) -> dict:
    body = payload(images or full_frame(1, 90, 160), 0, 0)
    ks = [[[100.0, 0, 80], [0, 100.0, 45], [0, 0, 1]]] * 6
    body["calibration"]["camera2image"] = dict(zip(CAMERA_NAMES, ks))
    return body


def test_non_tensor_payloads_are_refused(server, tmp_path):
    _, http = server
    marker = tmp_path / "pwned"
    raw_pickle = base64.b64encode(pickle.dumps(Evil(marker))).decode()
    cases = {
        "torch.save of an object": (blob(Evil(marker)), "refused"),
        "a bare pickle": (raw_pickle, "torch.save"),
        "a dict of tensors": (blob({"x": torch.zeros(2, 2, 3, dtype=torch.uint8)}), "tensor"),
        "channels first": (blob(torch.zeros(3, 90, 160, dtype=torch.uint8)), "(h, w, 3)"),
        "int32 pixels": (blob(torch.zeros(90, 160, 3, dtype=torch.int32)), "dtype"),
        "float out of [0, 1]": (blob(torch.full((90, 160, 3), 2.0)), "[0, 1]"),
        "not base64": ("%%%", "base64"),
    }
    for what, (data, word) in cases.items():
        body = small_payload()
        body["images"]["CAM_FRONT"] = data
        r = http.post("/infer", json=body)
        assert r.status_code == 400, (what, r.text)
        assert word in r.json()["detail"], (what, r.text)
        assert not marker.exists(), what
    # the payload is live: plain unpickling would have run it
    other = tmp_path / "would-run"
    pickle.loads(pickle.dumps(Evil(other)))
    assert other.exists()
    # float images in [0, 1] and any sent size are fine
    frame = [im.astype(np.float32) / 255.0 for im in full_frame(2, 90, 160)]
    body = small_payload()
    body["images"] = {n: blob(torch.from_numpy(im)) for n, im in zip(CAMERA_NAMES, frame)}
    assert http.post("/reset").json() is True
    r = http.post("/infer", json=body)
    assert r.status_code == 200, r.text
    # schema errors name the field
    body = small_payload()
    body["canbus"] = [0.0] * 3
    r = http.post("/infer", json=body)
    assert r.status_code == 422 and "canbus" in r.json()["detail"]
    del body["canbus"]
    body["calibration"]["camera2ego"].pop("CAM_BACK")
    r = http.post("/infer", json=dict(body, canbus=canbus(1, 0)))
    assert r.status_code == 422 and "CAM_BACK" in r.json()["detail"]


def test_without_torch_a_clear_error_and_no_import(server, monkeypatch):
    _, http = server
    code = ("import sys; import serving.app, serving.api_kserve, serving.api_neuroncap; "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"  # the adapters import torch lazily
    monkeypatch.setitem(sys.modules, "torch", None)  # `import torch` now fails
    r = http.post("/infer", json={"images": {}})
    assert r.status_code == 501 and "PyTorch" in r.json()["detail"]


def test_a_frame_is_parsed_and_decoded_in_one_pool_job(server, pool_jobs):
    """One decode-pool hop per NeuroNCAP frame (parse, tensors, preprocessing in one job, the
    six tensors in parallel on the image pool); a frame refused inside the job leaves no hold
    behind."""
    app, http = server
    service = app.state.service
    jobs = pool_jobs(service)
    assert http.post("/reset").json() is True
    r = http.post("/infer", json=small_payload())
    assert r.status_code == 200, r.text
    assert jobs == ["_frame_job"]
    body = small_payload()
    body["calibration"]["camera2ego"].pop("CAM_BACK")
    r = http.post("/infer", json=body)
    assert r.status_code == 422 and "CAM_BACK" in r.json()["detail"]
    assert jobs == ["_frame_job"] * 2
    engine = service.engine
    assert not engine._holds and not engine._decoding


def test_openapi_documents_the_infer_body(server):
    _, http = server
    doc = http.get("/openapi.json").json()
    body = doc["paths"]["/infer"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    schemas = doc["components"]["schemas"]
    assert body == {"$ref": "#/components/schemas/NeuroncapInput"}
    fields = set(schemas["NeuroncapInput"]["properties"])
    assert {"images", "canbus", "calibration", "ego2world"} <= fields
    refs = [v["$ref"].rsplit("/", 1)[-1] for v in _refs(schemas["NeuroncapInput"])]
    assert refs and all(r in schemas for r in refs)  # every nested model is in components


def _refs(node):
    if isinstance(node, dict):
        if "$ref" in node:
            yield node
        for v in node.values():
            yield from _refs(v)
    elif isinstance(node, list):
        for v in node:
            yield from _refs(v)
