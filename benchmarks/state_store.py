"""``prismad bench state``: what a sequence costs in the shared store, in bytes and per frame.

- **Bytes per sequence**, from the interface (``prismad.interface.state_specs`` and
  ``output_specs`` at batch 1, no model run): the temporal state, the stored last answer, their
  packed blobs, and what Redis itself reports (``MEMORY USAGE``) for one committed record.
- **Store work per frame**: the calls the engine makes for one frame of a live sequence
  (``exists`` twice: the per-key cap check at hold and at submit; ``register``; ``acquire``;
  ``load_state``; ``commit``), timed against the in-memory store and against a Redis on this
  machine's loopback, with arrays of each config's real sizes (random values).
- **Added latency per frame, end to end** (``--engine-config``, default tiny, random weights):
  the same frames through two engines on one planner, one with the memory store and one with
  Redis, alternating frame by frame; the median of the paired differences.
"""

from __future__ import annotations

import time
import uuid

import numpy as np

from benchmarks.common import machine_info
from prismad.config import get_config
from prismad.interface import output_specs, state_specs


def _arrays(specs, rng) -> dict[str, np.ndarray]:
    out = {}
    for s in specs:
        shape, dt = s.concrete_shape(1), np.dtype(s.numpy_dtype)
        if dt.kind == "f":
            out[s.name] = rng.standard_normal(shape).astype(dt)
        elif dt.kind == "b":
            out[s.name] = rng.random(shape) < 0.5
        else:
            out[s.name] = rng.integers(0, 8, shape).astype(dt)
    return out


def sizes(cfg_name: str) -> dict:
    from serving.state_store import pack_arrays

    cfg = get_config(cfg_name)
    rng = np.random.default_rng(0)
    state = _arrays(state_specs(cfg), rng)
    outputs = {k: v[0] for k, v in _arrays(output_specs(cfg), rng).items()}
    return {"config": cfg_name,
            "state_bytes": int(sum(a.nbytes for a in state.values())),
            "answer_bytes": int(sum(a.nbytes for a in outputs.values())),
            "state_packed_bytes": len(pack_arrays(state)),
            "answer_packed_bytes": len(pack_arrays(outputs)),
            "state_tensors": {k: list(v.shape) for k, v in state.items()}}


def _p50(xs) -> float:
    return float(np.median(xs)) if xs else float("nan")


def store_ops(store, cfg_name: str, iters: int) -> dict:
    """Median ms per call of one frame's store work, and the record's size in Redis."""
    from serving.state_store import RedisSequenceStore

    cfg = get_config(cfg_name)
    rng = np.random.default_rng(1)
    state = _arrays(state_specs(cfg), rng)
    outputs = {k: v[0] for k, v in _arrays(output_specs(cfg), rng).items()}
    key = ("bench", f"seq-{uuid.uuid4().hex[:8]}")
    times: dict[str, list] = {k: [] for k in ("exists x2", "register", "acquire", "load_state",
                                              "commit")}
    total = []
    grant = store.acquire(key, 0, None, 30.0)
    store.commit(key, grant, None, 0, "v", state, outputs, {}, 600.0, 0.0)
    for i in range(1, iters + 1):
        ts = i * 500_000
        t0 = time.perf_counter()
        store.exists(key)
        store.exists(key)
        t1 = time.perf_counter()
        ticket = store.register(key, ts, 30.0)
        t2 = time.perf_counter()
        grant = store.acquire(key, ts, ticket, 30.0)
        t3 = time.perf_counter()
        loaded = store.load_state(key, grant)
        t4 = time.perf_counter()
        assert loaded is not None and grant.meta.last_ts == ts - 500_000
        outcome = store.commit(key, grant, ticket, ts, "v", state, outputs, {}, 600.0, 0.0)
        t5 = time.perf_counter()
        assert outcome == "ok", outcome
        for name, (a, b) in zip(times, ((t0, t1), (t1, t2), (t2, t3), (t3, t4), (t4, t5))):
            times[name].append((b - a) * 1e3)
        total.append((t5 - t0) * 1e3)
    row = {"store": store.name, "config": cfg_name, "iters": iters,
           "ms_p50": {k: round(_p50(v), 4) for k, v in times.items()},
           "ms_min": {k: round(min(v), 4) for k, v in times.items()},
           "frame_ms_p50": round(_p50(total), 4), "frame_ms_min": round(min(total), 4),
           "frame_ms_p95": round(float(np.percentile(total, 95)), 4)}
    if isinstance(store, RedisSequenceStore):
        from serving.state_store import seq_hash

        rec = f"{store.prefix}seq:{seq_hash(key)}"
        names = [rec] + [k for k in store.client.hmget(rec, "state_key", "outputs_key") if k]
        row["redis_memory_usage_bytes"] = int(sum(store.client.memory_usage(k, samples=0) or 0
                                                  for k in names))
    store.delete(key)
    return row


