"""The native API's answers as JSON bytes, built from the model's arrays without a Python loop
per number: numpy arrays go to ``orjson`` as they are (``OPT_SERIALIZE_NUMPY``), rounded and
widened to float64 first so every value is the one ``float(v)`` gave before (the same JSON
content as the pydantic :class:`~serving.schemas.PlanResponse`, fields that are None left
out). The agents and the map are built only when a frame asks for them (``include``).
"""

from __future__ import annotations

import time

import numpy as np
import orjson

from prismad.config import COMMANDS, DET_CLASSES, MAP_CLASSES
from prismad.interface import INTERFACE_VERSION
from serving.engine import Engine, FrameResult
from serving.schemas import FrameMeta

_OPTS = orjson.OPT_SERIALIZE_NUMPY
_DET = np.array(DET_CLASSES, dtype=object)
_MAP = np.array(MAP_CLASSES, dtype=object)
_BOX_FIELDS = ("x", "y", "z", "length", "width", "height", "yaw", "vx", "vy")


def _f64(a) -> np.ndarray:
    return np.ascontiguousarray(a, np.float64)


def _points(a) -> np.ndarray:
    return _f64(a).round(4)


def _agents(o: dict) -> list[dict]:
    boxes = _f64(o["agent_boxes"])  # x y z l w h sin cos vx vy
    yaw = np.arctan2(boxes[:, 6], boxes[:, 7])
    cols = np.concatenate([boxes[:, :6], yaw[:, None], boxes[:, 8:10]], 1).tolist()
    labels = np.asarray(o["agent_labels"]).astype(np.int64)
    names = _DET[labels].tolist()
    scores = _f64(o["agent_scores"]).tolist()
    motion = _points(o["agent_motion"])  # [A, M, T, 2]
    mscores = _f64(o["agent_motion_scores"]).tolist()
    out = []
    for a, (box, label, name, score) in enumerate(zip(cols, labels.tolist(), names, scores)):
        out.append({"box": dict(zip(_BOX_FIELDS, box)), "label": label, "class_name": name,
                    "score": score,
                    "motion": [{"trajectory": m, "score": p}
                               for m, p in zip(motion[a], mscores[a])]})
    return out


def _map(o: dict) -> list[dict]:
    labels = np.asarray(o["map_labels"]).astype(np.int64)
    return [{"points": p, "label": lab, "class_name": name, "score": sc}
            for p, lab, name, sc in zip(_points(o["map_polylines"]), labels.tolist(),
                                        _MAP[labels].tolist(), _f64(o["map_scores"]).tolist())]


def plan_document(result: FrameResult, engine: Engine, meta: FrameMeta, rid: str,
                  decode_ms: float, t_start: float) -> dict:
    """One frame's answer as a dict of JSON-ready values and numpy arrays (orjson's input)."""
    o, names = result.outputs, list(engine.expert_names)
    doc: dict = {
        "request_id": rid,
        "model": {"id": result.model_id, "version": INTERFACE_VERSION, "backend": engine.backend},
        "command": COMMANDS[meta.command],
        "trajectory": _points(o["plan"]),
        "plan_mode_scores": _f64(o["plan_mode_scores"]),
    }
    if "plan_modes" in meta.include:
        doc["plan_modes"] = _points(o["plan_modes"])
    doc["routing"] = {"motion": dict(zip(names, _f64(o["route_motion"]).tolist())),
                      "planning": dict(zip(names, _f64(o["route_plan"]).tolist()))}
    doc["active_experts"] = [n for n, a in zip(names, np.asarray(o["expert_active"]).tolist())
                             if a]
    if meta.sequence_id is not None:
        seq = {"id": meta.sequence_id, "state_valid": bool(result.state_valid),
               "state_reset": bool(result.state_reset)}
        if result.reset_reason is not None:
            seq["reset_reason"] = result.reset_reason
        seq.update(replayed=bool(result.replayed), dt_s=float(result.dt_s))
        doc["sequence"] = seq
    if "agents" in meta.include:
        doc["agents"] = _agents(o)
    if "map" in meta.include:
        doc["map"] = _map(o)
    doc["batch_size"] = int(result.batch_size)
    doc["timing_ms"] = {"decode": round(decode_ms, 3), "queue": round(result.queue_ms, 3),
                        "inference": round(result.inference_ms, 3),
                        "total": round((time.perf_counter() - t_start) * 1e3, 3)}
    return doc


def dumps(doc) -> bytes:
    """JSON bytes of a document holding numpy arrays."""
    return orjson.dumps(doc, option=_OPTS)


def batch_entry(index: int, status: int, result: dict | None = None,
                error: str | None = None) -> dict:
    """One entry of ``POST /v1/plan/batch``'s ``results`` (None fields left out)."""
    entry: dict = {"index": index, "status": status}
    if result is not None:
        entry["result"] = result
    if error is not None:
        entry["error"] = error
    return entry
