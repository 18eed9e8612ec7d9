"""The NeuroNCAP model-server endpoints: ``GET /alive``, ``POST /reset``, ``POST /infer``.

NeuroNCAP's closed-loop runner drives one sequence at a time: ``/reset`` starts a new one (a
fresh sequence id in the API key's namespace; the previous one's state is dropped) and each
``/infer`` advances it (``sequence_start`` on the first frame after a reset, ``dt`` from the
frames' ``timestamp``). The router only translates NeuroNCAP's JSON to the engine's
:class:`~serving.engine.FrameRequest` through THE preprocessing (``build_inputs``): the same
batcher and sequence manager as ``/v1`` and ``/v2``.

Images are base64 of ``torch.save``'d (h, w, 3) RGB tensors (uint8, or float in [0, 1]).
A client payload never runs code: a blob must be torch's zip format with sane entry sizes, is
read with ``torch.load(..., weights_only=True)`` (no arbitrary unpickling), and must hold a
plain dense tensor of an image's shape and size; anything else is a 400. Nothing is
materialised before the tensor's storage is known to hold every element of its shape (a
zero-stride tensor of a few bytes would otherwise expand to gigabytes: 400) and its size
passes the image limits of every protocol (side, aspect ratio, decoded bytes per image and
per frame: 413; the server-wide decoded-bytes budget: 503). Only this adapter
needs torch, imported on the first ``/infer`` (a clear 501 if it is missing), so a server with
the ONNX backend alone still serves ``/v1`` and ``/v2``.

``canbus`` (16 values: position 0:3, quaternion 3:7, acceleration 7:10, rotation rate 10:13,
ego-frame velocity 13:16) gives the model's ego status: acceleration, rotation rate, velocity
and a steering angle from the bicycle model of the training data, ``atan(wheelbase * yaw_rate
/ v_x)`` (0 below 1 m/s, as for nuScenes: ``prismad.config.steering_from_yaw_rate``).
``lidar2ego`` is accepted and unused (the model works in the ego frame). Every trajectory
answered is in the ego frame of the frame: x forward, y left.
"""

from __future__ import annotations

import io
import threading
import time
import uuid
import zipfile
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field, FiniteFloat, ValidationError, field_validator

from prismad.config import CAMERA_NAMES, DET_CLASSES, EGO_STATUS_DIM, steering_from_yaw_rate
from serving import limits
from serving.deps import arrival, authenticate, get_service, log_field, read_body, request_id
from serving.errors import BadRequest, InvalidFrame, ServingError
from serving.frames import (DEFAULT_LIMITS, DecodeLimits, assemble_frame, build_inputs,
                            check_camera_names, check_image_shape, check_json, decode_base64,
                            describe_validation, image_pool)
from serving.schemas import Entry, FrameMeta, Matrix4

router = APIRouter(tags=["neuroncap"])

MAX_BLOB_BYTES = 64 * 2**20  # one camera's torch.save file
MAX_ZIP_ENTRIES = 64
CANBUS_LEN = 16


class TorchMissing(ServingError):
    status = 501


def _torch():
    try:
        import torch
    except ImportError:
        raise TorchMissing("the NeuroNCAP endpoints read torch.save'd image tensors and need "
                           "PyTorch on the server: pip install torch (the native /v1 and "
                           "KServe /v2 APIs work without it)") from None
    return torch


# -- schemas -------------------------------------------------------------------------------
Row = Annotated[list[Entry], Field(min_length=3, max_length=4)]
Matrix = Annotated[list[Row], Field(min_length=3, max_length=4)]


class NeuroncapCalibration(BaseModel):
    camera2image: dict[str, Matrix] = Field(description="camera name -> intrinsics of the "
                                            "image as sent (3x3; a 4x4 uses its top-left 3x3)")
    camera2ego: dict[str, Matrix4] = Field(description="camera name -> camera (x right, y "
                                           "down, z forward) to ego, 4x4")
    lidar2ego: Matrix4 | None = Field(None, description="accepted, unused")


