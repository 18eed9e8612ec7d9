"""``prismad bench soak``: a long run at a fixed fraction of capacity, the server's memory over
it, then SIGTERM with requests in flight.

Starts ``prismad serve --model MODEL`` on a free loopback port (:class:`LocalServer` of
``benchmarks/http_load.py``), measures its capacity briefly (closed loop: ``--capacity-concurrency``
clients posting whole sequences for ``--capacity-s``; or takes ``--rate``), then drives it open
loop at ``--fraction`` of that rate (default 0.8) for ``--duration-s`` (default 600):

- ``--lanes`` stateful lanes, each posting the frames of a rendered sequence in order under one
  ``sequence_id`` (start and end flags set; the next pass over the corpus gets a fresh id), one
  frame at a time: a lane sends its next frame at its scheduled time, or as soon as the previous
  one is answered when it is behind (counted, never a burst);
- stateless frames (no ``sequence_id``) at ``--stateless-share`` of the rate, each sent at its
  scheduled time whatever is still in flight.

Every request sent is accounted for: answered with some HTTP status, or lost (no answer: a
connection error or the client's ``--timeout-s``). The server's ``VmRSS``, thread count and open
file descriptors are read from ``/proc`` every ``--sample-s`` (Linux); memory growth is the RSS at
the end of the load (the last sample before ``--duration-s``) against the RSS when the warm-up
ends (``--warmup-fraction`` of the run), both under load; the RSS once the last answer is in is
reported beside it.

Then (``--sigterm``, default on) ``--sigterm-in-flight`` stateless frames are posted at once, and
as soon as the server counts them in flight (``prismad_requests_in_flight`` of ``/metrics``) the
server gets SIGTERM: every one of them must be answered 200 and the process must exit 0.
Loopback only.
"""

from __future__ import annotations

import asyncio
import collections
import os
import re
import signal
import threading
import time
import uuid
from pathlib import Path

from benchmarks.common import latency_summary, machine_info
from benchmarks.faults import _status_kb
from benchmarks.http_load import BOUNDARY, Corpus, LocalServer, _level
from prismad.devices import available_cpus

HEADERS = {"content-type": f"multipart/form-data; boundary={BOUNDARY}"}


# -- the server's process -------------------------------------------------------------------------
def process_sample(pid: int) -> dict | None:
    """RSS (MiB), threads and open file descriptors of ``pid`` now; None once it is gone."""
    rss = _status_kb(pid, "VmRSS")
    if rss is None:
        return None
    threads = _status_kb(pid, "Threads")  # "Threads:  N" parses like a kB field
    try:
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        fds = None
    return {"rss_mb": round(rss / 1024, 1), "threads": threads, "fds": fds}


class Sampler:
    """Samples :func:`process_sample` every ``every_s`` in a thread, timed from ``start()``."""

    def __init__(self, pid: int, every_s: float):
        self.pid, self.every_s = pid, every_s
        self.samples: list[dict] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.t0 = 0.0

    def sample(self) -> None:
        s = process_sample(self.pid)
        if s is not None:
            self.samples.append({"t_s": round(time.perf_counter() - self.t0, 2), **s})

    def _run(self) -> None:
        while not self._stop.wait(self.every_s):
            self.sample()

    def start(self) -> None:
        self.t0 = time.perf_counter()
        self.sample()
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()
        self.sample()  # the last sample is the end of the load


class StderrTail:
    """Drains the server's stderr pipe (so it can never fill and block the server), keeping the
    last lines and counting tracebacks."""

    def __init__(self, proc, keep: int = 20):
        self.lines: collections.deque = collections.deque(maxlen=keep)
        self.tracebacks = 0
        self._thread = threading.Thread(target=self._run, args=(proc.stderr,), daemon=True)
        self._thread.start()

    def _run(self, stream) -> None:
        for raw in iter(stream.readline, b""):
            line = raw.decode(errors="replace").rstrip()
            self.tracebacks += line.startswith("Traceback")
            self.lines.append(line)

    def join(self, timeout: float = 5.0) -> None:
        self._thread.join(timeout)


