"""The HTTP service: native API, errors, sequences, keys, metrics (TestClient and loopback)."""

from __future__ import annotations

import json
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from prismad.checkpoint import save_checkpoint
from prismad.config import CAMERA_NAMES
from prismad.planner import TorchPlanner
from serving.app import create_app
from serving.config import ServingConfig
from tests.serving_helpers import (encoded_frame, json_frame, live_server, multipart_files,
                                   plan_direct, reference_inputs)
from tests.test_serving_engine import RecordingPlanner

ATOL = 1e-4


@pytest.fixture(scope="module")
def ckpt(xs_model, tmp_path_factory):
    return save_checkpoint(xs_model, tmp_path_factory.mktemp("xs_ckpt"))


@pytest.fixture(scope="module")
def planner(ckpt):
    return TorchPlanner.from_checkpoint(ckpt)


def make_config(ckpt, **kw) -> ServingConfig:
    base = dict(model=str(ckpt), backend="torch", max_batch_size=8, max_queue_delay_ms=5,
                threads=2, warmup=True)
    base.update(kw)
    return ServingConfig(**base)


@pytest.fixture(scope="module")
def client(ckpt):
    app = create_app(make_config(ckpt))  # loads the checkpoint like `prismad serve`
    with TestClient(app) as c:
        assert app.state.service.wait_ready(60)
        yield c


def post_frame(client, images, meta, headers=None):
    return client.post("/v1/plan", files=multipart_files(images, meta), headers=headers)


def assert_plan(body, ref, row=0):
    np.testing.assert_allclose(body["trajectory"], ref["plan"][row], atol=ATOL)
    np.testing.assert_allclose(body["plan_mode_scores"], ref["plan_mode_scores"][row], atol=ATOL)
    np.testing.assert_allclose(list(body["routing"]["planning"].values()), ref["route_plan"][row],
                               atol=ATOL)


# -- operations ----------------------------------------------------------------------------
def test_health_ready_and_request_id(client):
    assert client.get("/healthz").json() == {"status": "ok"}
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json()["status"] == "ready"
    assert client.get("/healthz", headers={"X-Request-ID": "abc-123"}).headers["x-request-id"] \
        == "abc-123"
    assert len(client.get("/healthz").headers["x-request-id"]) == 32  # generated


def test_not_ready_until_loaded(ckpt):
    gate = threading.Event()

    class SlowPlanner(RecordingPlanner):
        def plan(self, inputs, state):
            assert gate.wait(10)
            return super().plan(inputs, state)

    app = create_app(make_config(ckpt), planners=[SlowPlanner(TorchPlanner.from_checkpoint(ckpt))])
    with TestClient(app) as c:
        assert c.get("/healthz").status_code == 200
        r = c.get("/readyz")
        assert r.status_code == 503 and r.json()["status"] == "loading"
        r = post_frame(c, encoded_frame(0), {"command": 2})
        assert r.status_code == 503 and "Retry-After" in r.headers
        gate.set()
        assert app.state.service.wait_ready(30)
        assert c.get("/readyz").status_code == 200


def test_model_metadata_says_which_decode_is_on(client, ckpt):
    doc = client.get("/v1/model").json()
    d = doc["decode"]
    assert d["fast_decode"] is True and d["jpeg_reduction"].startswith("1/")
    assert "INTER_AREA" in d["resize"] and d["native_image"] == "1600x900"
    app = create_app(make_config(ckpt, fast_decode=False))
    with TestClient(app) as c:
        assert app.state.service.wait_ready(60)
        assert c.get("/v1/model").json()["decode"]["jpeg_reduction"] == "none (full decode)"


def test_openapi_documents_both_body_types(client):
    doc = client.get("/openapi.json").json()
    content = doc["paths"]["/v1/plan"]["post"]["requestBody"]["content"]
    assert set(content) == {"application/json", "multipart/form-data"}
    assert set(CAMERA_NAMES) <= set(content["multipart/form-data"]["schema"]["properties"])
    schemas = doc["components"]["schemas"]
    assert "JsonFrame" in schemas and "CameraCalibration" in schemas and "BatchRequest" in schemas
    assert "top_k" in schemas["JsonFrame"]["properties"]
    assert "/v1/sequences/{sequence_id}" in doc["paths"]
    assert "PlanResponse" in doc["components"]["schemas"]