class NeuroncapInput(BaseModel):
    model_config = ConfigDict(extra="ignore")

    images: dict[str, str] = Field(description="camera name -> base64 of a torch.save'd "
                                   "(h, w, 3) RGB tensor (uint8, or float in [0, 1])")
    ego2world: Matrix4 = Field(description="pose of this frame")
    canbus: Annotated[list[FiniteFloat], Field(min_length=CANBUS_LEN, max_length=18)] = Field(
        description="position 0:3, quaternion 3:7, acceleration 7:10, rotation rate 10:13, "
                    "ego-frame velocity 13:16 (extra values ignored); acceleration, rotation "
                    "rate and velocity within the ego-status ranges of /v1")
    timestamp: int = Field(ge=0, le=limits.TIMESTAMP_US_MAX,
                           description="integer microseconds (int64)")
    command: Literal[0, 1, 2] = Field(description="0 right, 1 left, 2 straight")
    calibration: NeuroncapCalibration

    @field_validator("canbus")
    @classmethod
    def _canbus(cls, v):
        for i in range(9):  # acceleration, rotation rate, velocity -> ego status 0..8
            bound = limits.EGO_STATUS_ABS_MAX[i]
            if abs(v[7 + i]) > bound:
                raise ValueError(f"[{7 + i}] ({limits.EGO_STATUS_NAMES[i]}): {v[7 + i]!r} is "
                                 f"outside the plausible range [-{bound:g}, {bound:g}]")
        for i, x in enumerate(v):
            if abs(x) > limits.CANBUS_ABS_MAX:
                raise ValueError(f"[{i}]: {x!r} is outside the plausible range "
                                 f"[-{limits.CANBUS_ABS_MAX:g}, {limits.CANBUS_ABS_MAX:g}]")
        return v


class NeuroncapAux(BaseModel):
    objects_in_bev: list[list[float]] = Field(description="N x [x, y, length, width, yaw], "
                                              "ego frame")
    object_classes: list[str]
    object_scores: list[float]
    object_ids: list[int] = Field(description="row of the top-A agents (not a track id)")
    future_trajs: list[list[list[list[float]]]] = Field(description="N x modes x T x [x, y]")


class NeuroncapOutput(BaseModel):
    trajectory: list[list[float]] = Field(description="6 x [x, y], 0.5 s apart, ego frame "
                                          "(x forward, y left)")
    aux_outputs: NeuroncapAux


# -- one client, one sequence -------------------------------------------------------------
class _Runs:
    """The current NeuroNCAP sequence per API key, on the app (``app.state.neuroncap``)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.current: dict[str, dict] = {}  # owner -> {"id": str, "fresh": bool}

    def reset(self, owner: str) -> tuple[str, str | None]:
        new = f"neuroncap-{uuid.uuid4().hex[:16]}"
        with self.lock:
            old = self.current.get(owner)
            self.current[owner] = {"id": new, "fresh": True}
        return new, None if old is None else old["id"]

    def get(self, owner: str) -> tuple[str, bool]:
        with self.lock:
            run = self.current.get(owner)
            if run is None:  # /infer before any /reset: a new run
                run = self.current[owner] = {"id": f"neuroncap-{uuid.uuid4().hex[:16]}",
                                             "fresh": True}
            return run["id"], run["fresh"]

    def advanced(self, owner: str, sequence_id: str) -> None:
        with self.lock:
            run = self.current.get(owner)
            if run is not None and run["id"] == sequence_id:
                run["fresh"] = False


def _runs(request: Request) -> _Runs:
    state = request.app.state
    runs = getattr(state, "neuroncap", None)
    if runs is None:
        runs = state.neuroncap = _Runs()
    return runs


# -- tensors -------------------------------------------------------------------------------
def load_image_tensor(blob: bytes, field: str,
                      limits_: DecodeLimits = DEFAULT_LIMITS) -> np.ndarray:
    """A torch.save'd (h, w, 3) image -> RGB uint8, or BadRequest; never unpickles objects."""
    t = read_image_tensor(blob, field, limits_)
    with limits_.reserve(conversion_bytes(t), field, frame_bytes=int(t.numel())):
        return tensor_to_image(t, field)


def conversion_bytes(t) -> int:
    """Peak bytes :func:`tensor_to_image` allocates for ``t``: a uint8 tensor is copied once
    or twice; a float one goes through a float32 cast, a finiteness mask, the scaled copy
    (rounded in place) and the uint8 result."""
    n = int(t.numel())
    return n * 2 if t.dtype == _torch().uint8 else n * (4 + 1 + 4 + 1)


