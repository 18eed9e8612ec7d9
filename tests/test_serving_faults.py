"""One bad frame must never stop the service (issue 21).

Every class of bad input is sent over a real loopback server, and after each one: the status
(4xx naming the field, never 500), ``/readyz`` telling the truth, and a normal frame answered
200 with the same answer as the planner gives it directly. Memory bombs also bound the peak
RSS of the (in-process) server: ``BOMB_RSS_MB`` over what the process held before.
"""

from __future__ import annotations

import gzip
import json
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest

from benchmarks.faults import (BIG, PeakRSS, closed_within, deep_json, frame_parts, gzip_zeros,
                               jpeg_bytes, kserve_body, model_rows, neuroncap_body, open_socket,
                               png_bytes, start_drip, torch_blob, zero_stride_blob)
from prismad.checkpoint import save_checkpoint
from prismad.config import CAMERA_NAMES
from prismad.planner import TorchPlanner
from serving.app import create_app, log_value
from serving.config import ServingConfig
from tests.serving_helpers import (camera_images, encoded_frame, live_server, plan_direct,
                                   reference_inputs)

ATOL = 1e-4
BOMB_RSS_MB = 300  # stated bound: a bomb may not grow the server's peak RSS by more


@pytest.fixture(scope="module")
def ckpt(xs_model, tmp_path_factory):
    return save_checkpoint(xs_model, tmp_path_factory.mktemp("xs_ckpt_faults"))


@pytest.fixture(scope="module")
def planner(ckpt):
    return TorchPlanner.from_checkpoint(ckpt)


def fault_config(ckpt, **kw) -> ServingConfig:
    base = dict(model=str(ckpt), backend="torch", max_batch_size=4, max_queue_delay_ms=2,
                threads=2, warmup=True, header_timeout_s=1.0, body_timeout_s=1.5,
                keep_alive_timeout_s=1.0, max_batch_body_mb=64, request_timeout_s=10)
    base.update(kw)
    return ServingConfig(**base)


@pytest.fixture(scope="module")
def srv(ckpt):
    app = create_app(fault_config(ckpt))
    with live_server(app) as url:
        assert app.state.service.wait_ready(60)
        with httpx.Client(base_url=url, timeout=30, trust_env=False) as http:
            yield app, http, int(url.rsplit(":", 1)[1])


NORMAL = encoded_frame(900)


@pytest.fixture(scope="module")
def normal_answer(planner, xs_cfg):
    return plan_direct(planner, [reference_inputs(xs_cfg, NORMAL)])[0]["plan"][0]


def post_v1(http, images, meta, **kw):
    body, headers = frame_parts(images, meta)
    return http.post("/v1/plan", content=body, headers=headers, **kw)


def assert_healthy(srv, normal_answer):
    """/readyz is 200 and a normal frame still gets 200 with the planner's own answer."""
    app, http, _ = srv
    assert http.get("/readyz").status_code == 200
    r = post_v1(http, NORMAL, {"command": 2})
    assert r.status_code == 200, r.text
    np.testing.assert_allclose(r.json()["trajectory"], normal_answer, atol=ATOL)
    assert all(t.is_alive() for t in app.state.service.engine._workers)


def assert_refused(r, status, *words):
    assert r.status_code == status, (r.status_code, r.text)
    text = r.text
    for w in words:
        assert w in text, (w, text)


def strict_json(text: str):
    """The body parsed as standard JSON: a NaN or Infinity literal fails."""
    def refuse(const):
        raise AssertionError(f"non-standard JSON literal {const} in {text[:200]}")
    return json.loads(text, parse_constant=refuse)


def metric(http, name: str, **labels) -> float:
    want = ",".join(f'{k}="{v}"' for k, v in labels.items())
    for line in http.get("/metrics").text.splitlines():
        if line.startswith(name + ("{" + want + "}" if want else " ")) or (
                not want and line.startswith(name + " ")):
            return float(line.rsplit(" ", 1)[1])
    return 0.0


# -- integers out of range: timestamps and timeouts -------------------------------------------
def test_v1_timestamp_overflow_in_a_live_sequence(srv, planner, xs_cfg, normal_answer):
    _, http, _ = srv
    frames = [encoded_frame(910), encoded_frame(911)]
    seq = {"command": 2, "sequence_id": "ts-v1"}
    assert post_v1(http, frames[0], dict(seq, timestamp_us=0, sequence_start=True)).status_code \
        == 200
    for bad in (BIG, 2**63, -1, -BIG):
        r = post_v1(http, frames[1], dict(seq, timestamp_us=bad))
        assert_refused(r, 422, "timestamp_us")
    r = post_v1(http, frames[1], dict(seq, timestamp_us=500_000))
    assert r.status_code == 200 and r.json()["sequence"]["state_valid"]
    ref = plan_direct(planner, [reference_inputs(xs_cfg, f) for f in frames], [0, 500_000])
    np.testing.assert_allclose(r.json()["trajectory"], ref[1]["plan"][0], atol=ATOL)
    assert_healthy(srv, normal_answer)