# -- planning ------------------------------------------------------------------------------
def test_multipart_and_json_equal_the_planner(client, planner, xs_cfg):
    images = encoded_frame(1)
    ego_status = list(np.linspace(-1, 1, 10))
    meta = {"command": "left", "ego_status": ego_status, "top_k": 2,
            "include": ["agents", "map", "plan_modes"]}
    r1 = post_frame(client, images, meta)
    assert r1.status_code == 200, r1.text
    r2 = client.post("/v1/plan", json=json_frame(images, meta))
    assert r2.status_code == 200, r2.text
    ref = plan_direct(planner, [reference_inputs(xs_cfg, images, command=1, top_k=2,
                                                 ego_status=ego_status)])[0]
    for r in (r1, r2):
        body = r.json()
        assert_plan(body, ref)
        assert body["command"] == "left" and body["model"]["backend"] == "torch"
        assert body["model"]["id"] == planner.model_id
        assert set(body["routing"]["motion"]) == {"interaction", "geometry", "intent"}
        active = [n for n, a in zip(planner.expert_names, ref["expert_active"][0]) if a]
        assert body["active_experts"] == active
        assert len(body["agents"]) == xs_cfg.planner.num_agents
        agent = body["agents"][0]
        np.testing.assert_allclose(agent["motion"][0]["trajectory"], ref["agent_motion"][0, 0, 0],
                                   atol=ATOL)
        assert agent["class_name"] and len(body["map"]) == xs_cfg.num_map_out
        assert np.shape(body["plan_modes"]) == (6, 6, 2)
        assert set(body["timing_ms"]) == {"decode", "queue", "inference", "total"}
        assert body["timing_ms"]["total"] >= body["timing_ms"]["inference"]
    assert "agents" not in post_frame(client, images, {"command": 1}).json()


def test_a_v1_frame_is_parsed_and_decoded_in_one_pool_job(client, monkeypatch, pool_jobs):
    """One decode-pool hop per /v1 frame (multipart and JSON), its sequence named inside the
    job; a frame refused there (bad meta, the key's sequence cap) leaves no hold behind."""
    service = client.app.state.service
    engine = service.engine
    jobs = pool_jobs(service)
    images = encoded_frame(2)
    seq = {"command": 2, "sequence_id": "one-hop", "sequence_start": True, "timestamp_us": 0}
    assert post_frame(client, images, seq).status_code == 200
    assert jobs == ["_frame_job"]
    jobs.clear()
    r = client.post("/v1/plan", json=json_frame(images, {**seq, "sequence_start": False,
                                                         "timestamp_us": 500_000}))
    assert r.status_code == 200, r.text
    assert r.json()["sequence"]["state_valid"] and jobs == ["_frame_job"]
    r = post_frame(client, images, {"command": 7})
    assert r.status_code == 422 and "command" in r.text
    monkeypatch.setattr(engine.options, "max_sequences_per_key", 0)
    r = post_frame(client, images, {**seq, "sequence_id": "over-the-cap"})
    assert r.status_code == 429 and "sequence_id" in r.text
    assert not engine._holds and not engine._decoding
    assert client.delete("/v1/sequences/one-hop").status_code == 204


def test_expert_mask_restricts_routing(client, planner, xs_cfg):
    images = encoded_frame(2)
    r = post_frame(client, images, {"command": 0, "experts": ["interaction", "intent"]})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["routing"]["planning"]["geometry"] == 0.0
    assert "geometry" not in body["active_experts"]
    ref = plan_direct(planner, [reference_inputs(xs_cfg, images, command=0,
                                                 expert_mask=[True, False, True])])[0]
    assert_plan(body, ref)


