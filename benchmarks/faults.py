"""``prismad bench faults``: poison inputs, memory bombs and bad connections against a loopback
server, one row per fault class: the status it got, whether the service was healthy after it
(``/readyz`` 200 and a normal frame answered 200 with the same trajectory as before any fault)
and the server's peak RSS while the fault ran (``VmHWM`` of the server process, reset before
each case through ``/proc/PID/clear_refs``; Linux).

The payload builders (:func:`png_bytes`, :func:`jpeg_bytes`, :func:`zero_stride_blob`,
:func:`gzip_zeros`, :func:`kserve_body`, ...) are shared with ``tests/test_serving_faults.py``.
Loopback only: the server is started on 127.0.0.1 by this module (``--serve MODEL``).
"""

from __future__ import annotations

import base64
import io
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BIG = 10 ** 400  # the 401-digit integer of the report


# -- payloads ---------------------------------------------------------------------------------
def png_bytes(width: int, height: int, fill: int = 0, bit_depth: int = 8) -> bytes:
    """An RGB PNG of one colour, compressed row by row (a 7000x7000 one is ~0.9 MB and never
    exists decoded on the client)."""
    sample = bit_depth // 8
    row = b"\x00" + bytes([fill]) * (width * 3 * sample)
    comp = zlib.compressobj(9)
    idat = b"".join(comp.compress(row) for _ in range(height)) + comp.flush()

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat)
            + chunk(b"IEND", b""))


def jpeg_bytes(width: int, height: int, fill: int = 128, progressive: bool = False) -> bytes:
    import cv2

    img = np.full((height, width, 3), fill, np.uint8)
    params = [cv2.IMWRITE_JPEG_QUALITY, 90] + ([cv2.IMWRITE_JPEG_PROGRESSIVE, 1]
                                              if progressive else [])
    ok, buf = cv2.imencode(".jpg", img, params)
    assert ok
    return buf.tobytes()


def torch_blob(tensor) -> bytes:
    import torch

    buf = io.BytesIO()
    torch.save(tensor, buf)
    return buf.getvalue()


def zero_stride_blob(height: int = 7000, width: int = 7000, dtype: str = "float32") -> bytes:
    """A torch.save'd (h, w, 3) tensor whose storage is one element (strides 0): a few hundred
    bytes that a careless loader expands to h*w*3 elements."""
    import torch

    return torch_blob(torch.zeros(1, dtype=getattr(torch, dtype)).expand(height, width, 3))


def gzip_zeros(nbytes: int, wbits: int = 31) -> bytes:
    """gzip (wbits 31) or zlib (15) of ``nbytes`` zeros, built 1 MiB at a time."""
    comp = zlib.compressobj(9, zlib.DEFLATED, wbits)
    block = bytes(1 << 20)
    parts = []
    left = nbytes
    while left > 0:
        parts.append(comp.compress(block[:min(left, len(block))]))
        left -= len(block)
    parts.append(comp.flush())
    return b"".join(parts)


def deep_json(depth: int, inner: bytes = b"0") -> bytes:
    return b"[" * depth + inner + b"]" * depth


def multipart(parts: dict[str, bytes], boundary: str = "prismad-faults-4f1c") -> tuple[bytes, dict]:
    out = []
    for name, data in parts.items():
        ctype = "application/json" if name.endswith("meta") else "application/octet-stream"
        fname = "" if name.endswith("meta") else f'; filename="{name}.img"'
        out.append(f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"{fname}\r\n'
                   f"Content-Type: {ctype}\r\n\r\n".encode() + data + b"\r\n")
    out.append(f"--{boundary}--\r\n".encode())
    return b"".join(out), {"content-type": f"multipart/form-data; boundary={boundary}"}


def frame_parts(images: dict[str, bytes], meta: dict | bytes) -> tuple[bytes, dict]:
    """A ``/v1/plan`` multipart body: ``meta`` (dict or raw JSON bytes) + one part per camera."""
    raw = meta if isinstance(meta, bytes) else json.dumps(meta).encode()
    return multipart({"meta": raw, **images})


_NP = {"UINT8": np.uint8, "FP32": np.float32, "FP64": np.float64, "INT64": np.int64,
       "UINT64": np.uint64, "BOOL": np.bool_}