def test_v2_timestamp_overflow_in_a_live_sequence(srv, planner, xs_cfg, normal_answer):
    _, http, _ = srv
    imgs = [camera_images(920 + i) for i in range(2)]
    rows = [model_rows(xs_cfg, im) for im in imgs]

    def infer(row, **params):
        body, headers = kserve_body(row, dict(sequence_id="ts-v2", **params))
        return http.post("/v2/models/prismad/infer", content=body, headers=headers)

    assert infer(rows[0], timestamp_us=0, sequence_start=True).status_code == 200
    for bad in (BIG, 2**63, -5):
        assert_refused(infer(rows[1], timestamp_us=bad), 400, "parameters.timestamp_us")
    as_input = dict(rows[1], timestamp_us=(np.array([2**64 - 1], np.uint64), "UINT64"))
    assert_refused(infer(as_input), 400, "timestamp_us")
    body, headers = kserve_body(dict(rows[1], timestamp_us=(np.array([0]), "INT64")),
                                {"sequence_id": "ts-v2"}, binary=False)
    doc = json.loads(body)
    doc["inputs"][-1]["data"] = [BIG]  # a JSON integer no int64 holds
    r = http.post("/v2/models/prismad/infer", content=json.dumps(doc), headers=headers)
    assert_refused(r, 400, "timestamp_us")
    r = infer(rows[1], timestamp_us=500_000)
    assert r.status_code == 200 and r.json()["parameters"]["sequence_state_valid"]
    plan = next(o for o in r.json()["outputs"] if o["name"] == "plan")
    ref = plan_direct(planner, [{k: v[0][0] for k, v in row.items()} | _defaults(xs_cfg)
                                for row in rows], [0, 500_000])
    np.testing.assert_allclose(np.reshape(plan["data"], plan["shape"])[0], ref[1]["plan"][0],
                               atol=ATOL)
    assert_healthy(srv, normal_answer)


def _defaults(cfg) -> dict:
    return {"ego_status": np.zeros(10, np.float32), "ego2world": np.eye(4, dtype=np.float32),
            "top_k": np.int64(cfg.default_top_k), "expert_mask": np.ones(3, bool)}


def test_neuroncap_timestamp_overflow_in_a_run(srv, normal_answer):
    _, http, _ = srv
    imgs = [camera_images(930 + i, 45, 80) for i in range(2)]

    def run(poison: bool) -> list:
        assert http.post("/reset").json() is True
        assert http.post("/infer", content=neuroncap_body(imgs[0], 0)).status_code == 200
        if poison:
            for bad in (BIG, 2**63):
                r = http.post("/infer", content=neuroncap_body(imgs[1], bad))
                assert_refused(r, 422, "timestamp")
        r = http.post("/infer", content=neuroncap_body(imgs[1], 500_000))
        assert r.status_code == 200, r.text
        return r.json()["trajectory"]

    np.testing.assert_allclose(run(True), run(False), atol=ATOL)
    assert_healthy(srv, normal_answer)


@pytest.mark.parametrize("timeout_ms", [BIG, 10**12, 0, -3])
def test_v1_timeout_out_of_range(srv, normal_answer, timeout_ms):
    r = post_v1(srv[1], NORMAL, {"command": 2, "timeout_ms": timeout_ms})
    assert_refused(r, 422, "timeout_ms")
    assert_healthy(srv, normal_answer)


def test_timeout_over_the_server_maximum_is_capped(srv, normal_answer):
    r = post_v1(srv[1], NORMAL, {"command": 2, "timeout_ms": 3_600_000})  # 1 h > 10 s
    assert r.status_code == 200
    np.testing.assert_allclose(r.json()["trajectory"], normal_answer, atol=ATOL)


@pytest.mark.parametrize("timeout", [BIG, 1e300, float("inf"), 0, -1, True, "5"])
def test_v2_timeout_out_of_range(srv, xs_cfg, normal_answer, timeout):
    body, headers = kserve_body(model_rows(xs_cfg, camera_images(940)), {"timeout": timeout})
    r = srv[1].post("/v2/models/prismad/infer", content=body, headers=headers)
    assert_refused(r, 400, "parameters.timeout")
    assert_healthy(srv, normal_answer)


# -- JSON: depth, size, non-finite values -----------------------------------------------------
@pytest.mark.parametrize("depth", [40, 1_000, 100_000])
def test_deep_json_is_400_on_every_route(srv, normal_answer, depth):
    _, http, _ = srv
    nested = deep_json(depth)
    cases = [
        ("/v1/plan", b'{"command": 2, "images": ' + nested + b"}",
         {"content-type": "application/json"}, 400),
        ("/v1/plan/batch", b'{"frames": ' + nested + b"}", {"content-type": "application/json"},
         400),
        ("/v2/models/prismad/infer", b'{"inputs": ' + nested + b"}",
         {"content-type": "application/json"}, 400),
        ("/infer", b'{"images": ' + nested + b"}", {"content-type": "application/json"}, 400),
    ]
    for path, body, headers, status in cases:
        r = http.post(path, content=body, headers=headers)
        assert_refused(r, status, "nested", "body")
    body, headers = frame_parts(NORMAL, b'{"command": 2, "ego_status": ' + nested + b"}")
    assert_refused(http.post("/v1/plan", content=body, headers=headers), 400, "meta", "nested")
    assert_healthy(srv, normal_answer)