# -- the load -------------------------------------------------------------------------------------
class Tally:
    """Requests sent and what came back (event loop only)."""

    def __init__(self, t0: float):
        self.t0 = t0
        self.sent = 0
        self.records: list[dict] = []
        self.lanes_behind = 0

    async def post(self, client, url: str, body: bytes, kind: str) -> dict:
        self.sent += 1
        rec = {"kind": kind, "t_s": time.perf_counter() - self.t0, "status": None}
        t0 = time.perf_counter()
        try:
            r = await client.post(url + "/v1/plan", content=body, headers=HEADERS)
            rec["status"] = r.status_code
        except Exception as exc:  # noqa: BLE001 - a request without an answer is lost, a result
            rec["error"] = type(exc).__name__
        rec["seconds"] = time.perf_counter() - t0
        self.records.append(rec)
        return rec


def _meta(frame: dict, top_k, **extra) -> dict:
    meta = dict(frame["meta"], **extra)
    if top_k is not None:
        meta["top_k"] = top_k
    return meta


async def _lane(lane: int, lanes: int, client, url: str, corpus: Corpus, tally: Tally,
                interval: float, start: float, deadline: float, run_id: str, top_k) -> None:
    """One stateful lane: sequences in order, one frame at a time, every ``interval`` s."""
    nxt = start + interval * lane / lanes  # lanes staggered over one interval
    passes = 0
    while True:
        frames = corpus.sequences[(lane + passes) % len(corpus.sequences)]
        seq_id = f"soak-{run_id}-l{lane}-p{passes}"
        for i, frame in enumerate(frames):
            now = time.perf_counter()
            if nxt > now:
                await asyncio.sleep(nxt - now)
            elif now - nxt > interval:  # the previous answer came after this frame's slot
                tally.lanes_behind += 1
                nxt = now
            if time.perf_counter() >= deadline:
                return
            body = Corpus.body(frame, _meta(frame, top_k, sequence_id=seq_id,
                                            sequence_start=i == 0,
                                            sequence_end=i == len(frames) - 1))
            await tally.post(client, url, body, "sequence")
            nxt += interval
        passes += 1


async def _stateless(client, url: str, corpus: Corpus, tally: Tally, interval: float,
                     start: float, deadline: float, top_k) -> None:
    """Stateless frames every ``interval`` s, open loop (not waiting for earlier answers)."""
    flat = [f for seq in corpus.sequences for f in seq]
    tasks, n = set(), 0
    nxt = start + interval / 2
    while True:
        now = time.perf_counter()
        if nxt > now:
            await asyncio.sleep(nxt - now)
        if time.perf_counter() >= deadline:
            break
        frame = flat[n % len(flat)]
        body = Corpus.body(frame, _meta(frame, top_k))
        task = asyncio.ensure_future(tally.post(client, url, body, "stateless"))
        tasks.add(task)
        task.add_done_callback(tasks.discard)
        n += 1
        nxt += interval
    if tasks:
        await asyncio.gather(*tasks)


async def _soak(url: str, corpus: Corpus, rate: float, duration_s: float, lanes: int,
                stateless_share: float, top_k, timeout_s: float) -> tuple[Tally, float]:
    import httpx

    conns = lanes + min(256, max(16, int(rate * timeout_s * stateless_share) + 1))
    limits = httpx.Limits(max_connections=conns, max_keepalive_connections=conns)
    run_id = uuid.uuid4().hex[:8]
    async with httpx.AsyncClient(timeout=timeout_s, limits=limits, trust_env=False) as client:
        t0 = time.perf_counter()
        tally = Tally(t0)
        deadline = t0 + duration_s
        jobs = []
        seq_rate = rate * (1.0 - stateless_share)
        if lanes and seq_rate > 0:
            interval = lanes / seq_rate
            jobs += [_lane(k, lanes, client, url, corpus, tally, interval, t0, deadline, run_id,
                           top_k) for k in range(lanes)]
        if rate * stateless_share > 0:
            jobs.append(_stateless(client, url, corpus, tally, 1.0 / (rate * stateless_share),
                                   t0, deadline, top_k))
        await asyncio.gather(*jobs)
        wall = time.perf_counter() - t0
    return tally, wall