def read_image_tensor(blob: bytes, field: str, limits_: DecodeLimits = DEFAULT_LIMITS):
    """A torch.save'd blob -> its (h, w, 3) tensor, checked, nothing materialised beyond the
    blob's own storage: refused unless its storage holds every element of its shape and its
    size passes the image limits."""
    if len(blob) > MAX_BLOB_BYTES:
        raise BadRequest(f"{field}: {len(blob)} bytes is over the limit of {MAX_BLOB_BYTES}")
    try:  # torch.save's format since PyTorch 1.6: a zip of stored (uncompressed) entries
        with zipfile.ZipFile(io.BytesIO(blob)) as z:
            infos = z.infolist()
    except (zipfile.BadZipFile, ValueError, OSError):
        raise BadRequest(f"{field}: not a torch.save file (expected its zip format)") from None
    if len(infos) > MAX_ZIP_ENTRIES or sum(i.file_size for i in infos) > len(blob) + 2**20:
        raise BadRequest(f"{field}: refused: a torch.save file does not expand like this one")
    torch = _torch()
    try:
        obj = torch.load(io.BytesIO(blob), map_location="cpu", weights_only=True)
    except Exception as exc:  # UnpicklingError for anything but tensors and plain containers
        reason = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
        raise BadRequest(f"{field}: refused: not a plain tensor saved with torch.save "
                         f"({reason})") from None
    if not isinstance(obj, torch.Tensor) or obj.layout != torch.strided or obj.is_quantized:
        raise BadRequest(f"{field}: expected a dense (h, w, 3) tensor, got "
                         f"{type(obj).__name__}")
    shape = list(obj.shape)
    if obj.ndim != 3 or shape[2] != 3 or shape[0] < 1 or shape[1] < 1:
        raise BadRequest(f"{field}: tensor of shape {shape}, expected (h, w, 3)")
    if obj.dtype not in (torch.uint8, torch.float16, torch.bfloat16, torch.float32,
                         torch.float64):
        raise BadRequest(f"{field}: dtype {str(obj.dtype).replace('torch.', '')}, expected "
                         "uint8 or float in [0, 1]")
    storage = obj.untyped_storage().nbytes()
    need = obj.numel() * obj.element_size()
    strides = obj.stride()
    span = obj.storage_offset() + sum((n - 1) * st for n, st in zip(shape, strides)) + 1
    if any(st < 1 for st in strides) or need > storage or span * obj.element_size() > storage:
        raise BadRequest(f"{field}: the tensor's storage ({storage} bytes) does not hold every "
                         f"element of its shape {shape} ({need} bytes, strides "
                         f"{list(strides)}); send a dense tensor")
    check_image_shape(shape[0], shape[1], obj.numel(), field, limits_)  # uint8 RGB out
    return obj.detach()


def tensor_to_image(t, field: str) -> np.ndarray:
    """A checked (h, w, 3) tensor -> RGB uint8 HxWx3."""
    torch = _torch()
    if t.dtype == torch.uint8:
        return t.contiguous().numpy().copy()
    if t.dtype in (torch.float16, torch.bfloat16, torch.float32, torch.float64):
        t = t.float()
        if not bool(torch.isfinite(t).all()) or float(t.min()) < 0.0 or float(t.max()) > 1.0:
            raise BadRequest(f"{field}: float pixels must be finite and in [0, 1]")
        return (t * 255.0).round_().to(torch.uint8).contiguous().numpy()
    raise BadRequest(f"{field}: dtype {str(t.dtype).replace('torch.', '')}, expected uint8 "
                     "or float in [0, 1]")


def ego_status_from_canbus(canbus) -> list[float]:
    """(10,) accel (3), rotation rate (3), velocity (3), steering (1) from NeuroNCAP's canbus."""
    c = [float(v) for v in canbus[:CANBUS_LEN]]
    accel, rate, vel = c[7:10], c[10:13], c[13:16]
    status = accel + rate + vel + [steering_from_yaw_rate(rate[2], vel[0])]
    assert len(status) == EGO_STATUS_DIM
    return status


def parse_input(body: bytes) -> NeuroncapInput:
    check_json(body)
    try:
        return NeuroncapInput.model_validate_json(body)
    except ValidationError as exc:
        if any(e["type"] == "json_invalid" for e in exc.errors()):
            raise BadRequest("body: not valid JSON") from None
        raise InvalidFrame(describe_validation(exc)) from None


def frame_meta(data: NeuroncapInput, sequence_id: str, start: bool) -> FrameMeta:
    """The frame's metadata in the /v1 schema (``_frame_job`` has checked the camera names)."""
    cal = data.calibration
    unpaired = sorted(set(cal.camera2image) ^ set(cal.camera2ego))
    if unpaired:
        raise InvalidFrame(f"calibration: camera {unpaired[0]} needs both camera2image and "
                           "camera2ego")
    calibration = {}
    for name, k in cal.camera2image.items():
        k = np.asarray(k, np.float64)
        if k.shape not in ((3, 3), (4, 4)):
            raise InvalidFrame(f"calibration.camera2image.{name}: expected 3x3 (or 4x4), got "
                               f"{'x'.join(map(str, k.shape))}")
        calibration[name] = {"intrinsics": k[:3, :3].tolist(), "camera2ego": cal.camera2ego[name]}
    try:
        return FrameMeta(command=data.command, sequence_id=sequence_id, sequence_start=start,
                         timestamp_us=data.timestamp, ego2world=data.ego2world,
                         ego_status=ego_status_from_canbus(data.canbus),
                         calibration=calibration)
    except ValidationError as exc:
        raise InvalidFrame(describe_validation(exc)) from None