def test_json_with_millions_of_values_is_refused_before_parsing(srv, normal_answer):
    body = b'{"inputs": [{"name": "images", "datatype": "UINT8", "shape": [1], "data": [' \
        + b"0," * 4_500_000 + b"0]}]}"
    with PeakRSS() as peak:
        r = srv[1].post("/v2/models/prismad/infer", content=body,
                        headers={"content-type": "application/json"})
    assert_refused(r, 413, "values", "binary")
    assert peak.growth_mb < 100, peak.growth_mb  # parsed, it would be ~110 MB of lists alone
    assert_healthy(srv, normal_answer)


@pytest.mark.parametrize("ego", [[3e38] + [0.0] * 9, [0.0] * 6 + [1e5, 0, 0, 0],
                                 [0.0] * 9 + [1e300]])
def test_v1_implausible_ego_status_is_422_not_null(srv, normal_answer, ego):
    r = post_v1(srv[1], NORMAL, {"command": 2, "ego_status": ego})
    assert_refused(r, 422, "ego_status")
    assert "trajectory" not in strict_json(r.text)
    assert_healthy(srv, normal_answer)


@pytest.mark.parametrize("name,value,datatype", [
    ("ego_status", np.array([[3e38] + [0.0] * 9]), "FP32"),
    ("ego_status", np.array([[0.0] * 6 + [1e300, 0, 0, 0]]), "FP64"),  # inf once in float32
    ("ego_status", np.array([[np.nan] + [0.0] * 9]), "FP32"),
    ("ego2world", np.array([np.eye(4) * 1e30]), "FP32"),
    ("ego2img", np.full((1, 6, 4, 4), 3e38), "FP32"),
])
def test_v2_implausible_floats_are_400(srv, xs_cfg, normal_answer, name, value, datatype):
    row = dict(model_rows(xs_cfg, camera_images(950)), **{name: (value, datatype)})
    body, headers = kserve_body(row)
    r = srv[1].post("/v2/models/prismad/infer", content=body, headers=headers)
    assert_refused(r, 400, name)
    assert "outputs" not in strict_json(r.text)
    assert_healthy(srv, normal_answer)


def test_v2_nan_literal_in_json_data_is_400(srv, xs_cfg, normal_answer):
    row = dict(model_rows(xs_cfg, camera_images(951)),
               ego_status=(np.zeros((1, 10)), "FP32"))
    body, headers = kserve_body(row, binary=False)
    body = body.replace(b'"data": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]',
                        b'"data": [NaN, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, Infinity]')
    r = srv[1].post("/v2/models/prismad/infer", content=body, headers=headers)
    assert_refused(r, 400, "ego_status")
    assert_healthy(srv, normal_answer)


def test_neuroncap_implausible_canbus_is_422(srv, normal_answer):
    bus = [0, 0, 0, 1, 0, 0, 0, 0, 0, 9.81, 0, 0, 0, 3e38, 0, 0]
    r = srv[1].post("/infer", content=neuroncap_body(camera_images(952, 45, 80), 0, canbus=bus))
    assert_refused(r, 422, "canbus", "vel_x")
    assert_healthy(srv, normal_answer)


# -- image bombs: refused from the header, before decoding ------------------------------------
BOMBS = {
    "png_1x1000000": lambda: png_bytes(1, 1_000_000),
    "png_1000000x1": lambda: png_bytes(1_000_000, 1),
    "jpeg_10000x1": lambda: jpeg_bytes(1, 10_000),
    "jpeg_1x10000": lambda: jpeg_bytes(10_000, 1),
    "png_7000x7000_zeros": lambda: png_bytes(7000, 7000),
    "png16_4096x3000": lambda: png_bytes(4096, 3000, bit_depth=16),
    "jpeg_progressive_8000x6000": lambda: jpeg_bytes(8000, 6000, progressive=True),
}


@pytest.mark.parametrize("name", sorted(BOMBS))
def test_image_bombs_are_refused_before_decoding(srv, normal_answer, name):
    bomb = BOMBS[name]()
    images = dict(NORMAL, CAM_BACK=bomb)
    with PeakRSS() as peak:
        r = post_v1(srv[1], images, {"command": 2})
    assert_refused(r, 413, "CAM_BACK")
    assert peak.growth_mb < BOMB_RSS_MB, (name, peak.growth_mb)
    assert_healthy(srv, normal_answer)


def test_lying_header_is_400(srv, normal_answer):
    png = bytearray(png_bytes(64, 32))
    png[16:24] = (64).to_bytes(4, "big") + (16).to_bytes(4, "big")  # IHDR says 64x16
    r = post_v1(srv[1], dict(NORMAL, CAM_FRONT=bytes(png)), {"command": 2})
    assert r.status_code == 400 and "CAM_FRONT" in r.text
    assert_healthy(srv, normal_answer)