def _in_flight_gauge(text: str) -> float | None:
    m = re.search(r"^prismad_requests_in_flight\s+(\S+)", text, re.M)
    return float(m.group(1)) if m else None


async def _sigterm(url: str, proc, corpus: Corpus, n: int, top_k, timeout_s: float,
                   wait_s: float = 10.0) -> dict:
    """``n`` stateless frames at once; SIGTERM as soon as the server counts them in flight."""
    import httpx

    flat = [f for seq in corpus.sequences for f in seq]
    limits = httpx.Limits(max_connections=n + 1, max_keepalive_connections=n + 1)
    async with httpx.AsyncClient(timeout=timeout_s, limits=limits, trust_env=False) as client:
        tally = Tally(time.perf_counter())
        tasks = [asyncio.ensure_future(tally.post(
            client, url, Corpus.body(flat[i % len(flat)], _meta(flat[i % len(flat)], top_k)),
            "sigterm")) for i in range(n)]
        server_count, t_wait = None, time.perf_counter()
        while time.perf_counter() - t_wait < wait_s and not all(t.done() for t in tasks):
            try:
                r = await client.get(url + "/metrics")
                server_count = _in_flight_gauge(r.text)
            except Exception:  # noqa: BLE001 - the gauge is a hint, the signal goes anyway
                server_count = None
            if server_count is not None and server_count >= n:
                break
            await asyncio.sleep(0.002)
        client_count = sum(not t.done() for t in tasks)
        t_sig = time.perf_counter()
        proc.send_signal(signal.SIGTERM)
        await asyncio.gather(*tasks)
        answered_s = time.perf_counter() - t_sig
    loop = asyncio.get_running_loop()
    try:
        code = await loop.run_in_executor(None, proc.wait, timeout_s)
    except Exception:  # noqa: BLE001 - subprocess.TimeoutExpired: not exited in time
        code = None
    statuses, lost = _statuses(tally)
    return {"requested": n, "in_flight": client_count,
            "server_in_flight": None if server_count is None else int(server_count),
            "sent": tally.sent, "answered": statuses, "lost": lost,
            "errors": _errors(tally), "all_answered_200": statuses == {"200": n},
            "answered_within_s": round(answered_s, 3),
            "exit_within_s": round(time.perf_counter() - t_sig, 3), "exit_code": code}


def _statuses(tally: Tally) -> tuple[dict, int]:
    out = collections.Counter(str(r["status"]) for r in tally.records if r["status"] is not None)
    return dict(sorted(out.items())), tally.sent - sum(out.values())


def _errors(tally: Tally) -> dict:
    return dict(collections.Counter(r["error"] for r in tally.records if r["status"] is None))


def _latency(records: list[dict]) -> dict:
    ok = [r["seconds"] for r in records if r["status"] == 200]
    return latency_summary(ok, "latency_ms", (50, 99)) if ok else {}