# -- routes --------------------------------------------------------------------------------
def _frame_job(service, engine, parcel: list, owner: str, sequence_id: str, fresh: bool,
               request_id: str, t_arrival: float | None, hold):
    """(decode pool) a NeuroNCAP body -> the engine's request, in one job (the same one hop as
    a ``/v1`` frame): parse, camera names, deadline, metadata, then the six tensors read and
    converted in parallel on the image pool, then THE preprocessing (``build_inputs``).
    ``parcel`` holds the only reference to the body, dropped as soon as it is parsed (35 MB)."""
    data = parse_input(parcel.pop())
    check_camera_names(data.images, "images.")
    service.check_deadline(t_arrival, None)
    meta = frame_meta(data, sequence_id, fresh)
    t0 = time.perf_counter()
    limits_, pool = service.decode_limits, image_pool()
    fields = [f"images.{name}" for name in CAMERA_NAMES]
    tensors = list(pool.map(lambda name, field: read_image_tensor(
        decode_base64(data.images[name], field), field, limits_), CAMERA_NAMES, fields))
    data.images = {}  # the base64 text is no longer needed
    with limits_.reserve(sum(conversion_bytes(t) for t in tensors), "images",
                         frame_bytes=sum(int(t.numel()) for t in tensors)):
        images = list(pool.map(tensor_to_image, tensors, fields))
        del tensors
        inputs = build_inputs(engine.cfg, images, meta)
    service.metrics.decode_seconds.observe(time.perf_counter() - t0)
    return assemble_frame(engine.cfg, inputs, sequence_id=sequence_id, owner=owner,
                          sequence_start=fresh, timestamp_us=data.timestamp,
                          request_id=request_id, arrival=t_arrival, hold=hold)


@router.get("/alive", summary="NeuroNCAP: true once the model is loaded",
            responses={503: {"description": "model not ready"}})
async def alive(request: Request):
    service = get_service(request)
    if not service.ready:
        return JSONResponse({"detail": "the model is not ready yet" if service.error is None
                             else f"the model failed to load: {service.error}"},
                            status_code=503, headers={"Retry-After": "5"})
    return True


@router.post("/reset", summary="NeuroNCAP: start a new run (a fresh sequence)")
async def reset(request: Request, owner: str = Depends(authenticate)) -> bool:
    new, old = _runs(request).reset(owner)
    engine = get_service(request).engine
    if old is not None and engine is not None:
        engine.end_sequence(owner, old)
    log_field(request, "seq", new)
    return True


@router.post("/infer", response_model=NeuroncapOutput,
             summary="NeuroNCAP: plan one frame of the current run",
             responses={400: {"description": "malformed body or image tensor"},
                        408: {"description": "body not received in time"},
                        413: {"description": "body or image over the limit"},
                        422: {"description": "invalid field"},
                        501: {"description": "PyTorch is not installed"},
                        503: {"description": "overloaded or not ready"}},
             # the body is read by hand; serving/app.py puts the model's schema in components
             openapi_extra={"requestBody": {"required": True, "content": {"application/json": {
                 "schema": {"$ref": "#/components/schemas/NeuroncapInput"}}}}})
async def infer(request: Request, owner: str = Depends(authenticate)) -> NeuroncapOutput:
    service = get_service(request)
    engine = service.require_engine()
    _torch()  # fail before reading 35 MB when torch is absent
    with service.admit():
        # six raw 1600x900 tensors are ~35 MB of JSON: over the single-frame limit of /v1
        parcel = [await read_body(request, int(service.config.max_batch_body_mb * 2**20))]
        sequence_id, fresh = _runs(request).get(owner)
        log_field(request, "seq", sequence_id)
        hold = engine.hold_sequence(owner, sequence_id)
        req = await service.run_holding(hold, _frame_job, service, engine, parcel, owner,
                                        sequence_id, fresh, request_id(request),
                                        arrival(request), hold)
        result = await service.infer(req, request)
    runs = _runs(request)
    runs.advanced(owner, sequence_id)
    log_field(request, "batch", result.batch_size)
    o = result.outputs
    boxes = np.asarray(o["agent_boxes"], np.float64)
    bev = np.stack([boxes[:, 0], boxes[:, 1], boxes[:, 3], boxes[:, 4],
                    np.arctan2(boxes[:, 6], boxes[:, 7])], -1) if len(boxes) else boxes[:, :5]
    return NeuroncapOutput(
        trajectory=np.asarray(o["plan"], np.float64).tolist(),
        aux_outputs=NeuroncapAux(
            objects_in_bev=bev.tolist(),
            object_classes=[DET_CLASSES[int(c)] for c in o["agent_labels"]],
            object_scores=[float(s) for s in o["agent_scores"]],
            object_ids=list(range(len(boxes))),
            future_trajs=np.asarray(o["agent_motion"], np.float64).tolist()))
