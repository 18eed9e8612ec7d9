"""KServe v2 / Open Inference Protocol REST under ``/v2`` (what ``tritonclient.http`` speaks).

The router only translates: an inference request (JSON tensors, or the binary tensor data
extension) -> one :class:`~serving.engine.FrameRequest` per batch row -> the engine (the same
batcher and sequence state as ``/v1``) -> output tensors. Errors are ``{"error": "..."}``.

Choices where the protocol is silent (documented in the model config too):

- Model ``prismad``, version ``1``. Inputs are the model-ready tensors of docs/ARCHITECTURE.md §4 (images
  already at the model's input size, ``ego2img`` after the resize/crop). Required: ``images``
  UINT8 [B, 6, H, W, 3], ``ego2img`` FP32 [B, 6, 4, 4], ``command`` INT64 [B]. Optional, with
  these defaults: ``ego_status`` zeros, ``ego2world`` identity, ``top_k`` the model's default,
  ``expert_mask`` all true. ``dt`` and the state tensors are the server's: ``dt`` comes from
  the timestamps of a sequence's frames (input ``timestamp_us`` INT64 [B], or the request
  parameter ``timestamp_us`` for one frame), the state from the sequence manager.
- Integer inputs accept any integer datatype and FP32 inputs FP16/FP64 too (cast); ``images``
  must be UINT8 and ``expert_mask`` BOOL.
- A batch of B rows is B frames, batched again with every other request's frames. With a
  ``sequence_id`` the batch must be 1 (a sequence advances one frame at a time, as with
  Triton's sequence batcher): B > 1 is a 400.
- ``sequence_id`` as an integer or a string (0 and "" mean none); an integer id is the same
  sequence as its decimal string on ``/v1``. A frame of a sequence needs a timestamp.
- Triton's ``timeout`` parameter is in microseconds and caps the frame's deadline (which runs
  from the request's arrival). ``timestamp_us`` (input or parameter) must fit int64; the JSON
  header may nest at most 32 levels and hold at most 4 million values outside strings (send
  large tensors as binary data); a gzip/deflate body is inflated in 1 MiB steps and refused
  as soon as it passes the body limit.
- Status codes: 400 bad input (the interface's 422 included, and an answer that would not be
  finite), 401 key, 404 model, 408 body too slow, 409 stale frame, 413 body, 429 sequences,
  503 overload / not ready (Retry-After), 504 deadline; 499 (logged only) when the client
  went away.
"""

from __future__ import annotations

import asyncio
import json
import math
import time
import zlib
from dataclasses import dataclass, field

import numpy as np
from fastapi import APIRouter, Depends, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.routing import APIRoute

from prismad.interface import INTERFACE_VERSION, OPTIONAL_INPUTS, input_specs, output_specs
from serving import limits
from serving.deps import arrival, authenticate, get_service, log_field, read_body, request_id
from serving.engine import FrameResult
from serving.errors import (BadRequest, NotFound, PayloadTooLarge, ServingError,
                            UnprocessableResult)
from serving.frames import assemble_frame, check_json
from serving.service import watch_disconnect

MODEL_NAME = "prismad"
MODEL_VERSION = "1"
EXTENSIONS = ["binary_tensor_data", "parameters", "sequence", "model_configuration"]
REQUIRED_INPUTS = ("images", "ego2img", "command")
SERVER_INPUTS = ("dt",)  # computed by the server from timestamps; refused from clients

_NP = {"BOOL": np.bool_, "UINT8": np.uint8, "UINT16": np.uint16, "UINT32": np.uint32,
       "UINT64": np.uint64, "INT8": np.int8, "INT16": np.int16, "INT32": np.int32,
       "INT64": np.int64, "FP16": np.float16, "FP32": np.float32, "FP64": np.float64}
_INTS = {"UINT8", "UINT16", "UINT32", "UINT64", "INT8", "INT16", "INT32", "INT64"}
_ACCEPT = {"UINT8": {"UINT8"}, "BOOL": {"BOOL"}, "INT64": _INTS,
           "FP32": {"FP16", "FP32", "FP64"}}