def memory_summary(samples: list[dict], warmup_end_s: float,
                   load_end_s: float | None = None) -> dict:
    """RSS when the warm-up ends (the first sample at or after ``warmup_end_s``) and at the end
    of the load (the last sample before ``load_end_s``: under the same load as the warm-up
    sample), the growth between them in %; and the last sample of all (after the last answer,
    ``rss_after_drain_mb``)."""
    load_end_s = float("inf") if load_end_s is None else load_end_s
    after = [s for s in samples if warmup_end_s <= s["t_s"] <= load_end_s]
    out = {"warmup_end_s": round(warmup_end_s, 2),
           "load_end_s": None if load_end_s == float("inf") else round(load_end_s, 2),
           "rss_start_mb": samples[0]["rss_mb"] if samples else None,
           "rss_warmup_mb": None, "rss_end_mb": None, "growth_pct": None,
           "rss_max_after_warmup_mb": None,
           "rss_after_drain_mb": samples[-1]["rss_mb"] if samples else None}
    if after:
        warm, end = after[0], after[-1]
        out.update({
            "rss_warmup_mb": warm["rss_mb"], "rss_end_mb": end["rss_mb"],
            "growth_pct": round((end["rss_mb"] - warm["rss_mb"]) / warm["rss_mb"] * 100, 2),
            "rss_max_after_warmup_mb": max(s["rss_mb"] for s in after),
            "threads_warmup": warm["threads"], "threads_end": end["threads"],
            "fds_warmup": warm["fds"], "fds_end": end["fds"]})
    out["samples"] = samples
    return out


