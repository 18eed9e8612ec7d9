"""Sequence state outside the process: engines sharing one real Redis (tests/redis_helpers.py).

Two engines stand for two replicas: each has its own batcher and its own planner over the same
weights, and they share nothing but the Redis store. Answers are compared with the planner run
frame by frame in one process, with the tolerance of the single-process sequence tests.
"""

from __future__ import annotations

import random
import threading
import time
import uuid

import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient

from prismad.checkpoint import save_checkpoint
from prismad.config import get_config
from prismad.model.prismad import PrismAD
from prismad.planner import TorchPlanner
from serving.app import create_app
from serving.config import ServingConfig
from serving.engine import Engine, EngineOptions, FrameRequest
from serving.errors import StaleFrame, TooManySequences
from serving.state_store import (MemorySequenceStore, RedisSequenceStore, model_version,
                                 pack_arrays, seq_hash, unpack_arrays)
from tests.redis_helpers import redis_server  # noqa: F401,F811 - the fixture
from tests.serving_helpers import encoded_frame, multipart_files, plan_direct, reference_inputs
from tests.test_serving_engine import RecordingPlanner, assert_same, frames, run_alone

STEP = 500_000  # 0.5 s between frames


@pytest.fixture(scope="module")
def planner(xs_model):
    return TorchPlanner(xs_model)


@pytest.fixture
def store_url(redis_server):  # noqa: F811 - the fixture above
    """Each test its own key prefix in the module's Redis."""
    prefix = f"t{uuid.uuid4().hex[:8]}:"
    stores = []

    def make():
        stores.append(RedisSequenceStore(redis_server.url, prefix=prefix))
        return stores[-1]

    yield make
    for s in stores:
        s.close()


def engine_on(store, planner, **opts):
    base = dict(max_batch_size=4, max_queue_delay_ms=2)
    base.update(opts)
    return Engine(planner, EngineOptions(**base), store=store).start()


def send(engine, row, sid, ts, owner="", **kw):
    return engine.submit(FrameRequest(inputs=row, sequence_id=sid, timestamp_us=ts, owner=owner,
                                      **kw))


class LoggingPlanner(RecordingPlanner):
    """Records which frames ran (by their ego_status[0] tag), in order, across engines."""

    def __init__(self, inner, log, name, gate=None):
        super().__init__(inner, gate=gate)
        self.log, self.name = log, name

    def plan(self, inputs, state):
        out = super().plan(inputs, state)
        for tag in inputs["ego_status"][:, 0]:
            self.log.append((self.name, round(float(tag), 3)))
        return out


def tagged(rows, base):
    """Frames whose ego_status[0] names them (base + index)."""
    out = []
    for i, r in enumerate(rows):
        es = np.array(r["ego_status"], np.float32)
        es[0] = base + i
        out.append(dict(r, ego_status=es))
    return out


def test_packed_arrays_round_trip():
    arrays = {"a": np.arange(12, dtype=np.float32).reshape(1, 3, 4), "m": np.array([True, False]),
              "s": np.int64(7) * np.ones((), np.int64)}
    back = unpack_arrays(pack_arrays(arrays))
    for k, v in arrays.items():
        assert back[k].dtype == v.dtype and back[k].shape == v.shape
        np.testing.assert_array_equal(back[k], v)


def test_two_engines_share_redis_interleaved_sequences(planner, xs_cfg, store_url):
    engines = [engine_on(store_url(), RecordingPlanner(planner), max_batch_size=8,
                         max_queue_delay_ms=10) for _ in range(2)]
    seqs = {f"s{i}": frames(xs_cfg, 4, seed=40 + i) for i in range(8)}
    ts = [i * STEP for i in range(4)]
    got: dict[str, list] = {s: [] for s in seqs}
    picks: dict[str, list] = {s: [] for s in seqs}
    rng = random.Random(0)
    choice = {s: [rng.randrange(2) for _ in ts] for s in seqs}  # each frame to a random engine

    def client(sid):
        for i, row in enumerate(seqs[sid]):
            e = choice[sid][i]
            picks[sid].append(e)
            got[sid].append(send(engines[e], row, sid, ts[i], sequence_start=(i == 0)).result(20))

    try:
        threads = [threading.Thread(target=client, args=(s,)) for s in seqs]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
    finally:
        for e in engines:
            e.stop()
    assert all(e.calls[0] > 0 for e in engines)
    switches = sum(a != b for s in seqs for a, b in zip(picks[s], picks[s][1:]))
    assert switches >= 6  # sequences really moved between the engines
    for sid, rows in seqs.items():
        ref = run_alone(planner, rows, ts)
        assert len(got[sid]) == len(rows)
        for i, (res, r) in enumerate(zip(got[sid], ref)):
            assert res.state_valid == (i > 0) and not res.state_reset
            assert_same(res.outputs, r)