def test_batch_endpoint_isolates_bad_frames(client, planner, xs_cfg):
    good = [encoded_frame(10 + i) for i in range(3)]
    frames = [json_frame(good[0], {"command": 2}),
              json_frame(good[1], {"command": 0, "top_k": 9}),  # bad: top_k
              json_frame(good[2], {"command": 1}),
              {"command": 2, "images": {"CAM_FRONT": "AAAA"}}]  # bad: cameras missing
    r = client.post("/v1/plan/batch", json={"frames": frames})
    assert r.status_code == 200, r.text
    res = r.json()["results"]
    assert [e["status"] for e in res] == [200, 422, 200, 422]
    assert "top_k" in res[1]["error"] and "frames[1]" in res[1]["error"]
    assert "CAM_FRONT_RIGHT" in res[3]["error"]
    for i, cmd in ((0, 2), (2, 1)):
        ref = plan_direct(planner, [reference_inputs(xs_cfg, good[i], command=cmd)])[0]
        assert_plan(res[i]["result"], ref)
    # multipart batch: parts <index>.meta / <index>.<CAMERA>
    files = multipart_files(good[0], {"command": 2}, "0.") + multipart_files(
        good[2], {"command": 1}, "1.")
    r = client.post("/v1/plan/batch", files=files)
    assert r.status_code == 200, r.text
    res = r.json()["results"]
    assert res[0]["result"]["batch_size"] == 2  # the frames of one request share a batch
    assert_plan(res[1]["result"], plan_direct(planner, [reference_inputs(xs_cfg, good[2], 1)])[0])


def test_sequences_over_http(client, planner, xs_cfg):
    frames = [encoded_frame(20 + i) for i in range(3)]
    ts = [1_000_000, 1_500_000, 2_000_000]
    bodies = []
    for i in range(3):
        r = post_frame(client, frames[i], {"command": 2, "sequence_id": "seq-h",
                                           "sequence_start": i == 0, "timestamp_us": ts[i]})
        assert r.status_code == 200, r.text
        bodies.append(r.json())
    ref = plan_direct(planner, [reference_inputs(xs_cfg, f) for f in frames], ts)
    for b, o in zip(bodies, ref):
        assert_plan(b, o)
    assert [b["sequence"]["state_valid"] for b in bodies] == [False, True, True]
    # stale frame
    r = post_frame(client, frames[0], {"command": 2, "sequence_id": "seq-h",
                                       "timestamp_us": 1_200_000})
    assert r.status_code == 409 and "timestamp_us" in r.json()["detail"]
    # retry of the last frame: the same answer
    r = post_frame(client, frames[2], {"command": 2, "sequence_id": "seq-h",
                                       "timestamp_us": ts[2]})
    assert r.json()["sequence"]["replayed"] and r.json()["trajectory"] == bodies[2]["trajectory"]
    assert client.delete("/v1/sequences/seq-h").status_code == 204
    assert client.delete("/v1/sequences/seq-h").status_code == 404
    r = post_frame(client, frames[0], {"command": 2, "sequence_id": "seq-h",
                                       "timestamp_us": 2_500_000})
    seq = r.json()["sequence"]
    assert seq["state_reset"] and seq["reset_reason"] == "unknown_sequence"