# -- the run --------------------------------------------------------------------------------------
def run_soak(model: str, backend: str = "auto", duration_s: float = 600.0,
             rate: float | None = None, fraction: float = 0.8, capacity_s: float = 20.0,
             capacity_concurrency: int = 8, lanes: int = 4, stateless_share: float = 0.25,
             sequences: int = 4, frames: int = 10, height: int = 900, width: int = 1600,
             quality: int = 90, top_k: int | None = None, sample_s: float = 5.0,
             warmup_fraction: float = 0.2, sigterm: bool = True, sigterm_in_flight: int = 8,
             server_threads: int = 0, max_batch_size: int = 8, max_queue_delay_ms: float = 5.0,
             timeout_s: float = 60.0, note: str | None = None, log=print) -> dict:
    import httpx

    if duration_s <= 0 or sample_s <= 0 or capacity_s <= 0:
        raise ValueError("--duration-s, --sample-s and --capacity-s must be positive")
    if rate is not None and rate <= 0:
        raise ValueError("--rate must be positive")
    if not 0 < fraction <= 4:
        raise ValueError("--fraction must be in (0, 4]")
    if not 0 <= stateless_share <= 1 or not 0 <= warmup_fraction < 1:
        raise ValueError("--stateless-share must be in [0, 1] and --warmup-fraction in [0, 1)")
    if lanes < 0 or (lanes == 0 and stateless_share < 1):
        raise ValueError("--lanes must be at least 1 unless --stateless-share is 1")
    if sequences < 1 or frames < 1 or capacity_concurrency < 1 or sigterm_in_flight < 1:
        raise ValueError("--sequences, --frames, --capacity-concurrency and "
                         "--sigterm-in-flight must be at least 1")
    if not Path(f"/proc/{os.getpid()}/status").is_file():
        raise OSError("the soak reads the server's memory from /proc (Linux only)")
    t0 = time.perf_counter()
    corpus = Corpus(sequences, frames, height, width, quality)
    log(f"encoded {corpus.frames} frames ({sequences} sequences, six {width}x{height} JPEGs) in "
        f"{time.perf_counter() - t0:.1f} s")
    server = LocalServer(model, backend, server_threads, max_batch_size, max_queue_delay_ms,
                         log=log)
    tail = StderrTail(server.proc)
    url, pid = server.url, server.proc.pid
    try:
        info = httpx.get(url + "/v1/model", timeout=30, trust_env=False).json()
        capacity = None
        if rate is None:
            records, wall = asyncio.run(_level(url, corpus, capacity_concurrency, capacity_s,
                                               None, top_k, timeout_s))
            ok = sum(r["status"] == 200 for r in records)
            capacity = {"concurrency": capacity_concurrency, "seconds": round(wall, 3),
                        "requests": len(records), "ok": ok,
                        "capacity_fps": round(ok / wall, 3) if wall else 0.0,
                        **_latency([{"status": r["status"], "seconds": r["seconds"]}
                                    for r in records])}
            if not ok:
                raise RuntimeError("no request answered 200 while measuring capacity")
            rate = capacity["capacity_fps"] * fraction
            log(f"capacity {capacity['capacity_fps']:.2f} frames/s (closed loop, "
                f"{capacity_concurrency} clients, {wall:.1f} s): soak at {rate:.2f} frames/s")
        else:
            log(f"soak at the given rate {rate:.2f} frames/s")
        sampler = Sampler(pid, sample_s)
        sampler.start()
        try:
            tally, wall = asyncio.run(_soak(url, corpus, rate, duration_s, lanes,
                                            stateless_share, top_k, timeout_s))
        finally:
            sampler.stop()
        statuses, lost = _statuses(tally)
        by_kind = {}
        for kind in ("sequence", "stateless"):
            recs = [r for r in tally.records if r["kind"] == kind]
            by_kind[kind] = {"sent": len(recs), "ok": sum(r["status"] == 200 for r in recs),
                             **_latency(recs)}
        ok = statuses.get("200", 0)
        soak = {"duration_s": duration_s, "drain_s": round(max(0.0, wall - duration_s), 3),
                "wall_s": round(wall, 3), "rate_fps": round(rate, 3), "sent": tally.sent,
                "answered": statuses, "lost": lost, "errors": _errors(tally), "ok": ok,
                "offered_fps": round(tally.sent / duration_s, 3),
                "throughput_fps": round(ok / wall, 3) if wall else 0.0,
                **_latency(tally.records), "by_kind": by_kind,
                "lanes_behind": tally.lanes_behind}
        memory = memory_summary(sampler.samples, warmup_fraction * duration_s, duration_s)
        log(f"soak {duration_s:.0f} s (+{soak['drain_s']:.1f} s for the last answers): sent "
            f"{tally.sent}, answered {statuses}, lost {lost}, "
            f"p50 {soak.get('latency_ms_p50', 0):.1f} ms, p99 {soak.get('latency_ms_p99', 0):.1f} "
            f"ms; RSS {memory['rss_warmup_mb']} -> {memory['rss_end_mb']} MB "
            f"({memory['growth_pct']} %), {memory['rss_after_drain_mb']} MB after the last answer")
        sig = None
        if sigterm:
            sig = asyncio.run(_sigterm(url, server.proc, corpus, sigterm_in_flight, top_k,
                                       timeout_s))
            log(f"SIGTERM with {sig['in_flight']} of {sig['requested']} in flight (server "
                f"counted {sig['server_in_flight']}): answered {sig['answered']}, lost "
                f"{sig['lost']}, exit code {sig['exit_code']}")
    finally:
        server.stop()
        tail.join()
    growth = memory["growth_pct"]
    return {
        "benchmark": "soak",
        "machine": machine_info(server_threads or available_cpus()),
        "server": {"url": url, "pid": pid, "command": server.cmd, "model": info,
                   "max_batch_size": max_batch_size, "max_queue_delay_ms": max_queue_delay_ms,
                   "threads": server_threads, "log_tracebacks": tail.tracebacks,
                   "log_tail": list(tail.lines)},
        "load": {"duration_s": duration_s, "fraction": fraction if capacity else None,
                 "rate_fps": round(rate, 3), "rate_source": "measured" if capacity else "given",
                 "capacity": capacity, "lanes": lanes, "stateless_share": stateless_share,
                 "sequences": sequences, "frames_per_sequence": frames,
                 "image": f"{width}x{height} JPEG q{quality}",
                 "bytes_per_frame": round(corpus.jpeg_bytes / corpus.frames), "top_k": top_k,
                 "timeout_s": timeout_s, "sample_s": sample_s, "warmup_fraction": warmup_fraction},
        "note": note,
        "soak": soak,
        "memory": memory,
        "sigterm": sig,
        # kept_up: the load went out at the rate asked (a server that falls behind slows the
        # lanes, and its backlog is memory in flight: the growth is then not a leak figure)
        "verdict": {"kept_up": soak["offered_fps"] >= 0.95 * rate and tally.lanes_behind == 0,
                    "lost_zero": lost == 0 and (sig is None or sig["lost"] == 0),
                    "growth_under_5_pct": None if growth is None else growth < 5.0,
                    "sigterm_clean": None if sig is None else bool(
                        sig["all_answered_200"] and sig["exit_code"] == 0)},
    }