def test_frame_over_the_decoded_bytes_limit_is_413(ckpt, normal_answer):
    """Each image passes its own limit, the six together pass the frame's."""
    app = create_app(fault_config(ckpt, max_image_mb=8, max_frame_decoded_mb=20))
    big = png_bytes(1920, 1080, fill=90)  # 6 MiB decoded, 36 MiB for six
    with live_server(app) as url, httpx.Client(base_url=url, timeout=30) as http:
        assert app.state.service.wait_ready(60)
        r = post_v1(http, {n: big for n in CAMERA_NAMES}, {"command": 2}, )
        assert_refused(r, 413, "images", "per frame")
        assert_healthy((app, http, 0), normal_answer)


def test_decoded_bytes_budget_answers_503_while_full(srv, normal_answer):
    app, http, _ = srv
    budget = app.state.service.decode_budget
    held = budget.reserve(budget.limit - 1024)  # as if other frames were decoding
    try:
        r = post_v1(http, NORMAL, {"command": 2})
        assert_refused(r, 503, "decoding")
        assert int(r.headers["retry-after"]) >= 1
    finally:
        held.release()
    assert budget.used == 0
    assert_healthy(srv, normal_answer)


# -- NeuroNCAP tensors: storage must cover the shape ------------------------------------------
def _ncap(blobs) -> bytes:
    return neuroncap_body(None, 0, blobs=blobs)


def test_zero_stride_tensors_are_refused_without_materialising(srv, normal_answer):
    _, http, _ = srv
    good = [torch_blob(__import__("torch").from_numpy(im))
            for im in camera_images(960, 45, 80)]
    for dtype in ("float32", "uint8"):
        bomb = zero_stride_blob(7000, 7000, dtype)
        assert len(bomb) < 4096
        with PeakRSS() as peak:
            r = http.post("/infer", content=_ncap([bomb] * 6))
        assert_refused(r, 400, "images.CAM_FRONT", "storage")
        assert peak.growth_mb < BOMB_RSS_MB, peak.growth_mb
    assert http.post("/reset").json() is True
    with PeakRSS() as peak:  # three at once, and a normal frame is not stalled by them
        with ThreadPoolExecutor(4) as pool:
            bombs = [pool.submit(http.post, "/infer", content=_ncap([bomb] * 6))
                     for _ in range(3)]
            t0 = time.perf_counter()
            ok = http.post("/infer", content=_ncap(good))
            normal_s = time.perf_counter() - t0
            statuses = [b.result().status_code for b in bombs]
    assert statuses == [400] * 3 and ok.status_code == 200
    assert normal_s < 5.0
    assert peak.growth_mb < BOMB_RSS_MB, peak.growth_mb
    assert_healthy(srv, normal_answer)


def test_neuroncap_aspect_and_size_limits(srv, normal_answer):
    import torch

    _, http, _ = srv
    good = [torch_blob(torch.from_numpy(im)) for im in camera_images(961, 45, 80)]
    thin = torch_blob(torch.zeros(1, 10_000, 3, dtype=torch.uint8))  # 30 KB, 1 px tall
    r = http.post("/infer", content=_ncap([thin] + good[1:]))
    assert_refused(r, 413, "images.CAM_FRONT", "aspect")
    overlap = torch_blob(torch.zeros(2000, 3, dtype=torch.uint8).as_strided(
        (2000, 2000, 3), (3, 0, 1)))  # rows share one storage row
    r = http.post("/infer", content=_ncap(good[:1] + [overlap] + good[2:]))
    assert_refused(r, 400, "images.CAM_FRONT_RIGHT", "storage")
    assert_healthy(srv, normal_answer)


# -- compressed bodies -------------------------------------------------------------------------
def test_gzip_bomb_413_with_bounded_memory(srv, normal_answer):
    bomb = gzip_zeros(256 * 2**20)  # 256 MiB of zeros in ~250 KB; the route limit is 64 MiB
    with PeakRSS() as peak:
        r = srv[1].post("/v2/models/prismad/infer", content=bomb,
                        headers={"content-type": "application/json", "content-encoding": "gzip"})
    assert_refused(r, 413, "decompressed")
    assert peak.growth_mb < 64 + 100, peak.growth_mb  # about the route limit, not the bomb
    assert_healthy(srv, normal_answer)


def test_gzip_body_within_the_limit_still_works(srv, xs_cfg, normal_answer):
    body, headers = kserve_body(model_rows(xs_cfg, camera_images(970)))
    r = srv[1].post("/v2/models/prismad/infer", content=gzip.compress(body),
                    headers=dict(headers, **{"content-encoding": "gzip"}))
    assert r.status_code == 200, r.text