def _bad_cases(images):
    png = images["CAM_FRONT"]
    five = {k: v for k, v in images.items() if k != "CAM_BACK_RIGHT"}
    renamed = dict(five, CAM_SIDE=png)
    return [
        # (multipart parts or json, expected status, text the message must contain)
        (multipart_files(five, {"command": 2}), 422, "CAM_BACK_RIGHT"),
        (multipart_files(renamed, {"command": 2}), 422, "CAM_SIDE"),
        (multipart_files(dict(images, CAM_FRONT=b"not an image"), {"command": 2}), 400,
         "CAM_FRONT"),
        (multipart_files(dict(images, CAM_BACK=png[:40]), {"command": 2}), 400, "CAM_BACK"),
        (multipart_files(images, {"command": 2, "top_k": 4}), 422, "meta.top_k"),
        (multipart_files(images, {"command": 0, "top_k": 0}), 422, "meta.top_k"),
        (multipart_files(images, {"command": "north"}), 422, "meta.command"),
        (multipart_files(images, {"command": 7}), 422, "meta.command"),
        (multipart_files(images, {"command": 2, "experts": ["geometry"]}), 422, "meta.experts"),
        (multipart_files(images, {"command": 2, "experts": ["fast"]}), 422, "meta.experts"),
        (multipart_files(images, {"command": 2, "ego2world": [[1, 0, 0, 0]] * 3}), 422,
         "meta.ego2world"),
        (multipart_files(images, {"command": 2, "ego_status": [0.0] * 9}), 422,
         "meta.ego_status"),
        (multipart_files(images, {"command": 2, "calibration": {"CAM_FRONT": {
            "intrinsics": [[1, 0], [0, 1]], "camera2ego": np.eye(4).tolist()}}}), 422,
         "meta.calibration.CAM_FRONT.intrinsics"),
        (multipart_files(images, {"command": 2, "sequence_id": "x"}), 422, "timestamp_us"),
        (multipart_files(images, {"command": 2, "colour": "red"}), 422, "meta.colour"),
        ({"content": json.dumps(json_frame(images, {"command": 2,
                                                   "ego_status": [float("nan")] * 10})).encode(),
          "headers": {"content-type": "application/json"}}, 422, "ego_status"),
        ({"json": dict(json_frame(images, {"command": 2}),
                       images=dict(json_frame(images, {})["images"], CAM_BACK="%%%"))}, 400,
         "images.CAM_BACK"),
        ({"content": b"{not json", "headers": {"content-type": "application/json"}}, 400, "JSON"),
        ({"content": b"hello", "headers": {"content-type": "text/plain"}}, 415, "content-type"),
    ]


def test_malformed_inputs_get_4xx_naming_the_field(client, planner, xs_cfg):
    images = encoded_frame(30)
    for case, status, needle in _bad_cases(images):
        kwargs = case if isinstance(case, dict) else {"files": case}
        r = client.post("/v1/plan", **kwargs)
        assert r.status_code == status, (needle, r.status_code, r.text)
        assert needle in r.json()["detail"], (needle, r.json())
    # ... and the server still answers, correctly
    r = post_frame(client, images, {"command": 2})
    assert r.status_code == 200
    assert_plan(r.json(), plan_direct(planner, [reference_inputs(xs_cfg, images)])[0])


def test_body_limit_413(ckpt):
    app = create_app(make_config(ckpt, max_frame_body_mb=0.001))
    with TestClient(app) as c:
        assert app.state.service.wait_ready(60)
        r = post_frame(c, encoded_frame(0, h=64, w=128), {"command": 2})
        assert r.status_code == 413 and "limit" in r.json()["detail"]
        assert c.get("/healthz").status_code == 200


def test_api_keys_enforced_and_sequences_isolated(ckpt, tmp_path):
    keys = tmp_path / "keys"
    keys.write_text("# team keys\nalice:key-a\nbob:key-b\n")
    app = create_app(make_config(ckpt, api_key_file=str(keys)))
    a = {"Authorization": "Bearer key-a"}
    b = {"Authorization": "Bearer key-b"}
    images = encoded_frame(40)
    with TestClient(app) as c:
        assert app.state.service.wait_ready(60)
        assert post_frame(c, images, {"command": 2}).status_code == 401
        r = post_frame(c, images, {"command": 2}, headers={"Authorization": "Bearer nope"})
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        assert c.get("/healthz").status_code == 200  # operations stay open
        seq = {"command": 2, "sequence_id": "shared", "timestamp_us": 5_000_000,
               "sequence_start": True}
        assert post_frame(c, images, seq, headers=a).status_code == 200
        # bob's "shared" is another sequence: no 409, no access to alice's state
        r = post_frame(c, images, {"command": 2, "sequence_id": "shared",
                                   "timestamp_us": 1_000_000}, headers=b)
        assert r.status_code == 200 and r.json()["sequence"]["reset_reason"] == "unknown_sequence"
        assert c.delete("/v1/sequences/shared", headers=b).status_code == 204  # bob's own
        assert c.delete("/v1/sequences/shared", headers=b).status_code == 404
        r = post_frame(c, images, {"command": 2, "sequence_id": "shared",
                                   "timestamp_us": 4_000_000}, headers=a)
        assert r.status_code == 409  # alice's sequence is untouched
        assert c.delete("/v1/sequences/shared", headers=a).status_code == 204


