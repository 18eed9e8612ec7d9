"""``prismad bench scale``: Ray Serve throughput per replica count and per batcher, one run.

Starts a Redis (loopback) and a local Ray, then for each (batching, replica count) deploys
``serving.ray_app`` with the shared Redis store, warms it up and drives ``POST /v1/plan`` with
``benchmarks.http_load``'s load generator (whole sequences of JPEG frames per client, state
threaded by the server) at one concurrency for ``duration_s``. Every answer names the replica
that served it (``x-prismad-replica``), so the report says how the load was spread.
"""

from __future__ import annotations

import asyncio
import tempfile
import time

from benchmarks.common import machine_info
from prismad.devices import available_cpus


def _random_checkpoint(config: str, out: str) -> str:
    import torch

    from prismad.checkpoint import save_checkpoint
    from prismad.config import get_config
    from prismad.model.prismad import PrismAD

    torch.manual_seed(0)
    return str(save_checkpoint(PrismAD(get_config(config)).eval(), out))


def _wait_ready(url: str, replicas: int, limit_s: float = 300) -> None:
    import httpx

    t_end = time.monotonic() + limit_s
    while time.monotonic() < t_end:
        try:
            if httpx.get(url + "/readyz", timeout=5, trust_env=False).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.5)
    raise RuntimeError(f"Ray Serve app with {replicas} replica(s) not ready in {limit_s:.0f} s")


def _spread(url: str, n: int = 40) -> dict:
    """Replicas answering /healthz through the proxy (how the router spreads requests)."""
    import httpx

    seen: dict[str, int] = {}
    with httpx.Client(timeout=10, trust_env=False) as c:
        for _ in range(n):
            r = c.get(url + "/healthz")
            name = r.headers.get("x-prismad-replica", "?")
            seen[name] = seen.get(name, 0) + 1
    return seen


def run_scale(model: str | None = None, config: str = "tiny", backend: str = "auto",
              replicas=(1, 2), batching=("engine", "serve"), concurrency: int = 16,
              duration_s: float = 20.0, height: int = 900, width: int = 1600,
              replica_cpus: float = 1.0, threads: int = 1, redis_url: str | None = None,
              sequences: int = 4, frames: int = 10, warmup_requests: int = 8,
              note: str | None = None, log=print) -> dict:
    import ray
    from ray import serve

    from benchmarks.http_load import Corpus, _level, _summarise
    from benchmarks.local_redis import LocalRedis, free_port
    from serving.config import ServingConfig
    from serving.ray_app import APP_NAME, build

    t0 = time.perf_counter()
    corpus = Corpus(sequences, frames, height, width)
    log(f"encoded {corpus.frames} frames ({width}x{height} JPEGs) in "
        f"{time.perf_counter() - t0:.1f} s")
    server = None
    tmp = tempfile.TemporaryDirectory(prefix="prismad-scale-")
    if model is None:
        model = _random_checkpoint(config, tmp.name + "/ckpt")
        backend = "torch"
        log(f"random {config} model saved to a temporary checkpoint")
    if redis_url is None:
        server = LocalRedis()
        redis_url = server.url
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    levels = []
    ray.init(num_cpus=max(available_cpus(), int(max(replicas) * replica_cpus) + 1),
             include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        serve.start(http_options={"host": "127.0.0.1", "port": port})
        for mode in batching:
            for n in replicas:
                cfg = ServingConfig(model=model, backend=backend, threads=threads,
                                    state_store=redis_url, ray_num_replicas=n,
                                    ray_replica_cpus=replica_cpus, ray_batching=mode,
                                    state_store_prefix=f"scale-{mode}-{n}:",
                                    log_level="warning")
                t_dep = time.perf_counter()
                serve.run(build(cfg), name=APP_NAME, route_prefix="/")
                _wait_ready(url, n)
                deploy_s = time.perf_counter() - t_dep
                asyncio.run(_level(url, corpus, 1, 1e9, warmup_requests, None, 60.0))
                spread = _spread(url)
                cpu0 = time.process_time()
                records, wall = asyncio.run(_level(url, corpus, concurrency, duration_s, None,
                                                   None, 60.0))
                row = _summarise(records, wall, concurrency, time.process_time() - cpu0)
                row.update(replicas=n, batching=mode, deploy_s=round(deploy_s, 1),
                           healthz_spread=spread)
                levels.append(row)
                log(f"  {mode} x{n}: {row['throughput_fps']:.2f} frames/s, "
                    f"p50 {row.get('latency_ms_p50', 0):.0f} ms, mean batch "
                    f"{row.get('mean_batch_size')}, {row['ok']}/{row['requests']} ok")
                serve.delete(APP_NAME)
    finally:
        try:
            serve.shutdown()
        finally:
            ray.shutdown()
            if server is not None:
                server.stop()
            tmp.cleanup()
    return {"benchmark": "scale", "machine": machine_info(threads), "note": note,
            "model": {"path": model if not model.startswith(tmp.name) else f"random {config}",
                      "backend": backend},
            "load": {"concurrency": concurrency, "duration_s": duration_s,
                     "image": f"{width}x{height} JPEG", "sequences": sequences,
                     "frames_per_sequence": frames},
            "replica": {"cpus": replica_cpus, "threads": threads},
            "levels": levels}


def scale_markdown(report: dict) -> str:
    m = report["machine"]
    lines = [f"Ray Serve, {report['model']['path']} ({report['model']['backend']}), "
             f"concurrency {report['load']['concurrency']}, {report['load']['image']}, "
             f"{m['available_cpus']} CPUs, {m['date_utc'][:10]}"
             + (f"; {report['note']}" if report.get("note") else ""), "",
             "| batching | replicas | frames/s | p50 ms | p95 ms | mean batch | ok / sent |",
             "|---|---|---|---|---|---|---|"]
    base = {}
    for r in report["levels"]:
        base.setdefault(r["batching"], r["throughput_fps"])
        lines.append(f"| {r['batching']} | {r['replicas']} | {r['throughput_fps']:.2f} | "
                     f"{r.get('latency_ms_p50', 0):.0f} | {r.get('latency_ms_p95', 0):.0f} | "
                     f"{r.get('mean_batch_size')} | {r['ok']} / {r['requests']} |")
    ratios = []
    for mode in base:
        rows = [r for r in report["levels"] if r["batching"] == mode]
        if len(rows) > 1 and rows[0]["throughput_fps"]:
            ratios.append(f"{mode}: x{rows[-1]['replicas']} / x{rows[0]['replicas']} = "
                          f"{rows[-1]['throughput_fps'] / rows[0]['throughput_fps']:.2f}")
    if ratios:
        lines += ["", "Throughput ratio " + "; ".join(ratios) + "."]
    return "\n".join(lines)