# -- the batcher cannot die from a frame ------------------------------------------------------
def test_engine_refuses_out_of_range_frames_itself(planner, xs_cfg):
    """Whatever an adapter lets through, the engine's own check refuses it naming the field."""
    from serving.engine import FrameRequest
    from serving.errors import InvalidFrame
    from tests.test_serving_engine import frames, make_engine

    engine = make_engine(planner)
    row = frames(xs_cfg, 1, seed=3)[0]
    try:
        bad = [
            (dict(sequence_id="s", timestamp_us=BIG), "timestamp_us"),
            (dict(sequence_id="s", timestamp_us=-1), "timestamp_us"),
            (dict(sequence_id="s", timestamp_us=1.5), "timestamp_us"),
            (dict(timeout_s=float("nan")), "timeout"),
            (dict(timeout_s=BIG), "timeout"),
        ]
        for kw, field in bad:
            with pytest.raises(InvalidFrame, match=field):
                engine.submit(FrameRequest(inputs=row, **kw))
        for name, value in (("ego_status", np.full(10, 3e38, np.float32)),
                            ("ego2world", np.eye(4, dtype=np.float32) * 1e30)):
            with pytest.raises(InvalidFrame, match=name):
                engine.submit(FrameRequest(inputs=dict(row, **{name: value})))
        engine.submit(FrameRequest(inputs=row, sequence_id="s", timestamp_us=0)).result(10)
        assert engine.health() == (True, "ok")
    finally:
        engine.stop()


@pytest.mark.parametrize("step", ["_decide_sequence", "_commit_one"])
def test_a_failing_step_fails_only_its_frame(planner, xs_cfg, step):
    """An unexpected error while deciding a frame's sequence or committing its answer (the
    OverflowError that used to kill the thread) fails that frame alone, with a 500."""
    from serving.engine import FrameRequest
    from serving.errors import ServingError
    from tests.test_serving_engine import assert_same, direct, frames, make_engine

    engine = make_engine(planner, max_batch_size=4, max_queue_delay_ms=100)
    rows = frames(xs_cfg, 4, seed=21)
    real = getattr(engine, step)

    def poisoned(*args):
        item = args[0] if step == "_decide_sequence" else args[1]
        if item.req.request_id == "poison":
            raise OverflowError("int too large to convert to float")
        return real(*args)

    setattr(engine, step, poisoned)
    try:
        futs = [engine.submit(FrameRequest(inputs=r, sequence_id=f"q{i}", timestamp_us=0,
                                           request_id="poison" if i == 1 else f"ok{i}"))
                for i, r in enumerate(rows)]
        for i, f in enumerate(futs):
            if i == 1:
                with pytest.raises(ServingError, match="internal error") as err:
                    f.result(10)
                assert err.value.status == 500
            else:
                assert_same(f.result(10).outputs, direct(planner, rows[i])[0])
        assert engine.restarts == [0] and engine.health()[0]
        later = engine.submit(FrameRequest(inputs=rows[0])).result(10)  # still serving
        assert_same(later.outputs, direct(planner, rows[0])[0])
        assert not engine.has_sequence("", "q1")  # the failed frame kept no state
    finally:
        engine.stop()


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_batcher_death_is_seen_by_readyz_and_the_worker_restarted(srv, normal_answer):
    app, http, _ = srv
    engine = app.state.service.engine

    class Die(BaseException):
        pass

    original = engine._form_batch
    calls = {"n": 0}

    def dying(instance):
        calls["n"] += 1
        if calls["n"] == 1:
            raise Die()
        return original(instance)

    engine.supervise_workers = False  # see the dead state before the janitor repairs it
    restarts = metric(http, "prismad_worker_restarts_total", instance="0")
    try:
        engine._form_batch = dying  # taken by the worker's next loop, after this frame
        assert post_v1(http, NORMAL, {"command": 2}).status_code == 200
        t0 = time.time()
        while engine._workers[0].is_alive() and time.time() - t0 < 5:
            time.sleep(0.01)
        r = http.get("/readyz")
        assert r.status_code == 503 and "batcher 0 is not running" in r.json()["error"]
        assert http.get("/v2/health/ready").status_code == 503  # Triton's readiness too
        assert metric(http, "prismad_engine_healthy") == 0.0
        engine._form_batch = original
        engine.supervise_workers = True  # the janitor restarts it within its period
        t0 = time.time()
        while http.get("/readyz").status_code != 200 and time.time() - t0 < 5:
            time.sleep(0.05)
    finally:
        engine._form_batch = original
        engine.supervise_workers = True
    assert metric(http, "prismad_worker_restarts_total", instance="0") == restarts + 1
    assert_healthy(srv, normal_answer)


def test_stuck_model_call_makes_readyz_503(ckpt, planner, normal_answer):
    from tests.test_serving_engine import RecordingPlanner

    gate = threading.Event()
    rec = RecordingPlanner(planner)
    app = create_app(fault_config(ckpt, request_timeout_s=0.5), planners=[rec])
    with live_server(app) as url, httpx.Client(base_url=url, timeout=30) as http:
        assert app.state.service.wait_ready(60)
        rec.gate, rec.entered = gate, threading.Event()
        with ThreadPoolExecutor(1) as pool:
            stuck = pool.submit(post_v1, http, NORMAL, {"command": 2})
            assert rec.entered.wait(10)
            time.sleep(0.7)
            r = http.get("/readyz")
            assert r.status_code == 503 and "in one model call" in r.json()["error"]
            gate.set()
            assert stuck.result().status_code == 504  # answered after its deadline
        rec.gate = None
        assert_healthy((app, http, 0), normal_answer)