def test_concurrent_frames_of_one_sequence_run_in_timestamp_order_once(planner, xs_cfg,
                                                                      store_url):
    order: list = []
    gate_a = threading.Event()
    pa = LoggingPlanner(planner, order, "A", gate=gate_a)
    pb = LoggingPlanner(planner, order, "B")
    a, b = engine_on(store_url(), pa), engine_on(store_url(), pb)
    rows = tagged(frames(xs_cfg, 5, seed=60), 10.0)
    ts = [i * STEP for i in range(5)]
    try:
        gate_a.set()
        r0 = send(a, rows[0], "q", ts[0], sequence_start=True).result(20)
        gate_a.clear()
        pa.entered.clear()
        f1 = send(a, rows[1], "q", ts[1])  # A is inside the model call with frame 1 ...
        assert pa.entered.wait(10)
        # ... when frames 3 (to A) and 2 (to B) arrive together. A is free first after frame
        # 1 but must wait for frame 2, which is pending at B; B waits for A's lease.
        f3 = send(a, rows[3], "q", ts[3])
        f2 = send(b, rows[2], "q", ts[2])
        time.sleep(0.2)
        assert not f2.done() and not f3.done()
        gate_a.set()
        results = [r0, f1.result(20), f2.result(20), f3.result(20)]
        # the same frame 4 at both engines at once: it runs once, the other gets its answer
        both = [send(e, rows[4], "q", ts[4]) for e in (a, b)]
        dups = [f.result(20) for f in both]
    finally:
        gate_a.set()
        a.stop()
        b.stop()
    ran = [tag for _, tag in order]
    assert ran == [10.0, 11.0, 12.0, 13.0, 14.0]  # timestamp order, each frame once
    assert [e for e, t in order if t == 12.0] == ["B"]  # A waited for the frame pending at B
    assert sorted(d.replayed for d in dups) == [False, True]
    np.testing.assert_array_equal(dups[0].outputs["plan"], dups[1].outputs["plan"])
    for res, r in zip(results + dups[:1], run_alone(planner, rows, ts)):
        assert_same(res.outputs, r)


def test_engine_killed_mid_sequence_other_continues(planner, xs_cfg, store_url, monkeypatch):
    monkeypatch.setattr("serving.engine.LEASE_MARGIN_S", 0.5)
    hang = threading.Event()  # never set while the test needs it: engine A is dead
    pa = RecordingPlanner(planner)
    a, b = engine_on(store_url(), pa), engine_on(store_url(), RecordingPlanner(planner))
    rows = frames(xs_cfg, 6, seed=70)
    ts = [i * STEP for i in range(6)]
    got = []
    try:
        for i in range(3):
            got.append(send(a, rows[i], "k", ts[i], sequence_start=(i == 0)).result(20))
        pa.gate = hang  # A hangs in its next model call, holding the sequence's lease
        pa.entered.clear()
        lost = send(a, rows[3], "k", ts[3], timeout_s=1.0)
        assert pa.entered.wait(10)
        t0 = time.monotonic()
        # the client gives up on A and sends frame 3 to B: B waits for A's lease to run out
        # (frame 3's deadline at A + the margin), then continues from the stored state
        got.append(send(b, rows[3], "k", ts[3], timeout_s=10).result(20))
        waited = time.monotonic() - t0
        for i in (4, 5):
            got.append(send(b, rows[i], "k", ts[i]).result(20))
        hang.set()  # A wakes up after its deadline: its late answer is refused, not stored
        with pytest.raises(Exception) as err:
            lost.result(20)
        assert getattr(err.value, "status", None) == 504
    finally:
        hang.set()
        a.stop()
        b.stop()
    assert 0.3 < waited < 5
    for res, r in zip(got, run_alone(planner, rows, ts)):
        assert_same(res.outputs, r)
    assert all(r.state_valid for r in got[1:])