def test_metrics_exposed(client):
    post_frame(client, encoded_frame(50), {"command": 2})
    client.post("/v1/plan", content=b"x", headers={"content-type": "text/plain"})
    text = client.get("/metrics").text
    assert 'prismad_requests_total{route="/v1/plan",status="200"}' in text
    assert 'prismad_requests_total{route="/v1/plan",status="415"}' in text
    assert "prismad_batch_size_bucket" in text and "prismad_inference_seconds_bucket" in text
    assert 'prismad_expert_activations_total{expert="interaction"}' in text
    assert "prismad_queue_depth" in text and "prismad_active_sequences" in text
    assert "prismad_queue_time_seconds_bucket" in text


# -- a real server on loopback -------------------------------------------------------------
def _batch_sizes_seen(metrics_text: str) -> float:
    for line in metrics_text.splitlines():
        if line.startswith("prismad_batch_size_bucket") and 'le="1.0"' in line:
            return float(line.split()[-1])
    raise AssertionError("no batch-size histogram")


def _count(metrics_text: str, name: str) -> float:
    for line in metrics_text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[-1])
    raise AssertionError(name)


def test_loopback_concurrency_batches_and_sequences_stay_apart(ckpt, planner, xs_cfg):
    app = create_app(make_config(ckpt, max_queue_delay_ms=50, max_batch_size=8))
    seqs = {s: [encoded_frame(100 * k + i) for i in range(3)] for k, s in enumerate("ab", 1)}
    ts = [0, 500_000, 1_000_000]
    stateless = [encoded_frame(300 + i) for i in range(6)]
    with live_server(app) as url:
        assert app.state.service.wait_ready(60)
        with httpx.Client(base_url=url, timeout=30) as http:
            def send(images, meta):
                r = http.post("/v1/plan", files=multipart_files(images, meta))
                assert r.status_code == 200, r.text
                return r.json()

            def run_seq(s):
                return [send(seqs[s][i], {"command": 2, "sequence_id": s, "timestamp_us": ts[i],
                                          "sequence_start": i == 0}) for i in range(3)]

            with ThreadPoolExecutor(8) as pool:
                seq_futs = {s: pool.submit(run_seq, s) for s in seqs}
                free = [pool.submit(send, im, {"command": 1}) for im in stateless]
                seq_bodies = {s: f.result() for s, f in seq_futs.items()}
                free_bodies = [f.result() for f in free]
            metrics = http.get("/metrics").text
    # concurrent requests were batched: fewer model calls than frames
    calls = _count(metrics, "prismad_batch_size_count")
    frames = _count(metrics, "prismad_batch_size_sum")
    assert frames >= 12 and calls < frames
    assert max(b["batch_size"] for b in free_bodies) > 1
    for s, bodies in seq_bodies.items():  # equal to running each sequence alone
        ref = plan_direct(planner, [reference_inputs(xs_cfg, f) for f in seqs[s]], ts)
        for b, o in zip(bodies, ref):
            assert_plan(b, o)
    for b, im in zip(free_bodies, stateless):
        assert_plan(b, plan_direct(planner, [reference_inputs(xs_cfg, im, command=1)])[0])