_TIMESTAMP = ("timestamp_us", "INT64", "integer microseconds of each frame; required with a "
              "sequence_id (or the request parameter timestamp_us)")


class KServeRoute(APIRoute):
    """Every error of a ``/v2`` route (dependencies included) as ``{"error": "..."}``."""

    def get_route_handler(self):
        handler = super().get_route_handler()

        async def route(request: Request):
            try:
                return await handler(request)
            except ServingError as exc:
                status = 400 if exc.status == 422 else exc.status
                return JSONResponse({"error": exc.message}, status_code=status,
                                    headers=exc.headers)
            except RequestValidationError as exc:
                return JSONResponse({"error": str(exc.errors()[:3])}, status_code=400)

        return route


router = APIRouter(prefix="/v2", tags=["kserve"], route_class=KServeRoute)


def _error_doc(*codes) -> dict:
    text = {400: "bad input", 401: "missing or invalid API key", 404: "unknown model",
            409: "frame older than its sequence's last applied frame", 413: "body over the limit",
            429: "too many live sequences for this key", 503: "overloaded or not ready",
            504: "deadline exceeded"}
    return {c: {"description": text[c] + ' ({"error": "..."})'} for c in codes}


# -- metadata ------------------------------------------------------------------------------
def _check_model(name: str, version: str | None = None) -> None:
    if name != MODEL_NAME:
        raise NotFound(f"unknown model {name!r}: this server serves {MODEL_NAME!r}")
    if version not in (None, "", MODEL_VERSION):
        raise NotFound(f"unknown version {version!r} of model {MODEL_NAME!r}: "
                       f"version {MODEL_VERSION} is served")


def _platform(backend: str) -> str:
    return {"onnx": "onnxruntime_onnx", "torch": "pytorch"}.get(backend, backend)


def _dims(spec) -> list[int]:
    return [-1 if d == "B" else int(d) for d in spec.shape]


def tensor_metadata(cfg) -> tuple[list[dict], list[dict]]:
    """``inputs`` and ``outputs`` of the model metadata (names, datatypes, -1 for dynamic)."""
    inputs = [{"name": s.name, "datatype": s.kserve_datatype, "shape": _dims(s)}
              for s in input_specs(cfg) if s.name not in SERVER_INPUTS]
    inputs.append({"name": _TIMESTAMP[0], "datatype": _TIMESTAMP[1], "shape": [-1]})
    outputs = [{"name": s.name, "datatype": s.kserve_datatype, "shape": _dims(s)}
               for s in output_specs(cfg)]
    return inputs, outputs


@router.get("", summary="Server metadata")
async def server_metadata() -> dict:
    try:
        from importlib.metadata import version

        ver = version("prismad")
    except Exception:
        ver = "0"
    return {"name": "prismad", "version": ver, "extensions": EXTENSIONS}


@router.get("/health/live", summary="The server is alive")
async def live() -> dict:
    return {"live": True}


@router.get("/health/ready", summary="The model is loaded and warmed up",
            responses=_error_doc(503))
async def ready(request: Request):
    service = get_service(request)
    if service.ready and service.engine.health()[0]:
        return {"ready": True}
    return JSONResponse({"ready": False}, status_code=503)


async def _model_ready(request: Request, model: str, version: str | None):
    _check_model(model, version)
    service = get_service(request)
    if service.ready and service.engine.health()[0]:
        return {"name": MODEL_NAME, "ready": True}
    return JSONResponse({"name": MODEL_NAME, "ready": False}, status_code=503)


@router.get("/models/{model}/ready", summary="Model ready", responses=_error_doc(404, 503))
async def model_ready(model: str, request: Request, _: str = Depends(authenticate)):
    return await _model_ready(request, model, None)


@router.get("/models/{model}/versions/{version}/ready", summary="Model version ready",
            responses=_error_doc(404, 503))