def engine_latency(cfg_name: str, redis_url: str, frames: int, threads: int) -> dict:
    """Sequential frames of one sequence through a memory-store engine and a Redis-store
    engine on the same planner, alternating; latencies and their paired differences."""
    import torch

    from prismad.model.prismad import PrismAD
    from prismad.planner import TorchPlanner
    from serving.engine import FRAME_INPUTS, Engine, EngineOptions, FrameRequest
    from serving.state_store import MemorySequenceStore, RedisSequenceStore

    cfg = get_config(cfg_name)
    torch.manual_seed(0)
    planner = TorchPlanner(PrismAD(cfg).eval(), threads=threads)
    rng = np.random.default_rng(2)
    rows = []
    for _ in range(4):
        rows.append({
            "images": rng.integers(0, 256, (6, cfg.image_height, cfg.image_width, 3), np.uint8),
            "ego2img": np.tile(np.eye(4, dtype=np.float32), (6, 1, 1)),
            "command": np.int64(2), "ego_status": np.zeros(10, np.float32),
            "ego2world": np.eye(4, dtype=np.float32), "top_k": np.int64(cfg.default_top_k),
            "expert_mask": np.ones(3, bool)})
    assert set(rows[0]) == set(FRAME_INPUTS)
    opts = EngineOptions(max_queue_delay_ms=0)
    redis_store = RedisSequenceStore(redis_url, prefix=f"bench{uuid.uuid4().hex[:6]}:")
    engines = {"memory": Engine(planner, opts, store=MemorySequenceStore()).start(),
               "redis": Engine(planner, opts, store=redis_store).start()}
    lat: dict[str, list] = {k: [] for k in engines}
    try:
        for i in range(frames + 3):
            order = list(engines) if i % 2 == 0 else list(engines)[::-1]
            for name in order:
                req = FrameRequest(inputs=rows[i % 4], sequence_id="lat", timestamp_us=i * 500_000,
                                   sequence_start=i == 0)
                t0 = time.perf_counter()
                res = engines[name].submit(req).result(60)
                if i >= 3:  # the first frames warm up
                    lat[name].append((time.perf_counter() - t0) * 1e3)
                assert res.state_valid == (i > 0)
    finally:
        for e in engines.values():
            e.stop()
        redis_store.close()
    diff = [r - m for r, m in zip(lat["redis"], lat["memory"])]
    return {"config": cfg_name, "frames": frames, "threads": threads,
            "latency_ms_p50": {k: round(_p50(v), 3) for k, v in lat.items()},
            "added_ms_p50": round(_p50(diff), 3),
            "added_ms_mean": round(float(np.mean(diff)), 3)}


def run_state(configs=("tiny", "paper"), iters: int = 200, engine_config: str | None = "tiny",
              engine_frames: int = 60, threads: int = 1, redis_url: str | None = None,
              note: str | None = None, log=print) -> dict:
    from benchmarks.local_redis import LocalRedis
    from serving.state_store import MemorySequenceStore, RedisSequenceStore

    server = None
    if redis_url is None:
        server = LocalRedis()
        redis_url = server.url
        log(f"started redis-server {server.version()} on {redis_url}")
    try:
        import redis

        version = str(redis.Redis.from_url(redis_url).info("server").get("redis_version", "?"))
        rows_sizes = [sizes(c) for c in configs]
        ops = []
        for c in configs:
            # redis: the next frame on the replica that wrote the state (its cache) or on
            # another one (downloaded: cache off)
            for label, store in (
                    ("memory", MemorySequenceStore()),
                    ("redis same replica", RedisSequenceStore(
                        redis_url, prefix=f"bench{uuid.uuid4().hex[:6]}:")),
                    ("redis other replica", RedisSequenceStore(
                        redis_url, prefix=f"bench{uuid.uuid4().hex[:6]}:", cache_mb=0))):
                n = iters if c != "paper" else max(10, iters // 4)
                ops.append(dict(store_ops(store, c, n), store=label))
                store.close()
                log(f"  {c} {label}: {ops[-1]['frame_ms_p50']:.3f} ms per frame")
        e2e = None
        if engine_config:
            e2e = engine_latency(engine_config, redis_url, engine_frames, threads)
            log(f"  engine {engine_config}: +{e2e['added_ms_p50']:.2f} ms per frame with Redis")
    finally:
        if server is not None:
            server.stop()
    return {"benchmark": "state", "machine": machine_info(threads), "redis_version": version,
            "redis": "local redis-server on loopback", "note": note,
            "sizes": rows_sizes, "store_ops": ops, "engine": e2e}


def state_markdown(report: dict) -> str:
    lines = [f"Sequence state store ({report['machine'].get('date_utc', '')[:10]}, redis "
             f"{report['redis_version']} on loopback"
             + (f"; {report['note']}" if report.get("note") else "") + ")", "",
             "| config | state (tensors) | last answer | Redis MEMORY USAGE per sequence |",
             "|---|---|---|---|"]
    usage = {o["config"]: o.get("redis_memory_usage_bytes", 0) for o in report["store_ops"]
             if "redis_memory_usage_bytes" in o}
    for s in report["sizes"]:
        lines.append(f"| {s['config']} | {s['state_bytes']:,} B | {s['answer_bytes']:,} B | "
                     f"{usage.get(s['config'], 0):,} B |")
    lines += ["", "Store work per frame of a live sequence (the engine's calls: exists x2, "
              "register, acquire, load_state, commit), ms, p50 (min):", "",
              "| config | store | per frame | load_state | commit |", "|---|---|---|---|---|"]
    for o in report["store_ops"]:
        lines.append(f"| {o['config']} | {o['store']} | {o['frame_ms_p50']:.3f} "
                     f"({o['frame_ms_min']:.3f}) | {o['ms_p50']['load_state']:.3f} "
                     f"({o['ms_min']['load_state']:.3f}) | {o['ms_p50']['commit']:.3f} "
                     f"({o['ms_min']['commit']:.3f}) |")
    e = report.get("engine")
    if e:
        lines += ["", f"End to end ({e['config']}, random weights, {e['threads']} thread, "
                  f"{e['frames']} frames alternating): {e['latency_ms_p50']['memory']:.2f} ms "
                  f"(memory) vs {e['latency_ms_p50']['redis']:.2f} ms (Redis) per frame, "
                  f"added p50 {e['added_ms_p50']:+.2f} ms (mean {e['added_ms_mean']:+.2f})."]
    return "\n".join(lines)
