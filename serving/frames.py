"""From client bytes to the engine's :class:`~serving.engine.FrameRequest`.

Decoding (JPEG/PNG, reduced-size JPEG decoding), multipart parsing and the translation of a
frame's metadata to model inputs through THE preprocessing function
(:func:`prismad.data.preprocess.preprocess_frame`). Everything here is blocking CPU work: the
HTTP layer runs it in the decode pool, never on the event loop. Adapters that already hold
decoded pixels (NeuroNCAP) call :func:`build_inputs` directly.
"""

from __future__ import annotations

import base64
import binascii
import json
import struct

import cv2
import numpy as np
from pydantic import ValidationError

from prismad.config import CAMERA_NAMES, EXPERT_NAMES, ModelConfig
from prismad.data.cameras import default_rig, native_hw
from prismad.data.preprocess import adjust_intrinsics, preprocess_frame
from serving.errors import BadRequest, InvalidFrame
from serving.schemas import FrameMeta, JsonFrame

MAX_PIXELS = 50_000_000  # per camera image; larger headers are refused before decoding
_REDUCED = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8}


# -- image decoding ----------------------------------------------------------------------
def image_size(data: bytes) -> tuple[str, int, int]:
    """``(format, height, width)`` from the header of a JPEG or PNG, without decoding."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24:
        w, h = struct.unpack(">II", data[16:24])
        return "png", h, w
    if data[:2] == b"\xff\xd8":
        i = 2
        while i + 9 < len(data):
            if data[i] != 0xFF:
                i += 1
                continue
            marker = data[i + 1]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7 or marker == 0xFF:
                i += 1 if marker == 0xFF else 2
                continue
            length = struct.unpack(">H", data[i + 2:i + 4])[0]
            # SOF0..SOF15 carry the size (C4 DHT, C8 JPG, CC DAC are not frames)
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                h, w = struct.unpack(">HH", data[i + 5:i + 9])
                return "jpeg", h, w
            i += 2 + length
        return "jpeg", 0, 0
    return "", 0, 0


def decode_image(data: bytes, field: str, target_width: int | None = None,
                 fast: bool = True) -> tuple[np.ndarray, tuple[int, int], int]:
    """RGB uint8 HxWx3, the *sent* image's (H, W) and the decoding reduction (1, 2, 4, 8).

    With ``fast``, a JPEG at least 2x/4x/8x wider than ``target_width`` is decoded at that
    reduction by libjpeg (DCT scaling): the image still gets downscaled afterwards, so the
    result is close to a full decode at a fraction of the cost.
    """
    if not data:
        raise BadRequest(f"{field}: empty image")
    fmt, h, w = image_size(data)
    if not fmt:
        raise BadRequest(f"{field}: not a JPEG or PNG image")
    if h * w > MAX_PIXELS:
        raise BadRequest(f"{field}: image of {w}x{h} pixels is over the limit of {MAX_PIXELS}")
    flag, reduction = cv2.IMREAD_COLOR, 1
    if fast and fmt == "jpeg" and target_width and w:
        for r in (8, 4, 2):
            if w // r >= target_width:
                flag, reduction = _REDUCED[r], r
                break
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
    if img is None or img.ndim != 3 or img.shape[2] != 3:
        raise BadRequest(f"{field}: could not decode the image")
    if flag == cv2.IMREAD_COLOR:
        h, w = img.shape[:2]
    elif not (h and w):
        raise BadRequest(f"{field}: JPEG without a frame header")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB), (h, w), reduction


def decode_base64(text: str, field: str) -> bytes:
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        raise BadRequest(f"{field}: not valid base64") from None


# -- frame metadata -> model inputs ----------------------------------------------------
_RIG_K, _RIG_T = default_rig()


def _rigid(m: np.ndarray, field: str) -> np.ndarray:
    if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
        raise InvalidFrame(f"{field}: the last row must be [0, 0, 0, 1]")
    if abs(np.linalg.det(m[:3, :3])) < 1e-9:
        raise InvalidFrame(f"{field}: the rotation is singular")
    return m


def camera_matrices(meta: FrameMeta, sent_hw: list[tuple[int, int]]):
    """Intrinsics (for the images as sent) and camera2ego per camera.

    Without calibration a camera uses the model's rig: its 1600x900 intrinsics are taken to
    the sent size by the same resize/top-crop the preprocessing applies, so a native frame and
    a frame already at the model's input size both get the right geometry.
    """
    calib = meta.calibration or {}
    ks, ts = [], []
    for i, name in enumerate(CAMERA_NAMES):
        if name in calib:
            k = np.asarray(calib[name].intrinsics, np.float64)
            if abs(np.linalg.det(k)) < 1e-9:
                raise InvalidFrame(f"calibration.{name}.intrinsics: singular matrix")
            ks.append(k)
            ts.append(_rigid(np.asarray(calib[name].camera2ego, np.float64),
                             f"calibration.{name}.camera2ego"))
        else:
            ks.append(adjust_intrinsics(_RIG_K[i], native_hw(), sent_hw[i]))
            ts.append(_RIG_T[i])
    return np.stack(ks), np.stack(ts)


def build_inputs(cfg: ModelConfig, images: list[np.ndarray], meta: FrameMeta,
                 sent_hw: list[tuple[int, int]] | None = None,
                 reductions: list[int] | None = None) -> dict[str, np.ndarray]:
    """DESIGN §4 inputs of one frame (no batch dimension) from decoded RGB images.

    ``images`` in CAMERA_NAMES order. With reduced JPEG decoding, ``sent_hw`` are the sizes
    the calibration refers to and ``reductions`` the factors the pixels were decoded at.
    """
    if len(images) != cfg.num_cameras:
        raise InvalidFrame(f"images: expected {cfg.num_cameras} cameras, got {len(images)}")
    sent_hw = sent_hw or [tuple(int(s) for s in np.asarray(im).shape[:2]) for im in images]
    ks, ts = camera_matrices(meta, sent_hw)
    for i, r in enumerate(reductions or []):
        if r != 1:  # libjpeg's DCT scaling is exactly 1/r (the last block row may be partial)
            ks[i, :2] /= r
    try:
        pix, ego2img = preprocess_frame(images, ks, ts, cfg.image_height, cfg.image_width)
    except ValueError as exc:
        raise InvalidFrame(f"images: {exc}") from None
    ego2world = (np.eye(4) if meta.ego2world is None
                 else _rigid(np.asarray(meta.ego2world, np.float64), "ego2world"))
    mask = np.ones(3, np.bool_)
    if meta.experts is not None:
        mask = np.array([name in meta.experts for name in EXPERT_NAMES])
    return {
        "images": pix,
        "ego2img": ego2img,
        "command": np.int64(meta.command),
        "ego_status": np.asarray(meta.ego_status if meta.ego_status is not None else [0.0] * 10,
                                 np.float32),
        "ego2world": ego2world.astype(np.float32),
        "top_k": np.int64(meta.top_k if meta.top_k is not None else cfg.default_top_k),
        "expert_mask": mask,
    }


def decode_frame(cfg: ModelConfig, parts: dict[str, bytes], meta: FrameMeta, prefix: str = "",
                 fast: bool = True) -> dict[str, np.ndarray]:
    """Encoded camera images (name -> bytes) + metadata -> model inputs."""
    check_camera_names(parts, prefix)
    decoded, sent, reductions = [], [], []
    for name in CAMERA_NAMES:
        img, hw, r = decode_image(parts[name], f"{prefix}{name}", cfg.image_width, fast)
        decoded.append(img)
        sent.append(hw)
        reductions.append(r)
    return build_inputs(cfg, decoded, meta, sent, reductions)


def check_camera_names(names, prefix: str = "") -> None:
    names = set(names)
    unknown = sorted(names - set(CAMERA_NAMES))
    missing = [n for n in CAMERA_NAMES if n not in names]
    if unknown:
        raise InvalidFrame(f"{prefix}{unknown[0]}: unknown camera; expected "
                           f"{', '.join(CAMERA_NAMES)}")
    if missing:
        raise InvalidFrame(f"{prefix}{missing[0]}: missing camera image "
                           f"({len(names)} of {len(CAMERA_NAMES)} cameras sent)")


# -- request bodies ----------------------------------------------------------------------
def describe_validation(exc: ValidationError, prefix: str = "") -> str:
    """pydantic errors as ``field.path: message; ...`` (at most three)."""
    msgs = []
    for err in exc.errors()[:3]:
        loc = ".".join(str(p) for p in err["loc"] if p not in ("function-after",))
        msgs.append(f"{prefix}{loc}: {err['msg']}" if loc else f"{prefix.rstrip('.')}: {err['msg']}")
    return "; ".join(msgs)


def parse_meta(data, prefix: str = "meta.") -> FrameMeta:
    try:
        if isinstance(data, (bytes, str)):
            return FrameMeta.model_validate_json(data)
        return FrameMeta.model_validate(data)
    except ValidationError as exc:
        if any(e["type"] == "json_invalid" for e in exc.errors()):
            raise BadRequest(f"{prefix.rstrip('.')}: not valid JSON") from None
        raise InvalidFrame(describe_validation(exc, prefix)) from None


def parse_json_frame(data, prefix: str = "") -> tuple[dict[str, bytes], FrameMeta]:
    """A JSON frame (meta fields + ``images``: camera -> base64) -> (bytes per camera, meta)."""
    try:
        frame = (JsonFrame.model_validate_json(data) if isinstance(data, (bytes, str))
                 else JsonFrame.model_validate(data))
    except ValidationError as exc:
        if any(e["type"] == "json_invalid" for e in exc.errors()):
            raise BadRequest("body: not valid JSON") from None
        raise InvalidFrame(describe_validation(exc, prefix)) from None
    check_camera_names(frame.images, f"{prefix}images.")
    parts = {name: decode_base64(text, f"{prefix}images.{name}")
             for name, text in frame.images.items()}
    return parts, FrameMeta.model_validate(frame.model_dump(exclude={"images"}))


def parse_multipart(body: bytes, content_type: str) -> dict[str, bytes]:
    """``multipart/form-data`` -> part name -> bytes (duplicate names refused)."""
    from python_multipart.multipart import MultipartParser, parse_options_header

    _, params = parse_options_header(content_type)
    boundary = params.get(b"boundary")
    if not boundary:
        raise BadRequest("body: multipart/form-data without a boundary")
    parts: dict[str, bytes] = {}
    cur = {"headers": {}, "field": b"", "value": b"", "data": []}

    def on_part_begin():
        cur.update(headers={}, data=[])

    def on_header_field(data, start, end):
        cur["field"] += data[start:end]

    def on_header_value(data, start, end):
        cur["value"] += data[start:end]

    def on_header_end():
        cur["headers"][cur["field"].decode("latin-1").lower()] = cur["value"]
        cur["field"], cur["value"] = b"", b""

    def on_part_data(data, start, end):
        cur["data"].append(bytes(data[start:end]))

    def on_part_end():
        _, disp = parse_options_header(cur["headers"].get("content-disposition", b""))
        name = disp.get(b"name")
        if name is None:
            raise BadRequest("body: a multipart part without a name")
        name = name.decode("utf-8", "replace")
        if name in parts:
            raise BadRequest(f"{name}: part sent twice")
        parts[name] = b"".join(cur["data"])

    parser = MultipartParser(boundary, {
        "on_part_begin": on_part_begin, "on_header_field": on_header_field,
        "on_header_value": on_header_value, "on_header_end": on_header_end,
        "on_part_data": on_part_data, "on_part_end": on_part_end})
    try:
        parser.write(body)
        parser.finalize()
    except BadRequest:
        raise
    except Exception as exc:
        raise BadRequest(f"body: malformed multipart data ({exc})") from None
    return parts


def split_multipart_frame(parts: dict[str, bytes], prefix: str = "") -> tuple[dict, FrameMeta]:
    if "meta" not in parts:
        raise BadRequest(f"{prefix}meta: missing part (the frame's JSON metadata)")
    meta = parse_meta(parts["meta"], f"{prefix}meta.")
    images = {k: v for k, v in parts.items() if k != "meta"}
    check_camera_names(images, prefix)
    return images, meta


def group_batch_parts(parts: dict[str, bytes]) -> list[dict[str, bytes]]:
    """Batch multipart: parts named ``<index>.meta`` and ``<index>.<CAMERA>``."""
    frames: dict[int, dict[str, bytes]] = {}
    for name, data in parts.items():
        idx, dot, rest = name.partition(".")
        if not dot or not idx.isdigit():
            raise BadRequest(f"{name}: batch parts are named <index>.meta and <index>.<CAMERA>")
        frames.setdefault(int(idx), {})[rest] = data
    if sorted(frames) != list(range(len(frames))):
        raise BadRequest("body: batch frame indices must be 0, 1, ..., N-1")
    return [frames[i] for i in range(len(frames))]


def loads_json(body: bytes):
    try:
        return json.loads(body)
    except (ValueError, UnicodeDecodeError):
        raise BadRequest("body: not valid JSON") from None