async def model_version_ready(model: str, version: str, request: Request,
                              _: str = Depends(authenticate)):
    return await _model_ready(request, model, version)


def _model_metadata(request: Request, model: str, version: str | None) -> dict:
    _check_model(model, version)
    engine = get_service(request).require_engine()
    inputs, outputs = tensor_metadata(engine.cfg)
    return {"name": MODEL_NAME, "versions": [MODEL_VERSION], "platform": _platform(engine.backend),
            "inputs": inputs, "outputs": outputs}


@router.get("/models/{model}", summary="Model metadata: tensor names, datatypes, shapes",
            responses=_error_doc(404, 503))
async def model_metadata(model: str, request: Request, _: str = Depends(authenticate)) -> dict:
    return _model_metadata(request, model, None)


@router.get("/models/{model}/versions/{version}", summary="Model version metadata",
            responses=_error_doc(404, 503))
async def model_version_metadata(model: str, version: str, request: Request,
                                  _: str = Depends(authenticate)) -> dict:
    return _model_metadata(request, model, version)


@router.get("/models/{model}/config", summary="Triton-style model configuration (defaults, "
            "optional inputs, batching and sequence settings)", responses=_error_doc(404, 503))
async def model_config(model: str, request: Request, _: str = Depends(authenticate)) -> dict:
    _check_model(model)
    service = get_service(request)
    engine = service.require_engine()
    cfg, conf = engine.cfg, service.config
    defaults = {"ego_status": "zeros", "ego2world": "identity",
                "top_k": str(cfg.default_top_k), "expert_mask": "all true",
                "timestamp_us": "none (a frame of a sequence must give one)"}
    docs = {s.name: s.doc for s in input_specs(cfg)}
    docs[_TIMESTAMP[0]] = _TIMESTAMP[2]
    inputs, outputs = tensor_metadata(cfg)
    return {
        "name": MODEL_NAME, "platform": _platform(engine.backend), "backend": engine.backend,
        "max_batch_size": 0,  # the batch dimension is explicit (-1) in every shape
        "input": [{"name": t["name"], "data_type": "TYPE_" + t["datatype"], "dims": t["shape"],
                   "optional": t["name"] not in REQUIRED_INPUTS,
                   **({"default": defaults[t["name"]]} if t["name"] in defaults else {}),
                   "doc": docs.get(t["name"], "")} for t in inputs],
        "output": [{"name": t["name"], "data_type": "TYPE_" + t["datatype"], "dims": t["shape"]}
                   for t in outputs],
        "dynamic_batching": {"max_batch_size": conf.max_batch_size,
                             "max_queue_delay_microseconds": int(conf.max_queue_delay_ms * 1e3),
                             "max_queue_size": conf.max_queue_size},
        "sequence_batching": {"max_sequence_idle_microseconds":
                              int(conf.sequence_idle_timeout_s * 1e6),
                              "max_gap_microseconds": int(conf.sequence_max_gap_s * 1e6),
                              "batch_per_request_with_sequence_id": 1},
        "parameters": {"model_id": engine.model_id, "interface_version": INTERFACE_VERSION,
                       "config": cfg.name, "image_height": cfg.image_height,
                       "image_width": cfg.image_width, "use_ego_status": cfg.use_ego_status,
                       "experts": list(engine.expert_names)},
    }


# -- inference request parsing -----------------------------------------------------------
@dataclass
class ParsedRequest:
    id: str | None
    inputs: dict[str, np.ndarray]
    parameters: dict
    outputs: list[tuple[str, bool]] | None  # (name, binary); None: all outputs
    binary_default: bool = False
    sequence_id: str | None = None
    sequence_start: bool = False
    sequence_end: bool = False
    timeout_s: float | None = None
    timestamps: list[int | None] = field(default_factory=list)