# -- admission, deadlines, the per-key cap ----------------------------------------------------
def test_admission_503_before_decode_and_everyone_admitted_answered(ckpt, planner, normal_answer):
    from tests.test_serving_engine import RecordingPlanner

    gate = threading.Event()
    rec = RecordingPlanner(planner)
    app = create_app(fault_config(ckpt, max_requests_in_flight=3, max_batch_size=1),
                     planners=[rec])
    with live_server(app) as url, httpx.Client(base_url=url, timeout=30) as http:
        service = app.state.service
        assert service.wait_ready(60)
        rec.gate, rec.entered = gate, threading.Event()
        with ThreadPoolExecutor(3) as pool:
            held = [pool.submit(post_v1, http, NORMAL, {"command": 2}) for _ in range(3)]
            t0 = time.time()
            # admitted before their bodies are read: wait until all three are decoded too
            # (one in the model, two queued behind it), or a late decode moves the sum below;
            # two queued alone is not enough (the first may not have left the queue yet)
            while ((service.in_flight < 3 or not rec.entered.is_set()
                    or service.engine.queue_depth < 2) and time.time() - t0 < 30):
                time.sleep(0.01)
            decoded = service.metrics.decode_seconds._sum.get()
            r = post_v1(http, NORMAL, {"command": 2})
            assert_refused(r, 503, "requests in flight")
            assert int(r.headers["retry-after"]) >= 1
            assert service.metrics.decode_seconds._sum.get() == decoded  # never decoded
            assert metric(http, "prismad_admission_rejected_total") >= 1
            gate.set()
            assert [f.result().status_code for f in held] == [200] * 3
        rec.gate = None
        assert service.in_flight == 0
        assert_healthy((app, http, 0), normal_answer)


def test_deadline_runs_from_arrival_so_slow_decoding_counts(ckpt, monkeypatch, normal_answer):
    import serving.service as service_module

    real = service_module.decode_frame

    def slow(*a, **kw):
        time.sleep(0.8)
        return real(*a, **kw)

    app = create_app(fault_config(ckpt, request_timeout_s=0.5))
    with live_server(app) as url, httpx.Client(base_url=url, timeout=30) as http:
        assert app.state.service.wait_ready(60)
        monkeypatch.setattr(service_module, "decode_frame", slow)
        r = post_v1(http, NORMAL, {"command": 2})
        assert_refused(r, 504, "from arrival")
        monkeypatch.setattr(service_module, "decode_frame", real)
        assert_healthy((app, http, 0), normal_answer)


def test_sequence_cap_counts_frames_in_flight(ckpt, planner, monkeypatch):
    """Two sequences being decoded or planned use the cap of 2 before any state exists."""
    import serving.service as service_module

    real = service_module.decode_frame
    release = threading.Event()

    def held_decode(*a, **kw):
        assert release.wait(10)
        return real(*a, **kw)

    app = create_app(fault_config(ckpt, max_sequences_per_key=2, decode_workers=4))
    with live_server(app) as url, httpx.Client(base_url=url, timeout=30) as http:
        service = app.state.service
        assert service.wait_ready(60)
        monkeypatch.setattr(service_module, "decode_frame", held_decode)
        meta = lambda s: {"command": 2, "sequence_id": s, "timestamp_us": 0}  # noqa: E731
        with ThreadPoolExecutor(2) as pool:
            first = [pool.submit(post_v1, http, NORMAL, meta(s)) for s in ("a", "b")]
            t0 = time.time()
            while len(service.engine._holds) < 2 and time.time() - t0 < 10:
                time.sleep(0.01)
            r = post_v1(http, NORMAL, meta("c"))  # refused at once, before decoding
            assert_refused(r, 429, "sequence_id", "live sequences")
            release.set()
            assert [f.result().status_code for f in first] == [200, 200]
        monkeypatch.setattr(service_module, "decode_frame", real)
        assert post_v1(http, NORMAL, meta("c")).status_code == 429  # a and b hold state now
        assert http.delete("/v1/sequences/a").status_code == 204
        assert post_v1(http, NORMAL, meta("c")).status_code == 200
        assert not service.engine._holds


def test_sequence_cap_under_concurrency_never_exceeded(ckpt):
    app = create_app(fault_config(ckpt, max_sequences_per_key=5, max_requests_in_flight=64,
                                  max_queue_size=64))
    with live_server(app) as url, httpx.Client(base_url=url, timeout=30) as http:
        assert app.state.service.wait_ready(60)
        with ThreadPoolExecutor(16) as pool:
            rs = list(pool.map(lambda i: post_v1(http, NORMAL, {
                "command": 2, "sequence_id": f"s{i}", "timestamp_us": 0}), range(16)))
        codes = sorted(r.status_code for r in rs)
        assert codes.count(200) == 5 and codes.count(429) == 11, codes