def test_engine_stopped_between_frames_other_continues(planner, xs_cfg, store_url):
    sb = store_url()
    a, b = engine_on(store_url(), planner), engine_on(sb, planner)
    rows = frames(xs_cfg, 4, seed=75)
    ts = [i * STEP for i in range(4)]
    try:
        got = [send(a, rows[i], "z", ts[i], sequence_start=(i == 0)).result(20) for i in range(2)]
        a.stop(drain=False)
        got += [send(b, rows[i], "z", ts[i]).result(20) for i in (2, 3)]
        with pytest.raises(StaleFrame):  # B knows the sequence's last timestamp too
            send(b, rows[0], "z", ts[1] - 1).result(20)
        again = send(b, rows[3], "z", ts[3]).result(20)
        blobs = sb.client.keys(f"{sb.prefix}blob:*")
        assert len(blobs) == 2  # the last frame's state and answer; older ones are gone
        assert b.end_sequence("", "z") and not sb.client.keys(f"{sb.prefix}*")
    finally:
        a.stop()
        b.stop()
    assert again.replayed
    for res, r in zip(got, run_alone(planner, rows, ts)):
        assert_same(res.outputs, r)


def test_idle_sequences_expire_by_ttl(planner, xs_cfg, store_url):
    store = store_url()
    engine = engine_on(store, planner, sequence_idle_timeout_s=0.4)
    rows = frames(xs_cfg, 2, seed=80)
    try:
        send(engine, rows[0], "ttl", 0, sequence_start=True).result(20)
        assert engine.has_sequence("", "ttl") and engine.active_sequences == 1
        ttl_ms = store.client.pttl(f"{store.prefix}seq:{seq_hash(('', 'ttl'))}")
        assert 0 < ttl_ms <= 400
        time.sleep(0.6)
        assert not engine.has_sequence("", "ttl") and engine.active_sequences == 0
        res = send(engine, rows[1], "ttl", STEP).result(20)
    finally:
        engine.stop()
    assert res.state_reset and res.reset_reason == "unknown_sequence"


def test_an_owner_cannot_read_another_keys_sequence(planner, xs_cfg, store_url):
    store = store_url()
    engine = engine_on(store, planner)
    rows = frames(xs_cfg, 3, seed=90)
    try:
        send(engine, rows[0], "shared-name", 0, owner="k1", sequence_start=True).result(20)
        other = send(engine, rows[1], "shared-name", STEP, owner="k2").result(20)
        assert other.state_reset and other.reset_reason == "unknown_sequence"
        assert not engine.end_sequence("k3", "shared-name")  # cannot delete it either
        # a record copied under another key's name (a forged or colliding key) is not used
        src = f"{store.prefix}seq:{seq_hash(('k1', 'shared-name'))}"
        dst = f"{store.prefix}seq:{seq_hash(('k4', 'shared-name'))}"
        store.client.copy(src, dst)
        forged = send(engine, rows[1], "shared-name", STEP, owner="k4").result(20)
        assert forged.state_reset and forged.reset_reason == "unknown_sequence"
        mine = send(engine, rows[1], "shared-name", STEP, owner="k1").result(20)
    finally:
        engine.stop()
    assert mine.state_valid
    assert_same(mine.outputs, run_alone(planner, rows[:2], [0, STEP])[1])
    assert_same(other.outputs, run_alone(planner, [rows[1]], [STEP])[0])