def _decompress(body: bytes, encoding: str, limit: int) -> bytes:
    encoding = encoding.strip().lower()
    if encoding in ("", "identity"):
        return body
    if encoding not in ("gzip", "deflate"):
        raise BadRequest(f"Content-Encoding {encoding!r} is not supported (gzip, deflate)")
    d = zlib.decompressobj(16 + zlib.MAX_WBITS if encoding == "gzip" else zlib.MAX_WBITS)
    out = bytearray()
    data = body
    step = 1 << 20  # inflate 1 MiB at a time: a bomb is refused as soon as it passes the limit
    try:
        while True:
            chunk = d.decompress(data, step)
            out += chunk
            if len(out) > limit:
                raise PayloadTooLarge(f"decompressed body is over this route's limit of {limit} "
                                      "bytes")
            data = d.unconsumed_tail
            if not data and (d.eof or not chunk):
                break
        out += d.flush()
    except zlib.error as exc:
        raise BadRequest(f"body: not valid {encoding} data ({exc})") from None
    if len(out) > limit:
        raise PayloadTooLarge(f"decompressed body is over this route's limit of {limit} bytes")
    return bytes(out)


def _shape(value, field_name: str) -> tuple[int, ...]:
    if not isinstance(value, list) or not all(isinstance(d, int) and not isinstance(d, bool)
                                              and d >= 0 for d in value):
        raise BadRequest(f"{field_name}: shape must be a list of non-negative integers")
    return tuple(value)


def _flatten(data):
    """Nested JSON lists (row-major) -> a flat list, without numpy guessing at ragged rows."""
    if not isinstance(data, list):
        return [data]
    if not data or not isinstance(data[0], list):
        return data
    out = []
    for d in data:
        out.extend(_flatten(d))
    return out


def _tensor(inp: dict, binary: memoryview, offset: int, specs: dict) -> tuple[str, np.ndarray, int]:
    if not isinstance(inp, dict) or not isinstance(inp.get("name"), str):
        raise BadRequest("inputs: each input needs a name")
    name = inp["name"]
    if name in SERVER_INPUTS:
        raise BadRequest(f"{name}: computed by the server from timestamp_us; do not send it")
    if name.startswith("state_"):
        raise BadRequest(f"{name}: the temporal state is the server's; use sequence_id")
    if name not in specs:
        raise BadRequest(f"{name}: unknown input; expected one of {', '.join(specs)}")
    datatype = inp.get("datatype")
    want = specs[name]
    if datatype not in _ACCEPT[want]:
        raise BadRequest(f"{name}: datatype {datatype!r}, expected {want}")
    shape = _shape(inp.get("shape"), name)
    count = math.prod(shape)
    dtype = np.dtype(_NP[datatype])
    params = inp.get("parameters") or {}
    if not isinstance(params, dict):
        raise BadRequest(f"{name}: parameters must be an object")
    if any(k.startswith("shared_memory") for k in params):
        raise BadRequest(f"{name}: shared memory is not supported")
    size = params.get("binary_data_size")
    if size is not None:
        if not isinstance(size, int) or isinstance(size, bool) or size < 0:
            raise BadRequest(f"{name}: binary_data_size must be a non-negative integer")
        if "data" in inp:
            raise BadRequest(f"{name}: both data and binary_data_size given")
        if size != count * dtype.itemsize:
            raise BadRequest(f"{name}: binary_data_size {size} does not match shape "
                             f"{list(shape)} of {datatype} ({count * dtype.itemsize} bytes)")
        if offset + size > len(binary):
            raise BadRequest(f"{name}: binary data ends before its {size} bytes")
        arr = np.frombuffer(binary, dtype, count, offset).reshape(shape)
        if datatype == "BOOL" and arr.size and arr.view(np.uint8).max() > 1:
            raise BadRequest(f"{name}: BOOL bytes must be 0 or 1")
        return name, arr, offset + size
    if "data" not in inp:
        raise BadRequest(f"{name}: no data (give data, or binary_data_size with the binary "
                         "tensor extension)")
    flat = _flatten(inp["data"])
    if len(flat) != count:
        raise BadRequest(f"{name}: {len(flat)} values for shape {list(shape)} ({count} values)")
    if datatype == "BOOL":
        if not all(isinstance(v, bool) for v in flat):
            raise BadRequest(f"{name}: BOOL data must be true/false")
    elif datatype in _INTS:
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in flat):
            raise BadRequest(f"{name}: {datatype} data must be integers")
    elif not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in flat):
        raise BadRequest(f"{name}: {datatype} data must be numbers")
    try:
        arr = np.array(flat, dtype).reshape(shape)
    except (OverflowError, ValueError) as exc:
        raise BadRequest(f"{name}: {exc}") from None
    return name, arr, offset