def kserve_body(inputs: dict[str, tuple[np.ndarray, str]], parameters: dict | None = None,
                binary: bool = True) -> tuple[bytes, dict]:
    """An Open Inference Protocol request: tensors as binary data (or JSON ``data``)."""
    from serving.api_kserve import tensor_entry

    head, blobs = {"inputs": []}, []
    if parameters:
        head["parameters"] = parameters
    for name, (arr, datatype) in inputs.items():
        head["inputs"].append(tensor_entry(name, np.asarray(arr, _NP[datatype]), datatype, binary, blobs))
    text = json.dumps(head).encode()
    if not blobs:
        return text, {"content-type": "application/json"}
    return text + b"".join(blobs), {"content-type": "application/octet-stream",
                                    "inference-header-content-length": str(len(text))}


def model_rows(cfg, images: list[np.ndarray]) -> dict:
    """Model-ready inputs of one frame (default rig), for ``/v2``."""
    from prismad.camera import default_rig, native_hw
    from prismad.preprocess import adjust_intrinsics, preprocess_frame

    ks, ts = default_rig()
    ks = np.stack([adjust_intrinsics(k, native_hw(), im.shape[:2]) for k, im in zip(ks, images)])
    pix, ego2img = preprocess_frame(images, ks, ts, cfg.image_height, cfg.image_width)
    return {"images": (pix[None], "UINT8"), "ego2img": (ego2img[None], "FP32"),
            "command": (np.array([2]), "INT64")}


def neuroncap_body(images: list[np.ndarray], timestamp, canbus=None, blobs=None) -> bytes:
    """NeuroNCAP's /infer JSON (default rig calibration); ``blobs`` replaces the tensors."""
    import torch

    from prismad.config import CAMERA_NAMES
    from prismad.camera import default_rig

    ks, ts = default_rig()
    if blobs is None:
        blobs = [torch_blob(torch.from_numpy(np.ascontiguousarray(im))) for im in images]
    doc = {"images": {n: base64.b64encode(b).decode() for n, b in zip(CAMERA_NAMES, blobs)},
           "ego2world": np.eye(4).tolist(),
           "canbus": canbus or [0, 0, 0, 1, 0, 0, 0, 0, 0, 9.81, 0, 0, 0, 5.0, 0, 0],
           "timestamp": 0, "command": 2,
           "calibration": {"camera2image": {n: k.tolist() for n, k in zip(CAMERA_NAMES, ks)},
                           "camera2ego": {n: t.tolist() for n, t in zip(CAMERA_NAMES, ts)}}}
    text = json.dumps(doc)
    return text.replace('"timestamp": 0', f'"timestamp": {timestamp}').encode()


# -- process memory ---------------------------------------------------------------------------
def _status_kb(pid: int | str, key: str) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


class PeakRSS:
    """Peak resident memory of a process while a block runs (MiB): ``VmHWM`` after resetting
    it (``/proc/PID/clear_refs``), else the highest ``VmRSS`` sampled every 2 ms."""

    def __init__(self, pid: int | str = "self"):
        self.pid = pid
        self.before_mb = self.peak_mb = 0.0
        self._stop = threading.Event()
        self._sampler = None
        self._sampled = 0

    def __enter__(self):
        self.before_mb = (_status_kb(self.pid, "VmRSS") or 0) / 1024
        try:
            Path(f"/proc/{self.pid}/clear_refs").write_text("5")
            self.mode = "hwm"
        except OSError:
            self.mode = "sampled"
            self._sampler = threading.Thread(target=self._sample, daemon=True)
            self._sampler.start()
        return self

    def _sample(self):
        while not self._stop.is_set():
            self._sampled = max(self._sampled, _status_kb(self.pid, "VmRSS") or 0)
            time.sleep(0.002)

    def __exit__(self, *exc):
        if self.mode == "hwm":
            self.peak_mb = (_status_kb(self.pid, "VmHWM") or 0) / 1024
        else:
            self._stop.set()
            self._sampler.join()
            self.peak_mb = self._sampled / 1024
        return False

    @property
    def growth_mb(self) -> float:
        return max(0.0, self.peak_mb - self.before_mb)