def test_a_replica_with_another_model_resets_flagged(planner, xs_cfg, store_url):
    torch.manual_seed(1)
    other_planner = TorchPlanner(PrismAD(get_config("xs")).eval())
    assert model_version(other_planner) != model_version(planner)
    a, c = engine_on(store_url(), planner), engine_on(store_url(), other_planner)
    rows = frames(xs_cfg, 3, seed=95)
    try:
        send(a, rows[0], "v", 0, sequence_start=True).result(20)
        res = send(c, rows[1], "v", STEP).result(20)
        back = send(a, rows[2], "v", 2 * STEP).result(20)  # and back: C's state is refused too
    finally:
        a.stop()
        c.stop()
    assert res.state_reset and res.reset_reason == "model_version" and not res.state_valid
    assert back.reset_reason == "model_version"


def test_lease_check_and_set_and_cap_across_replicas(planner, xs_cfg, store_url):
    s1, s2 = store_url(), store_url()
    key = ("", "cas")
    g = s1.acquire(key, 10, None, 5.0)
    assert g is not None and g.meta is None
    assert s2.acquire(key, 10, None, 5.0) is None  # leased
    s1.client.delete(f"{s1.prefix}lease:{seq_hash(key)}")  # the lease ran out
    g2 = s2.acquire(key, 10, None, 5.0)
    assert g2 is not None
    out = {"plan": np.zeros((6, 2), np.float32)}
    assert s1.commit(key, g, None, 10, "v", {"x": np.ones(2)}, out, {}, 10.0, 0.0) == "lost"
    assert s2.commit(key, g2, None, 10, "v", {"x": np.ones(2)}, out, {}, 10.0, 0.0) == "ok"
    # an older frame pending anywhere blocks a newer one; its ticket expires with its deadline
    t = s1.register(key, 20, 0.3)
    assert s2.acquire(key, 30, None, 5.0) is None
    time.sleep(0.4)
    g3 = s2.acquire(key, 30, None, 5.0)
    assert g3 is not None and g3.meta.last_ts == 10
    s2.release(key, g3, None, None, 0.0)
    s1.release(key, None, t, None, 0.0)
    # the per-key cap counts the key's sequences in the shared store
    a = engine_on(s1, planner, max_sequences_per_key=2)
    b = engine_on(s2, planner, max_sequences_per_key=2)
    row = frames(xs_cfg, 1, seed=99)[0]
    try:
        send(a, row, "c1", 0, owner="cap", sequence_start=True).result(20)
        send(a, row, "c2", 0, owner="cap", sequence_start=True).result(20)
        with pytest.raises(TooManySequences):
            send(b, row, "c3", 0, owner="cap")
    finally:
        a.stop()
        b.stop()


def test_memory_store_is_the_default(planner):
    engine = Engine(planner)
    assert isinstance(engine.store, MemorySequenceStore) and not engine.store.shared


def test_two_http_services_share_redis(xs_model, xs_cfg, redis_server, tmp_path):  # noqa: F811
    ckpt = save_checkpoint(xs_model, tmp_path / "ckpt")
    cfg = ServingConfig(model=str(ckpt), backend="torch", threads=1, warmup=False,
                        state_store=redis_server.url,
                        state_store_prefix=f"h{uuid.uuid4().hex[:6]}:")
    planner = TorchPlanner.from_checkpoint(ckpt)
    images = [encoded_frame(200 + i) for i in range(4)]
    with TestClient(create_app(cfg)) as c1, TestClient(create_app(cfg)) as c2:
        for c in (c1, c2):
            assert c.app.state.service.wait_ready(60)
            assert c.get("/readyz").status_code == 200
        bodies = []
        for i, img in enumerate(images):
            meta = {"sequence_id": "web", "timestamp_us": i * STEP, "sequence_start": i == 0,
                    "command": "straight"}
            r = (c1, c2)[i % 2].post("/v1/plan", files=multipart_files(img, meta))
            assert r.status_code == 200, r.text
            bodies.append(r.json())
        assert c2.delete("/v1/sequences/web").status_code == 204  # either replica deletes it
        assert c1.delete("/v1/sequences/web").status_code == 404
    ref = plan_direct(planner, [reference_inputs(xs_cfg, img, command=2) for img in images],
                      [i * STEP for i in range(4)])
    for body, r in zip(bodies, ref):
        np.testing.assert_allclose(body["trajectory"], r["plan"][0], atol=1e-4)
    assert [b["sequence"]["state_valid"] for b in bodies] == [False, True, True, True]