def _flag(params: dict, key: str) -> bool:
    v = params.get(key, False)
    if not isinstance(v, bool):
        raise BadRequest(f"parameters.{key}: must be true or false")
    return v


def parse_infer(body: bytes, header_length: str | None, cfg) -> ParsedRequest:
    """An inference request body (JSON, or JSON + binary tensors) -> inputs and parameters."""
    if header_length is not None:
        if not header_length.strip().isdigit() or int(header_length) > len(body):
            raise BadRequest(f"Inference-Header-Content-Length {header_length!r} does not fit "
                             f"the body of {len(body)} bytes")
        n = int(header_length)
        head, binary = body[:n], memoryview(body)[n:]
    else:
        head, binary = body, memoryview(b"")
    check_json(head, "body")
    try:
        doc = json.loads(head)
    except (ValueError, UnicodeDecodeError, RecursionError):
        raise BadRequest("body: the inference header is not valid JSON") from None
    if not isinstance(doc, dict):
        raise BadRequest("body: the inference header must be a JSON object")
    params = doc.get("parameters") or {}
    if not isinstance(params, dict):
        raise BadRequest("parameters: must be an object")
    specs = {s.name: s.kserve_datatype for s in input_specs(cfg) if s.name not in SERVER_INPUTS}
    specs[_TIMESTAMP[0]] = _TIMESTAMP[1]
    raw = doc.get("inputs")
    if not isinstance(raw, list) or not raw:
        raise BadRequest("inputs: expected a non-empty list of tensors")
    inputs, offset = {}, 0
    for inp in raw:
        name, arr, offset = _tensor(inp, binary, offset, specs)
        if name in inputs:
            raise BadRequest(f"{name}: input given twice")
        inputs[name] = arr
    if offset != len(binary):
        raise BadRequest(f"body: {len(binary) - offset} bytes of binary data not claimed by "
                         "any input's binary_data_size")
    missing = [n for n in REQUIRED_INPUTS if n not in inputs]
    if missing:
        raise BadRequest(f"missing input(s): {', '.join(missing)}")

    binary_default = _flag(params, "binary_data_output")
    outputs = None
    out_names = [s.name for s in output_specs(cfg)]
    if doc.get("outputs") is not None:
        if not isinstance(doc["outputs"], list):
            raise BadRequest("outputs: expected a list")
        outputs, seen = [], set()
        for o in doc["outputs"]:
            if not isinstance(o, dict) or o.get("name") not in out_names:
                got = o.get("name") if isinstance(o, dict) else o
                raise BadRequest(f"outputs: unknown output {got!r}; expected one of "
                                 f"{', '.join(out_names)}")
            op = o.get("parameters") or {}
            if not isinstance(op, dict):
                raise BadRequest(f"{o['name']}: parameters must be an object")
            if op.get("classification"):
                raise BadRequest(f"{o['name']}: the classification extension is not supported")
            if any(k.startswith("shared_memory") for k in op):
                raise BadRequest(f"{o['name']}: shared memory is not supported")
            if o["name"] in seen:
                raise BadRequest(f"{o['name']}: output requested twice")
            seen.add(o["name"])
            b = op.get("binary_data", binary_default)
            if not isinstance(b, bool):
                raise BadRequest(f"{o['name']}: binary_data must be true or false")
            outputs.append((o["name"], b))

    rid = doc.get("id")
    if rid is not None and not isinstance(rid, str):
        raise BadRequest("id: must be a string")
    req = ParsedRequest(id=rid, inputs=inputs, parameters=params, outputs=outputs,
                        binary_default=binary_default)
    seq = params.get("sequence_id")
    if seq is not None:
        if isinstance(seq, bool) or not isinstance(seq, (int, str)):
            raise BadRequest("parameters.sequence_id: must be an integer or a string")
        if isinstance(seq, int) and seq < 0:
            raise BadRequest("parameters.sequence_id: must not be negative")
        if seq not in (0, ""):
            seq = str(seq)
            if len(seq) > 128:
                raise BadRequest("parameters.sequence_id: at most 128 characters")
            req.sequence_id = seq
    req.sequence_start = _flag(params, "sequence_start")
    req.sequence_end = _flag(params, "sequence_end")
    if req.sequence_id is None and (req.sequence_start or req.sequence_end):
        raise BadRequest("parameters.sequence_start/sequence_end need a sequence_id")
    timeout = params.get("timeout")
    if timeout is not None:
        most = limits.TIMEOUT_MS_MAX * 1000
        if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) \
                or not 0 < timeout <= most:
            raise BadRequest(f"parameters.timeout: microseconds, a positive number of at most "
                             f"{most} (the server caps it at its request timeout)")
        req.timeout_s = float(timeout) / 1e6

    batch = int(inputs["images"].shape[0]) if inputs["images"].ndim else 0
    if batch < 1:
        raise BadRequest("images: shape must be [B, 6, H, W, 3] with B >= 1, got "
                         f"{list(inputs['images'].shape)}")
    for name, arr in inputs.items():
        if arr.ndim == 0 or arr.shape[0] != batch:
            raise BadRequest(f"{name}: batch size {arr.shape[0] if arr.ndim else 'none'}, "
                             f"expected {batch} (the batch of images)")
    if req.sequence_id is not None and batch != 1:
        raise BadRequest(f"images: a request with a sequence_id holds one frame (batch 1), got "
                         f"{batch}; send a sequence's frames one request at a time")
    ts_param = params.get("timestamp_us")
    if ts_param is not None and (isinstance(ts_param, bool) or not isinstance(ts_param, int)
                                 or not 0 <= ts_param <= limits.TIMESTAMP_US_MAX):
        raise BadRequest(f"parameters.timestamp_us: an integer from 0 to "
                         f"{limits.TIMESTAMP_US_MAX} (int64 microseconds)")
    if "timestamp_us" in inputs:
        ts = inputs.pop("timestamp_us")
        if ts.shape != (batch,):
            raise BadRequest(f"timestamp_us: shape {list(ts.shape)}, expected [{batch}]")
        req.timestamps = [int(v) for v in ts]
        if any(not 0 <= v <= limits.TIMESTAMP_US_MAX for v in req.timestamps):
            raise BadRequest(f"timestamp_us: values from 0 to {limits.TIMESTAMP_US_MAX} "
                             "(int64 microseconds)")
        if ts_param is not None and (batch != 1 or req.timestamps[0] != ts_param):
            raise BadRequest("timestamp_us: given as an input and as a parameter, differently")
    elif ts_param is not None:
        if batch != 1:
            raise BadRequest("parameters.timestamp_us: one frame only; use the timestamp_us "
                             "input for a batch")
        req.timestamps = [ts_param]
    else:
        req.timestamps = [None] * batch
    return req