def _fmt_statuses(statuses: dict) -> str:
    return ", ".join(f"{k} x{v:,}" for k, v in statuses.items()) or "none"


def soak_markdown(report: dict) -> str:
    m, ld, s, mem, sig = (report["machine"], report["load"], report["soak"], report["memory"],
                          report["sigterm"])
    srv = report["server"]["model"]
    cap = ld["capacity"]
    rate = (f"{ld['fraction'] * 100:.0f} % of {cap['capacity_fps']:.2f} frames/s measured "
            f"({ld['rate_fps']:.2f} frames/s)" if cap else f"{ld['rate_fps']:.2f} frames/s (given)")
    lines = [
        f"Soak of `prismad serve` (model `{srv.get('id')}`, {srv.get('backend')}, config "
        f"{srv.get('config')}), loopback, {m['date_utc']}, {m['available_cpus']} CPUs "
        f"(load: {m['load']}); {ld['lanes']} stateful lanes + {ld['stateless_share'] * 100:.0f} % "
        f"stateless frames, six {ld['image']} per frame, open loop at {rate}"
        + (f"; note: {report['note']}" if report.get("note") else "") + ".",
        "",
        "| phase | sent | answered | lost | p50 ms | p99 ms | memory / exit |",
        "|---|---|---|---|---|---|---|",
    ]
    if mem["rss_warmup_mb"] is not None:
        memtxt = (f"RSS {mem['rss_warmup_mb']:.0f} MB at {mem['warmup_end_s']:.0f} s -> "
                  f"{mem['rss_end_mb']:.0f} MB at the load's end ({mem['growth_pct']:+.2f} %), "
                  f"max {mem['rss_max_after_warmup_mb']:.0f}, {mem['rss_after_drain_mb']:.0f} "
                  "after the last answer")
    else:
        memtxt = "no RSS sample after the warm-up"
    lines.append(f"| soak {s['duration_s']:.0f} s (+{s['drain_s']:.1f} s drain) at "
                 f"{s['rate_fps']:.2f} frames/s | {s['sent']:,} "
                 f"| {_fmt_statuses(s['answered'])} | {s['lost']} "
                 f"| {s.get('latency_ms_p50', float('nan')):.1f} "
                 f"| {s.get('latency_ms_p99', float('nan')):.1f} | {memtxt} |")
    if sig:
        lines.append(f"| SIGTERM, {sig['in_flight']} of {sig['requested']} in flight (server: "
                     f"{sig['server_in_flight']}) | {sig['sent']} "
                     f"| {_fmt_statuses(sig['answered'])} "
                     f"| {sig['lost']} | | | exit code {sig['exit_code']} after "
                     f"{sig['exit_within_s']:.1f} s |")
    v = report["verdict"]
    lines += ["", f"Load sent at the rate asked ({s['offered_fps']:.2f} of {s['rate_fps']:.2f} "
              f"frames/s, no lane behind): {v['kept_up']}; "
              f"0 lost: {v['lost_zero']}; memory growth after warm-up < 5 %: "
              f"{v['growth_under_5_pct']}; SIGTERM answered all 200 and exited 0: "
              f"{v['sigterm_clean']}. Lanes behind schedule: {s['lanes_behind']}; server log "
              f"tracebacks: {report['server']['log_tracebacks']}."]
    return "\n".join(lines)
