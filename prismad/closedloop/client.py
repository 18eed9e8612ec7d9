"""A client of NeuroNCAP's model-server API (``GET /alive``, ``POST /reset``, ``POST /infer``).

The same client drives a server started by ``prismad closed-loop --checkpoint`` and any server
given with ``--url`` (ours, or another planner wrapped for NeuroNCAP). The request is
NeuroNCAP's JSON:

- ``images``: camera name -> base64 of a ``torch.save``d (h, w, 3) uint8 tensor
- ``ego2world`` 4x4; ``canbus`` 16 values (position 0:3, rotation quaternion w, x, y, z 3:7,
  acceleration 7:10, rotation rate 10:13, ego-frame velocity 13:16); ``timestamp`` (us);
  ``command`` (0 right, 1 left, 2 straight)
- ``calibration``: ``camera2image`` {camera: 3x3}, ``camera2ego`` {camera: 4x4}, ``lidar2ego`` 4x4

and the answer ``{"trajectory": N x 2 (x forward, y left, ego frame), "aux_outputs": {...}}``.
"""

from __future__ import annotations

import base64
import io
import math
import time

import numpy as np

# nuScenes' LIDAR_TOP mounting (x right, y forward in its own frame): sent for completeness,
# planners that work in the lidar frame need it.
LIDAR2EGO = np.array([[0.0, 1.0, 0.0, 0.943713], [-1.0, 0.0, 0.0, 0.0],
                      [0.0, 0.0, 1.0, 1.84023], [0.0, 0.0, 0.0, 1.0]])


class ServerError(RuntimeError):
    """The planner server failed or answered something that is not a trajectory."""


def encode_image(image: np.ndarray) -> str:
    """base64 of ``torch.save(tensor)`` for one (h, w, 3) uint8 image (NeuroNCAP's encoding)."""
    import torch

    img = np.ascontiguousarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"expected an (h, w, 3) uint8 image, got {img.dtype} {list(img.shape)}")
    buf = io.BytesIO()
    torch.save(torch.from_numpy(img), buf)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def canbus_vector(x: float, y: float, yaw: float, speed: float, accel: float,
                  yaw_rate: float) -> list[float]:
    """The 16 CAN bus values of a planar ego state (z 0, no pitch/roll, no side slip).

    Acceleration: longitudinal ``accel`` and centripetal ``speed * yaw_rate`` (positive left),
    vertical 0 (the convention of the training data's ego status).
    """
    q = [math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)]
    return [float(x), float(y), 0.0, *q, float(accel), float(speed * yaw_rate), 0.0,
            0.0, 0.0, float(yaw_rate), float(speed), 0.0, 0.0]


def infer_payload(images: dict[str, np.ndarray], ego2world: np.ndarray, canbus, timestamp_us: int,
                  command: int, camera2image: dict[str, np.ndarray],
                  camera2ego: dict[str, np.ndarray], lidar2ego: np.ndarray = LIDAR2EGO) -> dict:
    if int(command) not in (0, 1, 2):
        raise ValueError(f"command must be 0 (right), 1 (left) or 2 (straight), got {command}")
    if len(canbus) != 16:
        raise ValueError(f"canbus needs 16 values, got {len(canbus)}")
    return {
        "images": {name: encode_image(img) for name, img in images.items()},
        "ego2world": np.asarray(ego2world, np.float64).reshape(4, 4).tolist(),
        "canbus": [float(v) for v in canbus],
        "timestamp": int(timestamp_us),
        "command": int(command),
        "calibration": {
            "camera2image": {n: np.asarray(m, np.float64).reshape(3, 3).tolist() for n, m in camera2image.items()},
            "camera2ego": {n: np.asarray(m, np.float64).reshape(4, 4).tolist() for n, m in camera2ego.items()},
            "lidar2ego": np.asarray(lidar2ego, np.float64).reshape(4, 4).tolist(),
        },
    }


class NeuroNCAPClient:
    """HTTP client of one NeuroNCAP model server (one sequence at a time, as NeuroNCAP runs)."""

    def __init__(self, url: str, timeout_s: float = 120.0, headers: dict | None = None):
        import httpx

        if not url.startswith(("http://", "https://")):
            raise ValueError(f"--url must start with http:// or https://, got {url!r}")
        self.url = url.rstrip("/")
        self._http = httpx.Client(base_url=self.url, timeout=timeout_s, headers=headers or {})
        self.requests = 0
        self.seconds = 0.0

    def close(self) -> None:
        self._http.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _call(self, method: str, path: str, **kw):
        import httpx

        try:
            r = self._http.request(method, path, **kw)
        except httpx.HTTPError as exc:
            raise ServerError(f"{method} {self.url}{path} failed: {exc}") from None
        if r.status_code >= 400:
            body = r.text[:300].replace("\n", " ")
            raise ServerError(f"{method} {self.url}{path}: HTTP {r.status_code}: {body}")
        try:
            return r.json()
        except ValueError:
            raise ServerError(f"{method} {self.url}{path}: the answer is not JSON") from None

    def alive(self) -> bool:
        try:
            return bool(self._call("GET", "/alive"))
        except ServerError:
            return False

    def wait_alive(self, timeout_s: float = 60.0, poll_s: float = 0.25) -> None:
        t0 = time.monotonic()
        while not self.alive():
            if time.monotonic() - t0 > timeout_s:
                raise ServerError(f"{self.url}: GET /alive did not answer true within {timeout_s:g} s")
            time.sleep(poll_s)

    def reset(self) -> None:
        """Start a new sequence (the planner drops its temporal state)."""
        self._call("POST", "/reset")

    def infer(self, payload: dict) -> tuple[np.ndarray, dict]:
        """POST /infer with a payload of :func:`infer_payload`: (trajectory (N, 2), aux_outputs)."""
        t0 = time.perf_counter()
        body = self._call("POST", "/infer", json=payload)
        self.seconds += time.perf_counter() - t0
        self.requests += 1
        if not isinstance(body, dict) or "trajectory" not in body:
            raise ServerError(f"{self.url}/infer: the answer has no 'trajectory'")
        traj = np.asarray(body["trajectory"], np.float64)
        if traj.ndim != 2 or traj.shape[1] < 2 or len(traj) < 1 or not np.isfinite(traj).all():
            raise ServerError(f"{self.url}/infer: trajectory must be N x 2 finite numbers, got "
                              f"shape {list(traj.shape)}")
        return traj[:, :2], body.get("aux_outputs") or {}


__all__ = ["NeuroNCAPClient", "ServerError", "encode_image", "canbus_vector", "infer_payload", "LIDAR2EGO"]