def frame_rows(req: ParsedRequest, cfg) -> list[dict[str, np.ndarray]]:
    """Batch tensors -> one dict of model inputs per row; the optional inputs the request left
    out are absent (``serving.frames.assemble_frame`` gives each row the defaults)."""
    specs = {s.name: s for s in input_specs(cfg)}
    batch = int(req.inputs["images"].shape[0])
    full = {}
    for name in ("images", "ego2img", "command", "ego_status", "ego2world", "top_k",
                 "expert_mask"):
        spec = specs[name]
        if name in req.inputs:
            arr = req.inputs[name]
            if arr.dtype != spec.numpy_dtype:
                if spec.dtype == "int64" and arr.dtype.kind == "u" and arr.size \
                        and int(arr.max()) > np.iinfo(np.int64).max:
                    raise BadRequest(f"{name}: value out of the INT64 range")
                if spec.dtype == "float32" and arr.dtype.kind == "f" and arr.size and \
                        float(np.abs(arr[np.isfinite(arr)]).max(initial=0.0)) \
                        > float(np.finfo(np.float32).max):
                    raise BadRequest(f"{name}: value out of the FP32 range")
                arr = arr.astype(spec.numpy_dtype)
            try:
                spec.check(arr, batch)
            except ValueError as exc:
                raise BadRequest(str(exc)) from None
        elif name in OPTIONAL_INPUTS:
            continue  # optional: defaulted per frame by assemble_frame
        else:  # a required input (checked while parsing)
            raise BadRequest(f"missing input: {name}")
        full[name] = arr
    return [{n: np.asarray(a[i]) for n, a in full.items()} for i in range(batch)]