# -- raw connections --------------------------------------------------------------------------
def open_socket(port: int, timeout: float = 5.0) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=timeout)
    s.settimeout(timeout)
    return s


def start_drip(socks: list, period_s: float, rounds: int | None = None) -> threading.Event:
    """A daemon thread that sends one header byte on each of ``socks`` every ``period_s``
    (a slowloris client), for ``rounds`` rounds or until the returned event is set."""
    stop = threading.Event()

    def drip():
        n = 0
        while not stop.is_set() and (rounds is None or n < rounds):
            for s in socks:
                try:
                    s.sendall(b"X")
                except OSError:
                    pass
            n += 1
            time.sleep(period_s)

    threading.Thread(target=drip, daemon=True).start()
    return stop


def closed_within(sock: socket.socket, seconds: float) -> tuple[bool, bytes]:
    """Whether the server closed ``sock`` within ``seconds`` (and what it sent before)."""
    sock.settimeout(0.2)
    got, t0 = b"", time.monotonic()
    while time.monotonic() - t0 < seconds:
        try:
            data = sock.recv(4096)
        except socket.timeout:
            continue
        except OSError:
            return True, got
        if not data:
            return True, got
        got += data
    return False, got


# -- the benchmark ----------------------------------------------------------------------------
SERVER_FLAGS = {"--header-timeout-s": "2", "--body-timeout-s": "3", "--keep-alive-timeout-s": "2",
                "--request-timeout-s": "20", "--max-sequences-per-key": "32",
                "--graceful-shutdown-s": "5", "--max-batch-body-mb": "64"}


class FaultServer:
    """``prismad serve`` on a free loopback port, its stderr kept in a file."""

    def __init__(self, model: str, backend: str = "auto", extra: dict | None = None,
                 log_path: Path | None = None, ready_s: float = 300):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        flags = dict(SERVER_FLAGS, **(extra or {}))
        cmd = [sys.executable, "-m", "prismad.cli", "serve", "--model", str(model),
               "--backend", backend, "--host", "127.0.0.1", "--port", str(self.port),
               "--log-level", "info"]
        for k, v in flags.items():
            cmd += [k, v]
        self.log_path = log_path or Path(os.devnull)
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, cwd=ROOT)
        self.pid = self.proc.pid
        self._wait(ready_s)

    def _wait(self, limit: float):
        from benchmarks.common import wait_until_ready

        if not wait_until_ready(self.proc, self.url, limit,
                                lambda: f"prismad serve exited with {self.proc.returncode}"):
            self.stop()
            raise RuntimeError("prismad serve was not ready in time")

    def stop(self, timeout: float = 60) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._log.close()
        return self.proc.returncode

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""


