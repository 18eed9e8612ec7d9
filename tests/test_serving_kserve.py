"""KServe v2 / Open Inference Protocol with ``tritonclient.http`` against a loopback uvicorn."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest

from prismad.config import get_config
from prismad.interface import input_specs, output_specs
from serving.app import create_app
from serving.config import ServingConfig
from tests.conftest import make_inputs
from tests.serving_helpers import live_server, plan_direct

httpclient = pytest.importorskip("tritonclient.http")
from tritonclient.utils import InferenceServerException  # noqa: E402

ATOL = 1e-4
RTOL = 1e-4  # batched vs batch-1 runs differ in float rounding


@pytest.fixture(scope="module")
def server(xs_checkpoint):
    config = ServingConfig(model=str(xs_checkpoint), backend="torch", max_batch_size=4,
                           max_queue_delay_ms=5, threads=2, warmup=True)
    app = create_app(config)
    with live_server(app) as url:
        assert app.state.service.wait_ready(60)
        yield app, url


@pytest.fixture()
def triton(server):
    client = httpclient.InferenceServerClient(url=server[1].removeprefix("http://"))
    yield client
    client.close()


def rows_of(cfg, batch: int, seed: int, full: bool = True) -> list[dict]:
    """Model-ready frames (numpy, no batch dimension); ``full=False`` leaves the defaults."""
    t = make_inputs(cfg, batch, seed=seed, top_k=[1 + (seed + i) % 3 for i in range(batch)])
    rows = []
    for i in range(batch):
        row = {k: v[i].numpy() for k, v in t.items() if k != "dt"}
        if not full:
            row["ego_status"] = np.zeros(10, np.float32)
            row["ego2world"] = np.eye(4, dtype=np.float32)
            row["top_k"] = np.int64(cfg.default_top_k)
            row["expert_mask"] = np.ones(3, bool)
        rows.append(row)
    return rows


def make_request(rows: list[dict], binary: bool, names=None, timestamps=None):
    specs = {s.name: s for s in input_specs(get_config("xs"))}
    names = names or ["images", "ego2img", "command", "ego_status", "ego2world", "top_k",
                      "expert_mask"]
    inputs = []
    for n in names:
        arr = np.stack([np.asarray(r[n], specs[n].numpy_dtype) for r in rows])
        inp = httpclient.InferInput(n, list(arr.shape), specs[n].kserve_datatype)
        inp.set_data_from_numpy(arr, binary_data=binary)
        inputs.append(inp)
    if timestamps is not None:
        inp = httpclient.InferInput("timestamp_us", [len(rows)], "INT64")
        inp.set_data_from_numpy(np.asarray(timestamps, np.int64), binary_data=binary)
        inputs.append(inp)
    return inputs


def test_live_ready_and_server_metadata(triton):
    assert triton.is_server_live()
    assert triton.is_server_ready()
    assert triton.is_model_ready("prismad")
    assert triton.is_model_ready("prismad", "1")
    assert not triton.is_model_ready("other")
    meta = triton.get_server_metadata()
    assert meta["name"] == "prismad"
    assert {"binary_tensor_data", "sequence"} <= set(meta["extensions"])


def test_model_metadata(triton, xs_cfg):
    meta = triton.get_model_metadata("prismad")
    assert meta["name"] == "prismad" and meta["versions"] == ["1"]
    inputs = {t["name"]: t for t in meta["inputs"]}
    h, w = xs_cfg.image_height, xs_cfg.image_width
    assert inputs["images"] == {"name": "images", "datatype": "UINT8", "shape": [-1, 6, h, w, 3]}
    assert inputs["ego2img"]["datatype"] == "FP32" and inputs["ego2img"]["shape"] == [-1, 6, 4, 4]
    assert inputs["command"] == {"name": "command", "datatype": "INT64", "shape": [-1]}
    assert inputs["expert_mask"]["datatype"] == "BOOL"
    assert inputs["timestamp_us"]["shape"] == [-1]
    assert "dt" not in inputs and not any(n.startswith("state_") for n in inputs)
    outputs = {t["name"]: t for t in meta["outputs"]}
    assert list(outputs) == [s.name for s in output_specs(xs_cfg)]
    assert outputs["plan"] == {"name": "plan", "datatype": "FP32", "shape": [-1, 6, 2]}
    assert outputs["expert_active"]["datatype"] == "BOOL"
    assert outputs["agent_labels"]["datatype"] == "INT64"
    config = triton.get_model_config("prismad")
    optional = {i["name"]: i["optional"] for i in config["input"]}
    assert not optional["images"] and optional["ego_status"] and optional["timestamp_us"]
    assert triton.get_model_metadata("prismad", "1")["name"] == "prismad"
    with pytest.raises(InferenceServerException) as e:
        triton.get_model_metadata("nope")
    assert e.value.status() == "404"


def test_infer_binary_batch_equals_the_planner(server, triton, xs_planner, xs_cfg):
    engine = server[0].state.service.engine
    rows = rows_of(xs_cfg, 3, seed=1)
    calls = sum(engine.calls)
    result = triton.infer("prismad", make_request(rows, binary=True))  # all outputs, binary
    assert sum(engine.calls) - calls < 3  # the rows were batched in the engine
    ref = plan_direct(xs_planner, rows, fresh_each=True)
    plan = result.as_numpy("plan")
    assert plan.shape == (3, 6, 2) and plan.dtype == np.float32
    for name in ("plan", "plan_mode_scores", "route_plan", "agent_motion"):
        np.testing.assert_allclose(result.as_numpy(name),
                                   np.concatenate([r[name] for r in ref]), atol=ATOL, rtol=RTOL)
    np.testing.assert_array_equal(result.as_numpy("expert_active"),
                                  np.concatenate([r["expert_active"] for r in ref]))
    np.testing.assert_array_equal(result.as_numpy("agent_labels"),
                                  np.concatenate([r["agent_labels"] for r in ref]))
    names = {o["name"] for o in result.get_response()["outputs"]}
    assert names == {s.name for s in output_specs(xs_cfg)}


def test_infer_json_requested_outputs_and_defaults(triton, xs_planner, xs_cfg):
    rows = rows_of(xs_cfg, 1, seed=2, full=False)
    outputs = [httpclient.InferRequestedOutput("plan", binary_data=False),
               httpclient.InferRequestedOutput("expert_active", binary_data=False),
               httpclient.InferRequestedOutput("route_plan", binary_data=True)]
    # only the required inputs: ego_status, ego2world, top_k, expert_mask take their defaults
    result = triton.infer("prismad", make_request(rows, False, ["images", "ego2img", "command"]),
                          outputs=outputs, request_id="req-7")
    resp = result.get_response()
    assert resp["id"] == "req-7" and resp["model_name"] == "prismad"
    assert [o["name"] for o in resp["outputs"]] == ["plan", "expert_active", "route_plan"]
    assert "data" in resp["outputs"][0] and "data" not in resp["outputs"][2]
    ref = plan_direct(xs_planner, rows)[0]
    np.testing.assert_allclose(result.as_numpy("plan"), ref["plan"], atol=ATOL, rtol=RTOL)
    np.testing.assert_allclose(result.as_numpy("route_plan"), ref["route_plan"], atol=ATOL, rtol=RTOL)
    np.testing.assert_array_equal(result.as_numpy("expert_active"), ref["expert_active"])


def test_sequence_with_start_and_end(server, triton, xs_planner, xs_cfg):
    app = server[0]
    rows = rows_of(xs_cfg, 3, seed=3)
    ts = [1_000_000, 1_500_000, 2_000_000]
    ref = plan_direct(xs_planner, rows, ts)
    fresh = plan_direct(xs_planner, rows, fresh_each=True)
    got = []
    for i in range(3):
        params = {"timestamp_us": ts[i]} if i != 1 else None  # frame 1: the timestamp_us input
        result = triton.infer("prismad", make_request(rows[i:i + 1], binary=True,
                                                      timestamps=[ts[i]] if i == 1 else None),
                              sequence_id=42, sequence_start=i == 0, sequence_end=i == 2,
                              parameters=params)
        got.append(result)
        p = result.get_response()["parameters"]
        assert p["sequence_id"] == "42" and p["sequence_state_valid"] == (i > 0)
        if i < 2:
            assert app.state.service.engine.has_sequence("", "42")
    assert not app.state.service.engine.has_sequence("", "42")  # released by sequence_end
    for r, o in zip(got, ref):
        np.testing.assert_allclose(r.as_numpy("plan")[0], o["plan"][0], atol=ATOL, rtol=RTOL)
    # the history mattered: frame 2 differs from the same frame planned without a state
    assert not np.allclose(got[2].as_numpy("agent_scores"), fresh[2]["agent_scores"], atol=1e-6)

    # a string sequence id works too
    r = triton.infer("prismad", make_request(rows[:1], binary=False), sequence_id="drive-a",
                     sequence_start=True, parameters={"timestamp_us": 5})
    assert r.get_response()["parameters"]["sequence_id"] == "drive-a"


def test_errors_are_error_bodies(server, triton, xs_cfg):
    url = server[1]
    rows = rows_of(xs_cfg, 1, seed=4)
    bad = dict(rows[0], images=rows[0]["images"][:5])  # 5 cameras
    with pytest.raises(InferenceServerException) as e:
        triton.infer("prismad", make_request([bad], binary=True))
    assert e.value.status() == "400" and "images" in e.value.message()
    # a batch of 2 with a sequence id
    with pytest.raises(InferenceServerException) as e:
        triton.infer("prismad", make_request(rows_of(xs_cfg, 2, seed=5), binary=True),
                     sequence_id=7, parameters={"timestamp_us": 1})
    assert e.value.status() == "400" and "batch 1" in e.value.message()
    # a sequence frame without a timestamp
    with pytest.raises(InferenceServerException) as e:
        triton.infer("prismad", make_request(rows, binary=True), sequence_id=8)
    assert e.value.status() == "400" and "timestamp_us" in e.value.message()

    h, w = xs_cfg.image_height, xs_cfg.image_width
    cases = [
        ({"inputs": [{"name": "images", "datatype": "UINT8", "shape": [1, 6, h, w, 2],
                      "data": [0] * (6 * h * w * 2)},
                     {"name": "ego2img", "datatype": "FP32", "shape": [1, 6, 4, 4],
                      "data": [0.0] * 96},
                     {"name": "command", "datatype": "INT64", "shape": [1], "data": [2]}]},
         "images"),
        ({"inputs": [{"name": "images", "datatype": "FP32", "shape": [1], "data": [1.0]}]},
         "datatype"),
        ({"inputs": [{"name": "dt", "datatype": "FP32", "shape": [1], "data": [0.5]}]}, "dt"),
        ({"inputs": [{"name": "command", "datatype": "INT64", "shape": [2], "data": [1]}]},
         "values"),
        ({"inputs": []}, "inputs"),
    ]
    with httpx.Client(base_url=url, timeout=30) as http:
        for body, word in cases:
            r = http.post("/v2/models/prismad/infer", json=body)
            assert r.status_code == 400, r.text
            assert set(r.json()) == {"error"} and word in r.json()["error"], r.text
        r = http.post("/v2/models/prismad/infer", content=b"{not json")
        assert r.status_code == 400 and "error" in r.json()
        head = json.dumps({"inputs": [{"name": "command", "datatype": "INT64", "shape": [1],
                                       "parameters": {"binary_data_size": 8}}]}).encode()
        r = http.post("/v2/models/prismad/infer", content=head + b"\0" * 4,
                      headers={"Inference-Header-Content-Length": str(len(head))})
        assert r.status_code == 400 and "binary" in r.json()["error"]
        r = http.post("/v2/models/other/infer", json={"inputs": []})
        assert r.status_code == 404 and "error" in r.json()


def test_overload_is_503(server, xs_cfg, monkeypatch):
    app, url = server
    engine = app.state.service.engine
    monkeypatch.setattr(engine.options, "max_queue_size", 0)
    client = httpclient.InferenceServerClient(url=url.removeprefix("http://"))
    try:
        with pytest.raises(InferenceServerException) as e:
            client.infer("prismad", make_request(rows_of(xs_cfg, 1, seed=6), binary=True))
        assert e.value.status() == "503" and "queue full" in e.value.message()
    finally:
        client.close()


def test_json_inputs_of_every_kind_and_integer_casts(triton, xs_planner, xs_cfg):
    rows = rows_of(xs_cfg, 2, seed=7)
    inputs = make_request(rows, binary=False)
    # command as INT32 (integer inputs accept any integer datatype)
    inputs[2] = httpclient.InferInput("command", [2], "INT32")
    inputs[2].set_data_from_numpy(np.array([r["command"] for r in rows], np.int32),
                                  binary_data=False)
    result = triton.infer("prismad", inputs,
                          outputs=[httpclient.InferRequestedOutput("plan", binary_data=False)])
    ref = plan_direct(xs_planner, rows, fresh_each=True)
    np.testing.assert_allclose(result.as_numpy("plan"),
                               np.concatenate([o["plan"] for o in ref]), atol=ATOL, rtol=RTOL)


def test_api_keys_give_error_bodies(xs_checkpoint, tmp_path):
    from fastapi.testclient import TestClient

    keys = tmp_path / "keys"
    keys.write_text("alice:key-a\n")
    config = ServingConfig(model=str(xs_checkpoint), backend="torch", threads=2, warmup=False,
                           api_key_file=str(keys))
    app = create_app(config)
    with TestClient(app) as c:
        assert app.state.service.wait_ready(60)
        assert c.get("/v2/health/live").status_code == 200  # health stays open
        r = c.get("/v2/models/prismad")
        assert r.status_code == 401 and set(r.json()) == {"error"}
        r = c.get("/v2/models/prismad", headers={"Authorization": "Bearer key-a"})
        assert r.status_code == 200 and r.json()["name"] == "prismad"


def test_a_request_is_parsed_and_split_in_one_pool_job(server, triton, xs_cfg, monkeypatch,
                                                       pool_jobs):
    """One decode-pool job turns a /v2 body into its rows' requests (a second encodes the
    answer); a request refused inside the job (a sequence over the key's cap) leaves no hold."""
    service = server[0].state.service
    engine = service.engine
    jobs = pool_jobs(service)
    triton.infer("prismad", make_request(rows_of(xs_cfg, 2, seed=4), binary=True))
    assert jobs == ["_request_job", "build_response"]
    monkeypatch.setattr(engine.options, "max_sequences_per_key", 0)
    with pytest.raises(InferenceServerException, match="sequence"):
        triton.infer("prismad", make_request(rows_of(xs_cfg, 1, seed=5), binary=True),
                     sequence_id=77, sequence_start=True, parameters={"timestamp_us": 0})
    assert not engine._holds and not engine._decoding
