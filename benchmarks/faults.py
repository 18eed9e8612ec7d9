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
    head, blobs = {"inputs": []}, []
    if parameters:
        head["parameters"] = parameters
    for name, (arr, datatype) in inputs.items():
        arr = np.ascontiguousarray(np.asarray(arr, _NP[datatype]))
        entry = {"name": name, "datatype": datatype, "shape": list(arr.shape)}
        if binary:
            raw = arr.tobytes()
            entry["parameters"] = {"binary_data_size": len(raw)}
            blobs.append(raw)
        else:
            entry["data"] = arr.reshape(-1).tolist()
        head["inputs"].append(entry)
    text = json.dumps(head).encode()
    if not blobs:
        return text, {"content-type": "application/json"}
    return text + b"".join(blobs), {"content-type": "application/octet-stream",
                                    "inference-header-content-length": str(len(text))}


def model_rows(cfg, images: list[np.ndarray]) -> dict:
    """Model-ready inputs of one frame (default rig), for ``/v2``."""
    from prismad.data.cameras import default_rig, native_hw
    from prismad.data.preprocess import adjust_intrinsics, preprocess_frame

    ks, ts = default_rig()
    ks = np.stack([adjust_intrinsics(k, native_hw(), im.shape[:2]) for k, im in zip(ks, images)])
    pix, ego2img = preprocess_frame(images, ks, ts, cfg.image_height, cfg.image_width)
    return {"images": (pix[None], "UINT8"), "ego2img": (ego2img[None], "FP32"),
            "command": (np.array([2]), "INT64")}


def neuroncap_body(images: list[np.ndarray], timestamp, canbus=None, blobs=None) -> bytes:
    """NeuroNCAP's /infer JSON (default rig calibration); ``blobs`` replaces the tensors."""
    import torch

    from prismad.config import CAMERA_NAMES
    from prismad.data.cameras import default_rig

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
        import httpx

        t0 = time.monotonic()
        while time.monotonic() - t0 < limit:
            if self.proc.poll() is not None:
                raise RuntimeError(f"prismad serve exited with {self.proc.returncode}")
            try:
                if httpx.get(self.url + "/readyz", timeout=2, trust_env=False).status_code == 200:
                    return
            except Exception:  # noqa: BLE001 - not listening yet
                pass
            time.sleep(0.3)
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