def smooth_images(seed: int, h: int, w: int) -> list[np.ndarray]:
    """Six smooth RGB images (cheap to encode, differ by seed)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    out = []
    for _ in range(6):
        a, b, c = (int(v) for v in rng.integers(0, 256, 3))
        img = np.stack([(a + xx) % 256, (b + 2 * yy) % 256, (c + xx + yy) % 256], -1)
        out.append(img.astype(np.uint8))
    return out


def encode_frame(images: list[np.ndarray], fmt: str = "png") -> dict[str, bytes]:
    import cv2

    from prismad.config import CAMERA_NAMES

    return {n: cv2.imencode("." + fmt, cv2.cvtColor(im, cv2.COLOR_RGB2BGR))[1].tobytes()
            for n, im in zip(CAMERA_NAMES, images)}


class _Ctx:
    """What every case needs: the server, a client, the model config, a normal frame."""

    def __init__(self, server: FaultServer, cfg):
        import httpx

        self.server, self.cfg = server, cfg
        self.http = httpx.Client(base_url=server.url, timeout=60, trust_env=False)
        self.images = smooth_images(1, cfg.image_height, cfg.image_width)
        self.frame = encode_frame(self.images)
        self.baseline = None

    def v1(self, images, meta, **kw):
        body, headers = frame_parts(images, meta)
        return self.http.post("/v1/plan", content=body, headers=headers, **kw)

    def v2(self, inputs, params=None, binary=True):
        body, headers = kserve_body(inputs, params, binary)
        return self.http.post("/v2/models/prismad/infer", content=body, headers=headers)

    def rows(self, seed: int = 2) -> dict:
        return model_rows(self.cfg, smooth_images(seed, self.cfg.image_height,
                                                  self.cfg.image_width))

    def normal(self):
        r = self.v1(self.frame, {"command": 2})
        return r.status_code, (r.json()["trajectory"] if r.status_code == 200 else None)

    def healthy(self) -> bool:
        try:
            if self.http.get("/readyz").status_code != 200:
                return False
            code, traj = self.normal()
            return code == 200 and np.allclose(traj, self.baseline, atol=1e-4)
        except Exception:  # noqa: BLE001 - an unreachable server is unhealthy
            return False

    def metric(self, name: str, **labels) -> float:
        want = name + ("{" + ",".join(f'{k}="{v}"' for k, v in labels.items()) + "}"
                       if labels else "")
        for line in self.http.get("/metrics").text.splitlines():
            if line.startswith(want + " "):
                return float(line.rsplit(" ", 1)[1])
        return 0.0


def _sequence_poison(ctx, send_start, send_poison, send_next) -> dict:
    start = send_start()
    poison = send_poison()
    nxt = send_next()
    return {"status": poison.status_code, "detail": poison.text[:160],
            "sequence_after": f"start {start.status_code}, next frame {nxt.status_code}"}


def _cases(ctx: _Ctx) -> dict:
    import torch

    h, w = ctx.cfg.image_height, ctx.cfg.image_width
    frame2 = encode_frame(smooth_images(3, h, w))
    ncap_imgs = smooth_images(4, h, w)

    def v1_ts():
        seq = {"command": 2, "sequence_id": "bench-ts-v1"}
        return _sequence_poison(
            ctx, lambda: ctx.v1(ctx.frame, dict(seq, timestamp_us=0, sequence_start=True)),
            lambda: ctx.v1(frame2, dict(seq, timestamp_us=BIG)),
            lambda: ctx.v1(frame2, dict(seq, timestamp_us=500_000, sequence_end=True)))

    def v2_ts(param: bool):
        def run():
            p = {"sequence_id": "bench-ts-v2" + ("p" if param else "i")}

            def bad():
                if param:
                    return ctx.v2(ctx.rows(), dict(p, timestamp_us=BIG))
                return ctx.v2(dict(ctx.rows(), timestamp_us=(np.array([2**64 - 1], np.uint64),
                                                             "UINT64")), p)

            return _sequence_poison(
                ctx, lambda: ctx.v2(ctx.rows(), dict(p, timestamp_us=0, sequence_start=True)),
                bad,
                lambda: ctx.v2(ctx.rows(3), dict(p, timestamp_us=500_000, sequence_end=True)))
        return run

    def ncap_ts():
        ctx.http.post("/reset")
        return _sequence_poison(
            ctx, lambda: ctx.http.post("/infer", content=neuroncap_body(ncap_imgs, 0)),
            lambda: ctx.http.post("/infer", content=neuroncap_body(ncap_imgs, BIG)),
            lambda: ctx.http.post("/infer", content=neuroncap_body(ncap_imgs, 500_000)))

    def one(fn):
        def run():
            r = fn()
            return {"status": r.status_code, "detail": r.text[:160]}
        return run

    json_headers = {"content-type": "application/json"}
    nested = deep_json(100_000)

    def zero_stride(concurrent: int):
        def run():
            bomb = zero_stride_blob(7000, 7000, "float32")
            body = neuroncap_body(None, 0, blobs=[bomb] * 6)
            ctx.http.post("/reset")
            good = neuroncap_body(ncap_imgs, 0)
            with ThreadPoolExecutor(concurrent + 1) as pool:
                bombs = [pool.submit(ctx.http.post, "/infer", content=body)
                         for _ in range(concurrent)]
                t0 = time.perf_counter()
                ok = ctx.http.post("/infer", content=good)
                normal_ms = (time.perf_counter() - t0) * 1e3
                codes = [b.result() for b in bombs]
            return {"status": _counts(r.status_code for r in codes),
                    "detail": codes[0].text[:160],
                    "normal_frame_meanwhile": f"{ok.status_code} in {normal_ms:.0f} ms"}
        return run

    def image_bomb(data: bytes):
        return one(lambda: ctx.v1(dict(ctx.frame, CAM_BACK=data), {"command": 2}))

    def gzip_bomb():
        bomb = gzip_zeros(1 << 30)
        r = ctx.http.post("/v2/models/prismad/infer", content=bomb,
                          headers={"content-type": "application/json",
                                   "content-encoding": "gzip"})
        return {"status": r.status_code, "detail": r.text[:160],
                "body_bytes": len(bomb)}

    def disconnects():
        before = ctx.metric("prismad_client_disconnects_total", route="/v1/plan")
        for _ in range(20):
            s = open_socket(ctx.server.port)
            s.sendall(b"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json"
                      b"\r\nContent-Length: 1000000\r\n\r\n" + b" " * 20000)
            time.sleep(0.02)
            s.close()
        t0 = time.time()
        while ctx.metric("prismad_client_disconnects_total", route="/v1/plan") < before + 20 \
                and time.time() - t0 < 10:
            time.sleep(0.1)
        got = ctx.metric("prismad_client_disconnects_total", route="/v1/plan") - before
        return {"status": f"499 x{int(got)} of 20",
                "detail": f"500s: {int(ctx.metric('prismad_requests_total', route='/v1/plan', status='500'))}"}

    def slowloris():
        socks = [open_socket(ctx.server.port) for _ in range(20)]
        for s in socks:
            s.sendall(b"POST /v1/plan HTTP/1.1\r\nHost: x\r\n")
        stop = start_drip(socks, 0.5)
        t0 = time.monotonic()
        results = [closed_within(s, 15) for s in socks]
        seconds = time.monotonic() - t0
        stop.set()
        for s in socks:
            s.close()
        closed = sum(c for c, _ in results)
        got408 = sum(g.startswith(b"HTTP/1.1 408") for _, g in results)
        return {"status": f"{closed}/20 closed ({got408} with 408)",
                "detail": f"all closed within {seconds:.1f} s"}

    def idle():
        s = open_socket(ctx.server.port)
        t0 = time.monotonic()
        closed, _ = closed_within(s, 15)
        s.close()
        return {"status": "closed" if closed else "open",
                "detail": f"after {time.monotonic() - t0:.1f} s"}

    def slow_body():
        s = open_socket(ctx.server.port)
        s.sendall(b"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                  b"Content-Length: 100000\r\n\r\n{")
        t0 = time.monotonic()
        closed, got = closed_within(s, 15)
        s.close()
        return {"status": int(got[9:12]) if got.startswith(b"HTTP/1.1") else "no answer",
                "detail": f"{'closed' if closed else 'open'} after {time.monotonic() - t0:.1f} s"}

    def admission():
        def send(_):
            t0 = time.perf_counter()
            r = ctx.v1(ctx.frame, {"command": 2})
            return r.status_code, time.perf_counter() - t0, r.headers.get("retry-after")

        with ThreadPoolExecutor(128) as pool:
            res = list(pool.map(send, range(128)))
        lat = sorted(t for _, t, _ in res)
        return {"status": _counts(c for c, _, _ in res),
                "detail": f"p50 {lat[len(lat) // 2] * 1e3:.0f} ms, p99 "
                          f"{lat[int(len(lat) * 0.99) - 1] * 1e3:.0f} ms; 503s carry "
                          f"Retry-After: {all(ra for c, _, ra in res if c == 503)}"}

    def seq_cap():
        cap = int(SERVER_FLAGS["--max-sequences-per-key"])
        ctx.http.post("/reset")  # ends the NeuroNCAP run of the earlier cases: no live sequence
        with ThreadPoolExecutor(2 * cap) as pool:
            res = list(pool.map(lambda i: ctx.v1(ctx.frame, {
                "command": 2, "sequence_id": f"bench-cap-{i}", "timestamp_us": 0}),
                range(2 * cap)))
        for i in range(2 * cap):
            ctx.http.delete(f"/v1/sequences/bench-cap-{i}")
        return {"status": _counts(r.status_code for r in res),
                "detail": f"max_sequences_per_key {cap}, {2 * cap} new sequences at once"}

    def log_forge():
        forged = "x\nrid=forged POST /v1/plan 200 1.0ms key=admin"
        r = ctx.v1(ctx.frame, {"command": 2, "sequence_id": forged, "timestamp_us": 0,
                               "sequence_end": True})
        time.sleep(0.3)
        lines = [ln for ln in ctx.server.log_text().splitlines() if ln.startswith("rid=forged")]
        return {"status": r.status_code, "detail": f"forged log lines: {len(lines)}"}

    return {
        "v1 timestamp_us 401 digits (live sequence)": v1_ts,
        "v2 parameters.timestamp_us 401 digits": v2_ts(True),
        "v2 timestamp_us input UINT64 max": v2_ts(False),
        "neuroncap timestamp 401 digits": ncap_ts,
        "v1 timeout_ms 401 digits": one(lambda: ctx.v1(ctx.frame, {"command": 2,
                                                                   "timeout_ms": BIG})),
        "v2 parameters.timeout 401 digits": one(lambda: ctx.v2(ctx.rows(), {"timeout": BIG})),
        "v1/plan/batch JSON 100000 deep": one(lambda: ctx.http.post(
            "/v1/plan/batch", content=b'{"frames": ' + nested + b"}", headers=json_headers)),
        "v2 JSON 100000 deep": one(lambda: ctx.http.post(
            "/v2/models/prismad/infer", content=b'{"inputs": ' + nested + b"}",
            headers=json_headers)),
        "v1 multipart meta 1000 deep": one(lambda: ctx.v1(
            ctx.frame, b'{"command": ' + deep_json(1000) + b"}")),
        "neuroncap JSON 100000 deep": one(lambda: ctx.http.post(
            "/infer", content=b'{"images": ' + nested + b"}", headers=json_headers)),
        "v2 JSON of 4.5M numbers": one(lambda: ctx.http.post(
            "/v2/models/prismad/infer", headers=json_headers,
            content=b'{"inputs": [{"name": "images", "datatype": "UINT8", "shape": [1], '
                    b'"data": [' + b"0," * 4_500_000 + b"0]}]}")),
        "v1 ego_status 3e38": one(lambda: ctx.v1(ctx.frame, {"command": 2,
                                                             "ego_status": [3e38] + [0] * 9})),
        "v2 ego_status FP32 3e38": one(lambda: ctx.v2(dict(
            ctx.rows(), ego_status=(np.array([[3e38] + [0.0] * 9]), "FP32")))),
        "neuroncap canbus velocity 3e38": one(lambda: ctx.http.post("/infer", content=(
            neuroncap_body(ncap_imgs, 0, canbus=[0, 0, 0, 1, 0, 0, 0, 0, 0, 9.81, 0, 0, 0,
                                                 3e38, 0, 0])))),
        "PNG 1x1,000,000 px": image_bomb(png_bytes(1, 1_000_000)),
        "JPEG 1x10000 px (10000 tall)": image_bomb(jpeg_bytes(1, 10_000)),
        "PNG 7000x7000 zeros": image_bomb(png_bytes(7000, 7000)),
        "neuroncap zero-stride 7000x7000 tensors": zero_stride(1),
        "neuroncap zero-stride x3 at once": zero_stride(3),
        "v2 gzip bomb (1 GiB of zeros)": gzip_bomb,
        "client gone mid-upload x20": disconnects,
        "slowloris x20": slowloris,
        "idle connection": idle,
        "slow body": slow_body,
        "128 concurrent frames (admission)": admission,
        "sequence cap, 2x cap at once": seq_cap,
        "newline in sequence_id (log)": log_forge,
    }


def _counts(codes) -> str:
    out: dict = {}
    for c in codes:
        out[c] = out.get(c, 0) + 1
    return ", ".join(f"{k} x{v}" for k, v in sorted(out.items(), key=lambda kv: str(kv[0])))


def _sigterm_case(model: str, backend: str, cfg, log) -> dict:
    """8 frames in flight, then SIGTERM: all answered, the process exits 0."""
    import httpx

    server = FaultServer(model, backend, {"--max-batch-size": "1"})
    frame = encode_frame(smooth_images(5, cfg.image_height, cfg.image_width))
    body, headers = frame_parts(frame, {"command": 2})
    with httpx.Client(base_url=server.url, timeout=60, trust_env=False) as http, \
            ThreadPoolExecutor(8) as pool:
        futs = [pool.submit(http.post, "/v1/plan", content=body, headers=headers)
                for _ in range(8)]
        time.sleep(0.3)
        t0 = time.monotonic()
        server.proc.send_signal(signal.SIGTERM)
        codes = []
        for f in futs:
            try:
                codes.append(f.result().status_code)
            except Exception as exc:  # noqa: BLE001 - a lost request is a result
                codes.append(type(exc).__name__)
        code = server.stop()
    return {"case": "SIGTERM with 8 frames in flight", "status": _counts(codes),
            "healthy_after": None, "peak_rss_mb": None, "rss_growth_mb": None,
            "seconds": round(time.monotonic() - t0, 2), "detail": f"exit code {code}"}


def run_faults(model: str, backend: str = "auto", cases: list[str] | None = None,
               log=print) -> dict:
    from benchmarks.common import machine_info
    from prismad.checkpoint import read_config

    path = Path(model)
    if backend == "onnx" or path.suffix == ".onnx":
        from export.ort_planner import verify_model_bytes

        onnx = path / "model.onnx" if path.is_dir() else path
        cfg = verify_model_bytes(onnx.read_bytes(), str(onnx))[1]
    else:
        cfg = read_config(path)
    log_path = Path(os.environ.get("TMPDIR", "/tmp")) / f"prismad-faults-{os.getpid()}.log"
    server = FaultServer(model, backend, log_path=log_path)
    log(f"server pid {server.pid} at {server.url}")
    rows = []
    try:
        ctx = _Ctx(server, cfg)
        code, ctx.baseline = ctx.normal()
        assert code == 200, "the normal frame failed before any fault"
        table = _cases(ctx)
        for name, fn in table.items():
            if cases and not any(c in name for c in cases):
                continue
            t0 = time.perf_counter()
            with PeakRSS(server.pid) as peak:
                try:
                    row = fn()
                except Exception as exc:  # noqa: BLE001 - a crashed case is a result
                    row = {"status": f"client error {type(exc).__name__}: {exc}"[:160]}
            row = {"case": name, "status": row.pop("status"), "healthy_after": ctx.healthy(),
                   "peak_rss_mb": round(peak.peak_mb, 1),
                   "rss_growth_mb": round(peak.growth_mb, 1),
                   "seconds": round(time.perf_counter() - t0, 2), **row}
            log(f"{name}: {row['status']} healthy={row['healthy_after']} "
                f"peak {row['peak_rss_mb']} MB (+{row['rss_growth_mb']})")
            rows.append(row)
        text = server.log_text()
        tracebacks = text.count("Traceback")
        restarts = ctx.metric("prismad_worker_restarts_total", instance="0")
        ctx.http.close()
    finally:
        exit_code = server.stop()
    if not cases or any("SIGTERM" in c for c in cases):
        rows.append(_sigterm_case(model, backend, cfg, log))
        log(f"{rows[-1]['case']}: {rows[-1]['status']} {rows[-1]['detail']}")
    return {"benchmark": "faults", "model": str(model), "backend": backend,
            "config": cfg.name, "server_flags": SERVER_FLAGS, "machine": machine_info(1),
            "server_log_tracebacks": tracebacks, "worker_restarts": restarts,
            "server_exit_code": exit_code, "rows": rows}


def faults_markdown(report: dict) -> str:
    lines = [f"Fault classes against `prismad serve` ({report['config']}, {report['backend']}), "
             f"loopback, {report['machine']['date_utc']}; server flags "
             + " ".join(f"`{k} {v}`" for k, v in report["server_flags"].items()) + ".", "",
             "| case | status | healthy after | peak RSS MB (growth) |", "|---|---|---|---|"]
    for r in report["rows"]:
        rss = "-" if r["peak_rss_mb"] is None else f"{r['peak_rss_mb']:.0f} (+{r['rss_growth_mb']:.0f})"
        healthy = "-" if r["healthy_after"] is None else ("yes" if r["healthy_after"] else "NO")
        lines.append(f"| {r['case']} | {r['status']} | {healthy} | {rss} |")
    lines += ["", f"Tracebacks in the server log: {report['server_log_tracebacks']}; workers "
              f"restarted: {int(report['worker_restarts'])}; the server's exit code after "
              f"SIGTERM: {report['server_exit_code']}."]
    return "\n".join(lines)