# -- connections --------------------------------------------------------------------------------
def test_slowloris_and_idle_connections_are_closed(srv, normal_answer):
    app, http, port = srv
    before = metric(http, "prismad_connections_timed_out_total", phase="header")
    slow = [open_socket(port) for _ in range(20)]
    idle = open_socket(port)
    for s in slow:
        s.sendall(b"POST /v1/plan HTTP/1.1\r\nHost: x\r\n")
    start_drip(slow, 0.3, rounds=10)
    t0 = time.monotonic()
    results = [closed_within(s, 4.0) for s in slow]
    assert all(closed for closed, _ in results)
    assert all(got.startswith(b"HTTP/1.1 408") for _, got in results)
    assert closed_within(idle, 4.0)[0]
    assert time.monotonic() - t0 < 4.0
    for s in slow + [idle]:
        s.close()
    assert metric(http, "prismad_connections_timed_out_total", phase="header") >= before + 20
    assert_healthy(srv, normal_answer)


def test_slow_body_gets_408_and_is_closed(srv, normal_answer):
    _, http, port = srv
    s = open_socket(port)
    s.sendall(b"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
              b"Content-Length: 100000\r\n\r\n{\"command\": 2, ")
    closed, got = closed_within(s, 4.0)
    s.close()
    assert closed and got.startswith(b"HTTP/1.1 408") and b"body" in got
    assert_healthy(srv, normal_answer)


def test_keep_alive_connection_idle_after_a_response_is_closed(srv):
    _, http, port = srv
    s = open_socket(port)
    s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
    closed, got = closed_within(s, 3.0)
    s.close()
    assert got.startswith(b"HTTP/1.1 200") and closed


def test_uvicorn_gets_the_connection_options(ckpt):
    from serving.server import MAX_HEADER_BYTES, uvicorn_config

    cfg = fault_config(ckpt, max_connections=77, keep_alive_timeout_s=3.0,
                       graceful_shutdown_s=9.0)
    app = create_app(cfg, planners=[])
    uc = uvicorn_config(app, cfg)
    assert uc.limit_concurrency == 77 and uc.timeout_keep_alive == 3.0
    assert uc.timeout_graceful_shutdown == 9.0
    assert uc.h11_max_incomplete_event_size == MAX_HEADER_BYTES
    assert uc.http.__name__ == "TimedH11Protocol"