# -- response ------------------------------------------------------------------------------
def tensor_entry(name: str, arr: np.ndarray, datatype: str, binary: bool, blobs: list) -> dict:
    """One Open Inference Protocol tensor's JSON entry: as binary data (its bytes appended to
    ``blobs``, their size in the entry's parameters) or as JSON ``data``. Answers and the
    benchmarks' requests (``benchmarks/faults.py kserve_body``) are written by it."""
    arr = np.ascontiguousarray(arr)
    entry = {"name": name, "datatype": datatype, "shape": list(arr.shape)}
    if binary:
        raw = arr.tobytes()
        entry["parameters"] = {"binary_data_size": len(raw)}
        blobs.append(raw)
    else:
        entry["data"] = arr.reshape(-1).tolist()
    return entry


def build_response(req: ParsedRequest, results: list[FrameResult], cfg) -> Response:
    specs = {s.name: s for s in output_specs(cfg)}
    wanted = req.outputs if req.outputs is not None else [
        (n, req.binary_default) for n in specs]
    head_outputs, blobs = [], []
    for name, binary in wanted:
        spec = specs[name]
        arr = np.stack([r.outputs[name] for r in results]).astype(spec.numpy_dtype, copy=False)
        head_outputs.append(tensor_entry(name, arr, spec.kserve_datatype, binary, blobs))
    doc = {"model_name": MODEL_NAME, "model_version": MODEL_VERSION}
    if req.id is not None:
        doc["id"] = req.id
    params = {"model_id": results[0].model_id}
    if req.sequence_id is not None:
        r = results[0]
        params.update(sequence_id=req.sequence_id, sequence_state_valid=r.state_valid,
                      sequence_state_reset=r.state_reset, sequence_replayed=r.replayed)
        if r.reset_reason:
            params["sequence_reset_reason"] = r.reset_reason
    doc["parameters"] = params
    doc["outputs"] = head_outputs
    try:  # the engine answers only finite outputs; never write a NaN literal anyway
        head = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()
    except ValueError:
        raise UnprocessableResult("outputs: the model's answer is not finite") from None
    if not blobs:
        return Response(head, media_type="application/json")
    return Response(b"".join([head, *blobs]), media_type="application/octet-stream",
                    headers={"Inference-Header-Content-Length": str(len(head))})


# -- inference -----------------------------------------------------------------------------
async def _infer(request: Request, model: str, version: str | None, owner: str) -> Response:
    _check_model(model, version)
    service = get_service(request)
    with service.admit():
        return await _admitted_infer(request, service, owner)