def test_loopback_full_queue_503_and_accepted_requests_complete(ckpt, planner, xs_cfg):
    gate = threading.Event()
    rec = RecordingPlanner(planner)
    app = create_app(make_config(ckpt, max_batch_size=1, max_queue_delay_ms=0, max_queue_size=2,
                                 max_requests_in_flight=16),  # the model queue answers 503 here
                     planners=[rec])
    images = [encoded_frame(400 + i) for i in range(4)]
    with live_server(app) as url:
        assert app.state.service.wait_ready(60)
        rec.gate, rec.entered = gate, threading.Event()  # hold the worker from now on
        with httpx.Client(base_url=url, timeout=30) as http, ThreadPoolExecutor(4) as pool:
            def send(im):
                return http.post("/v1/plan", files=multipart_files(im, {"command": 2}))

            accepted = [pool.submit(send, images[0])]
            assert rec.entered.wait(10)
            accepted += [pool.submit(send, im) for im in images[1:3]]
            t0 = time.time()
            while app.state.service.engine.queue_depth < 2 and time.time() - t0 < 10:
                time.sleep(0.01)
            t0 = time.perf_counter()
            r = send(images[3])
            assert time.perf_counter() - t0 < 1.0  # at once, not after the queue drains
            assert r.status_code == 503 and int(r.headers["retry-after"]) >= 1
            assert "queue full" in r.json()["detail"]
            gate.set()
            results = [f.result() for f in accepted]
    for res, im in zip(results, images):
        assert res.status_code == 200
        assert_plan(res.json(), plan_direct(planner, [reference_inputs(xs_cfg, im)])[0])


@pytest.fixture(scope="module", autouse=True)
def _restore_torch_threads():
    import torch

    n = torch.get_num_threads()  # TorchPlanner(threads=...) sets the process-wide pool
    yield
    torch.set_num_threads(n)


def test_batch_with_frames_of_one_sequence_applies_them_in_order(client, planner, xs_cfg):
    imgs = [encoded_frame(60 + i) for i in range(2)]
    metas = [{"command": 2, "sequence_id": "batch-seq", "timestamp_us": 0, "sequence_start": True},
             {"command": 2, "sequence_id": "batch-seq", "timestamp_us": 500_000,
              "sequence_end": True}]
    # listed out of order: the engine still applies them by timestamp, one per model call
    frames = [json_frame(imgs[1], metas[1]), json_frame(imgs[0], metas[0])]
    res = client.post("/v1/plan/batch", json={"frames": frames}).json()["results"]
    assert [e["status"] for e in res] == [200, 200]
    ref = plan_direct(planner, [reference_inputs(xs_cfg, im) for im in imgs], [0, 500_000])
    assert_plan(res[1]["result"], ref[0])
    assert_plan(res[0]["result"], ref[1])
    assert res[0]["result"]["sequence"]["state_valid"] and res[0]["result"]["batch_size"] == 1
    assert not client.app.state.service.engine.has_sequence("", "batch-seq")  # ended


def test_one_log_line_per_request_with_its_id(client, caplog):
    import logging

    with caplog.at_level(logging.INFO, logger="prismad.serving.access"):
        r = post_frame(client, encoded_frame(70), {"command": 2, "sequence_id": "log-seq",
                                                  "timestamp_us": 0, "sequence_start": True},
                       headers={"X-Request-ID": "req-42"})
    assert r.headers["x-request-id"] == "req-42" and r.json()["request_id"] == "req-42"
    lines = [rec.getMessage() for rec in caplog.records if rec.name == "prismad.serving.access"]
    assert len(lines) == 1
    assert "rid=req-42 POST /v1/plan 200" in lines[0] and "seq=log-seq" in lines[0]


def test_a_frame_refused_after_its_meta_is_parsed_logs_its_sequence(client, caplog, monkeypatch):
    import logging

    monkeypatch.setattr(client.app.state.service.engine.options, "max_sequences_per_key", 0)
    with caplog.at_level(logging.INFO, logger="prismad.serving.access"):
        r = post_frame(client, encoded_frame(71), {"command": 2, "sequence_id": "refused-seq",
                                                  "timestamp_us": 0, "sequence_start": True})
    assert r.status_code == 429
    lines = [rec.getMessage() for rec in caplog.records if rec.name == "prismad.serving.access"]
    assert len(lines) == 1 and "429" in lines[0] and "seq=refused-seq" in lines[0]
