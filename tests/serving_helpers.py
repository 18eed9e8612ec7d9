"""Helpers of the serving tests: camera images, encoded frames, a loopback uvicorn server."""

from __future__ import annotations

import base64
import json

import cv2
import numpy as np

from prismad.config import CAMERA_NAMES
from prismad.camera import default_rig, native_hw
from prismad.preprocess import adjust_intrinsics, preprocess_frame


def camera_images(seed: int, h: int = 32, w: int = 64) -> list[np.ndarray]:
    """Six smooth RGB images (compress well, differ by seed)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    out = []
    for _ in CAMERA_NAMES:
        a, b, c = rng.uniform(0, 255, 3)
        img = np.stack([(a + 3 * xx) % 256, (b + 5 * yy) % 256, (c + xx + yy) % 256], -1)
        img = img + rng.normal(0, 4, img.shape)
        out.append(np.clip(img, 0, 255).astype(np.uint8))
    return out


def encode(img: np.ndarray, fmt: str = "png") -> bytes:
    ok, buf = cv2.imencode("." + fmt, cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


def encoded_frame(seed: int, fmt: str = "png", h: int = 32, w: int = 64) -> dict[str, bytes]:
    return {n: encode(im, fmt) for n, im in zip(CAMERA_NAMES, camera_images(seed, h, w))}


def multipart_files(images: dict[str, bytes], meta: dict, prefix: str = "") -> list:
    files = [(f"{prefix}meta", (None, json.dumps(meta), "application/json"))]
    files += [(f"{prefix}{n}", (f"{n}.img", data, "image/png")) for n, data in images.items()]
    return files


def json_frame(images: dict[str, bytes], meta: dict) -> dict:
    return dict(meta, images={n: base64.b64encode(d).decode() for n, d in images.items()})


def reference_inputs(cfg, images: dict[str, bytes], command: int = 2, top_k: int | None = None,
                     ego_status=None, ego2world=None, expert_mask=None) -> dict:
    """What a client expects the server to feed the model: decode + THE preprocessing with the
    default rig, written without the serving code."""
    decoded = [cv2.cvtColor(cv2.imdecode(np.frombuffer(images[n], np.uint8), cv2.IMREAD_COLOR),
                            cv2.COLOR_BGR2RGB) for n in CAMERA_NAMES]
    ks, ts = default_rig()
    ks = np.stack([adjust_intrinsics(k, native_hw(), im.shape[:2]) for k, im in zip(ks, decoded)])
    pix, ego2img = preprocess_frame(decoded, ks, ts, cfg.image_height, cfg.image_width)
    return {
        "images": pix, "ego2img": ego2img, "command": np.int64(command),
        "ego_status": np.asarray(ego_status if ego_status is not None else np.zeros(10), np.float32),
        "ego2world": np.asarray(ego2world if ego2world is not None else np.eye(4), np.float32),
        "top_k": np.int64(cfg.default_top_k if top_k is None else top_k),
        "expert_mask": np.ones(3, bool) if expert_mask is None else np.asarray(expert_mask, bool),
    }


def plan_direct(planner, rows: list[dict], timestamps=None, fresh_each=False):
    """The planner run frame by frame (a sequence with its state threaded, or stateless)."""
    outs, state, prev = [], None, None
    for i, row in enumerate(rows):
        inputs = {k: np.asarray(v)[None] for k, v in row.items()}
        ts = None if timestamps is None else timestamps[i]
        dt = 0.0 if (prev is None or fresh_each) else (ts - prev) / 1e6
        inputs["dt"] = np.array([dt], np.float32)
        st = planner.initial_state(1) if (state is None or fresh_each) else state
        out, state = planner.plan(inputs, st)
        outs.append(out)
        prev = ts
    return outs


def live_server(app):
    """A real uvicorn server on a free loopback port, in a thread."""
    from serving.loopback import loopback_server

    return loopback_server(app, start_timeout_s=30.0)