def _request_job(service, engine, parcel: list, encoding: str, header_length: str | None,
                 limit: int, owner: str, rid: str, t_arrival: float | None, hold):
    """(decode pool) an inference request's body -> (its parsed form, one engine request per
    batch row), in one job: decompress, parse the tensors, check the deadline, name the
    sequence's hold, split the rows (``prismad_decode_seconds``: per row, the rows' share of
    the split, the tensors already being pixels), assemble each row's request. ``parcel``
    holds the only reference to the body (up to --max-batch-body-mb), dropped once parsed."""
    body = parcel.pop()
    if encoding:
        body = _decompress(body, encoding, limit)
    parsed = parse_infer(body, header_length, engine.cfg)
    del body
    service.check_deadline(t_arrival, parsed.timeout_s, "parsing the tensors")
    hold.attach(owner, parsed.sequence_id)
    t0 = time.perf_counter()
    rows = frame_rows(parsed, engine.cfg)
    most = service.config.max_frames_per_request
    if len(rows) > most:
        raise BadRequest(f"images: batch of {len(rows)} frames is over the limit of {most}")
    per_row = (time.perf_counter() - t0) / len(rows)
    for _ in rows:
        service.metrics.decode_seconds.observe(per_row)
    return parsed, [assemble_frame(
        engine.cfg, row, sequence_id=parsed.sequence_id, owner=owner,
        sequence_start=parsed.sequence_start, sequence_end=parsed.sequence_end,
        timestamp_us=parsed.timestamps[i], timeout_s=parsed.timeout_s,
        request_id=rid if len(rows) == 1 else f"{rid}/{i}", arrival=t_arrival,
        hold=hold if i == 0 else None) for i, row in enumerate(rows)]


async def _admitted_infer(request: Request, service, owner: str) -> Response:
    engine = service.require_engine()
    limit = int(service.config.max_batch_body_mb * 2**20)
    parcel = [await read_body(request, limit)]
    rid = request_id(request)
    hold = engine.announce_frame()  # the batcher sees the rows coming; attached in the job
    parsed, reqs = await service.run_holding(
        hold, _request_job, service, engine, parcel, request.headers.get("content-encoding", ""),
        request.headers.get("inference-header-content-length"), limit, owner, rid,
        arrival(request), hold)
    log_field(request, "frames", len(reqs))
    if parsed.sequence_id is not None:
        log_field(request, "seq", parsed.sequence_id)
    if len(reqs) == 1:
        results = [await service.infer(reqs[0], request)]
    else:  # every row enters the engine before any is awaited: they batch together
        futures = []
        for r in reqs:
            try:
                futures.append(engine.submit(r))
            except ServingError:
                for f in futures:  # the request fails as a whole: drop the rows queued
                    engine.cancel(f, ServingError("another row of the request was refused"))
                raise
        async with watch_disconnect(request) as gone:
            results = await asyncio.gather(*(engine.wait(f, r, gone)
                                             for f, r in zip(futures, reqs)))
    log_field(request, "batch", results[0].batch_size)
    return await service.run_blocking(build_response, parsed, list(results), engine.cfg)


_INFER_DOC = {
    "summary": "Inference (JSON tensors or the binary tensor data extension)",
    "responses": _error_doc(400, 401, 404, 409, 413, 429, 503, 504),
    "openapi_extra": {"requestBody": {"required": True, "content": {
        "application/json": {"schema": {"type": "object", "description":
                                        "Open Inference Protocol v2 inference request"}},
        "application/octet-stream": {"schema": {"type": "string", "format": "binary",
                                                "description": "JSON header of "
                                                "Inference-Header-Content-Length bytes, then "
                                                "the binary tensors"}}}}},
}


@router.post("/models/{model}/infer", **_INFER_DOC)
async def infer(model: str, request: Request, owner: str = Depends(authenticate)) -> Response:
    t0 = time.perf_counter()
    resp = await _infer(request, model, None, owner)
    log_field(request, "total_ms", round((time.perf_counter() - t0) * 1e3, 1))
    return resp


@router.post("/models/{model}/versions/{version}/infer", **_INFER_DOC)
async def infer_version(model: str, version: str, request: Request,
                        owner: str = Depends(authenticate)) -> Response:
    return await _infer(request, model, version, owner)