def test_client_gone_mid_upload_is_499_without_traceback(srv, normal_answer, caplog):
    _, http, port = srv
    before = metric(http, "prismad_client_disconnects_total", route="/v1/plan")
    caplog.set_level(logging.INFO)
    # the access log at INFO even when an earlier in-process closed-loop run quieted the
    # service loggers (prismad closed-loop sets prismad.serving to WARNING)
    caplog.set_level(logging.INFO, logger="prismad.serving")
    for _ in range(5):
        s = open_socket(port)
        s.sendall(b"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                  b"Content-Length: 1000000\r\n\r\n" + b" " * 5000)
        time.sleep(0.05)
        s.close()
    t0 = time.time()
    while metric(http, "prismad_client_disconnects_total", route="/v1/plan") < before + 5 \
            and time.time() - t0 < 5:
        time.sleep(0.05)
    assert metric(http, "prismad_client_disconnects_total", route="/v1/plan") == before + 5
    assert metric(http, "prismad_requests_total", route="/v1/plan", status="500") == 0
    access = [r.getMessage() for r in caplog.records if r.name == "prismad.serving.access"]
    assert sum(" 499 " in m for m in access) >= 5
    assert not [r for r in caplog.records if r.exc_info or "Traceback" in r.getMessage()]
    assert_healthy(srv, normal_answer)


def test_client_gone_while_queued_drops_its_frame(ckpt, planner, caplog):
    from tests.test_serving_engine import RecordingPlanner

    gate = threading.Event()
    rec = RecordingPlanner(planner)
    app = create_app(fault_config(ckpt, max_batch_size=1), planners=[rec])
    caplog.set_level(logging.INFO)
    # the access log at INFO even when an earlier in-process closed-loop run quieted the
    # service loggers (prismad closed-loop sets prismad.serving to WARNING)
    caplog.set_level(logging.INFO, logger="prismad.serving")
    with live_server(app) as url, httpx.Client(base_url=url, timeout=30) as http:
        assert app.state.service.wait_ready(60)
        engine = app.state.service.engine  # set once loaded
        rec.gate, rec.entered = gate, threading.Event()
        rec.batch_sizes.clear()
        with ThreadPoolExecutor(1) as pool:
            first = pool.submit(post_v1, http, NORMAL, {"command": 2})
            assert rec.entered.wait(10)
            port = int(url.rsplit(":", 1)[1])
            body, headers = frame_parts(encoded_frame(980), {
                "command": 2, "sequence_id": "gone", "timestamp_us": 0})
            s = open_socket(port)
            s.sendall(b"POST /v1/plan HTTP/1.1\r\nHost: x\r\n" + "".join(
                f"{k}: {v}\r\n" for k, v in headers.items()).encode()
                + f"Content-Length: {len(body)}\r\n\r\n".encode() + body)
            t0 = time.time()
            while engine.queue_depth < 1 and time.time() - t0 < 10:
                time.sleep(0.01)
            s.close()  # gone while its frame waits behind the held one
            t0 = time.time()
            while engine.queue_depth and time.time() - t0 < 10:
                time.sleep(0.01)
            assert engine.queue_depth == 0
            gate.set()
            assert first.result().status_code == 200
        rec.gate = None
        assert rec.batch_sizes == [1]  # the dropped frame never reached the model
        r = post_v1(http, encoded_frame(981), {"command": 2, "sequence_id": "gone",
                                               "timestamp_us": 500_000})
        assert r.json()["sequence"]["reset_reason"] == "unknown_sequence"  # never applied
        assert metric(http, "prismad_frames_total", outcome="cancelled") == 1
    assert any(" 499 " in r.getMessage() for r in caplog.records
               if r.name == "prismad.serving.access")


# -- logs --------------------------------------------------------------------------------------
def test_log_fields_cannot_forge_a_line(srv, caplog):
    caplog.set_level(logging.INFO)
    # the access log at INFO even when an earlier in-process closed-loop run quieted the
    # service loggers (prismad closed-loop sets prismad.serving to WARNING)
    caplog.set_level(logging.INFO, logger="prismad.serving")
    forged = "x\nrid=forged POST /v1/plan 200 1.0ms key=admin"
    r = post_v1(srv[1], NORMAL, {"command": 2, "sequence_id": forged, "timestamp_us": 0})
    assert r.status_code == 200
    srv[1].get("/healthz%0Arid=forged")
    lines = [r.getMessage() for r in caplog.records if r.name == "prismad.serving.access"]
    assert lines and all("\n" not in m for m in lines)
    assert any(json.dumps(forged) in m for m in lines)
    assert log_value("plain-id_1") == "plain-id_1" and log_value("a b") == '"a b"'


# -- non-finite answers -------------------------------------------------------------------------
def test_non_finite_model_answer_is_422_and_keeps_no_state(ckpt, planner, xs_cfg):
    class NanPlanner:
        def __init__(self, inner):
            self.inner, self.cfg, self.model_id = inner, inner.cfg, inner.model_id
            self.backend, self.expert_names = inner.backend, inner.expert_names
            self.poison = False

        def initial_state(self, b):
            return self.inner.initial_state(b)

        def plan(self, inputs, state):
            out, st = self.inner.plan(inputs, state)
            if self.poison:
                out["plan"] = np.full_like(out["plan"], np.nan)
            return out, st

    nan = NanPlanner(planner)
    app = create_app(fault_config(ckpt), planners=[nan])
    frames = [encoded_frame(990 + i) for i in range(3)]
    with live_server(app) as url, httpx.Client(base_url=url, timeout=30) as http:
        assert app.state.service.wait_ready(60)
        seq = {"command": 2, "sequence_id": "nan"}
        assert post_v1(http, frames[0], dict(seq, timestamp_us=0)).status_code == 200
        nan.poison = True
        r = post_v1(http, frames[1], dict(seq, timestamp_us=500_000))
        assert_refused(r, 422, "plan", "not finite")
        body, headers = kserve_body(model_rows(xs_cfg, camera_images(995)))
        r2 = http.post("/v2/models/prismad/infer", content=body, headers=headers)
        assert_refused(r2, 400, "not finite")
        assert "outputs" not in strict_json(r2.text) and "trajectory" not in strict_json(r.text)
        nan.poison = False
        r = post_v1(http, frames[2], dict(seq, timestamp_us=1_000_000))
        assert r.status_code == 200
    # the failed frame left no state: frame 2 ran on frame 0's state (dt 1 s)
    ref = plan_direct(planner, [reference_inputs(xs_cfg, frames[i]) for i in (0, 2)],
                      [0, 1_000_000])
    np.testing.assert_allclose(r.json()["trajectory"], ref[1]["plan"][0], atol=ATOL)
    assert r.json()["sequence"]["dt_s"] == pytest.approx(1.0)


# -- one process: SIGTERM drain exits 0, an upload cut at shutdown is no traceback -------------
def test_sigterm_drain_exits_0_without_tracebacks(ckpt, tmp_path):
    from benchmarks.faults import FaultServer

    log = tmp_path / "serve.log"
    server = FaultServer(str(ckpt), "torch", {"--graceful-shutdown-s": "1",
                                              "--body-timeout-s": "30"}, log_path=log)
    try:
        with httpx.Client(base_url=server.url, timeout=30, trust_env=False) as http:
            assert post_v1(http, NORMAL, {"command": 2}).status_code == 200
        s = open_socket(server.port)  # an upload still running when the grace time ends
        s.sendall(b"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                  b"Content-Length: 100000\r\n\r\n{")
        time.sleep(0.3)
        t0 = time.monotonic()
        code = server.stop(timeout=30)
        s.close()
    finally:
        server.stop()
    text = log.read_text()
    assert code == 0, text
    assert time.monotonic() - t0 < 20
    assert "Traceback" not in text, text
    assert "cancelled_at_shutdown" in text and " 503 " in text
