"""Cheap answers: the orjson document of serving.responses has the same JSON content as the
pydantic PlanResponse the native API built before (a copy of that builder is the reference)."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import orjson
import pytest

from prismad.config import COMMANDS, DET_CLASSES, MAP_CLASSES
from prismad.interface import INTERFACE_VERSION
from prismad.planner import TorchPlanner
from serving.engine import FRAME_INPUTS, FrameResult
from serving.responses import batch_entry, dumps, plan_document
from serving.schemas import (Agent, BatchEntry, BatchResponse, Box, FrameMeta, MapElement,
                             ModelInfo, MotionMode, PlanResponse, Routing, SequenceInfo, Timing)
from tests.conftest import make_inputs


def _points(a):
    return np.asarray(a, np.float64).round(4).tolist()


def reference_response(result, engine, meta, rid, decode_ms, t_start) -> PlanResponse:
    """serving/api_native.py's plan_response before orjson (per-element Python loops)."""
    o, names = result.outputs, engine.expert_names
    agents = maps = None
    if "agents" in meta.include:
        agents = []
        for box, label, score, motion, mscores in zip(
                o["agent_boxes"], o["agent_labels"], o["agent_scores"], o["agent_motion"],
                o["agent_motion_scores"]):
            x, y, z, length, width, height, s, c, vx, vy = (float(v) for v in box)
            agents.append(Agent(
                box=Box(x=x, y=y, z=z, length=length, width=width, height=height,
                        yaw=math.atan2(s, c), vx=vx, vy=vy),
                label=int(label), class_name=DET_CLASSES[int(label)], score=float(score),
                motion=[MotionMode(trajectory=_points(m), score=float(p))
                        for m, p in zip(motion, mscores)]))
    if "map" in meta.include:
        maps = [MapElement(points=_points(p), label=int(lab), class_name=MAP_CLASSES[int(lab)],
                           score=float(sc))
                for p, lab, sc in zip(o["map_polylines"], o["map_labels"], o["map_scores"])]
    seq = None
    if meta.sequence_id is not None:
        seq = SequenceInfo(id=meta.sequence_id, state_valid=result.state_valid,
                           state_reset=result.state_reset, reset_reason=result.reset_reason,
                           replayed=result.replayed, dt_s=result.dt_s)
    return PlanResponse(
        request_id=rid,
        model=ModelInfo(id=result.model_id, version=INTERFACE_VERSION, backend=engine.backend),
        command=COMMANDS[meta.command],
        trajectory=_points(o["plan"]),
        plan_mode_scores=[float(v) for v in o["plan_mode_scores"]],
        plan_modes=_points(o["plan_modes"]) if "plan_modes" in meta.include else None,
        routing=Routing(motion={n: float(w) for n, w in zip(names, o["route_motion"])},
                        planning={n: float(w) for n, w in zip(names, o["route_plan"])}),
        active_experts=[n for n, a in zip(names, o["expert_active"]) if a],
        sequence=seq, agents=agents, map=maps, batch_size=result.batch_size,
        timing_ms=Timing(decode=round(decode_ms, 3), queue=round(result.queue_ms, 3),
                         inference=round(result.inference_ms, 3),
                         total=round((time.perf_counter() - t_start) * 1e3, 3)))


class _Engine:
    def __init__(self, planner):
        self.expert_names, self.backend = planner.expert_names, planner.backend


def _starlette_json(model) -> dict:
    """What FastAPI sent for a response_model with response_model_exclude_none."""
    return json.loads(json.dumps(model.model_dump(mode="json", exclude_none=True)))


def _assert_same(new, old, path="$"):
    """The same document: keys in the same order, the same types and values; floats may differ
    in the last bit (numpy's vectorised arctan2 and math.atan2 disagree by 1 ulp on some
    inputs where numpy dispatches to its AVX-512 kernels)."""
    assert type(new) is type(old), f"{path}: {type(new).__name__} != {type(old).__name__}"
    if isinstance(new, dict):
        assert list(new) == list(old), f"{path}: keys {list(new)} != {list(old)}"
        for k in new:
            _assert_same(new[k], old[k], f"{path}.{k}")
    elif isinstance(new, list):
        assert len(new) == len(old), f"{path}: {len(new)} items != {len(old)}"
        for i, (a, b) in enumerate(zip(new, old)):
            _assert_same(a, b, f"{path}[{i}]")
    elif isinstance(new, float):
        assert new == pytest.approx(old, rel=1e-15, abs=1e-15), f"{path}: {new} != {old}"
    else:
        assert new == old, f"{path}: {new!r} != {old!r}"


@pytest.fixture(scope="module")
def outputs(xs_model, xs_cfg):
    planner = TorchPlanner(xs_model)
    batch = {k: v.numpy() for k, v in make_inputs(xs_cfg, 2, seed=5).items()}
    inputs = {k: batch[k] for k in FRAME_INPUTS}
    inputs["dt"] = np.zeros(2, np.float32)
    out, _ = planner.plan(inputs, planner.initial_state(2))
    return planner, [{k: v[r].copy() for k, v in out.items()} for r in range(2)]


@pytest.mark.parametrize("meta", [
    FrameMeta(command=2),
    FrameMeta(command=0, include=["agents", "map", "plan_modes"], sequence_id="s",
              timestamp_us=5, sequence_start=True),
])
def test_orjson_answer_has_the_same_content_as_the_pydantic_one(outputs, meta):
    planner, rows = outputs
    engine = _Engine(planner)
    for i, o in enumerate(rows):
        result = FrameResult(outputs=o, model_id="m1", state_valid=i == 1, state_reset=i == 0,
                             reset_reason="gap" if i == 0 else None, dt_s=0.5, queue_ms=1.23456,
                             inference_ms=7.891011, batch_size=2)
        t = time.perf_counter()
        new = orjson.loads(dumps(plan_document(result, engine, meta, "r1", 3.14159, t)))
        old = _starlette_json(reference_response(result, engine, meta, "r1", 3.14159, t))
        PlanResponse.model_validate(new)  # a valid PlanResponse
        new["timing_ms"].pop("total"), old["timing_ms"].pop("total")  # wall clock
        _assert_same(new, old)
        assert list(new) == list(old)  # the same field order too
        if "agents" in meta.include:
            assert len(new["agents"]) > 0 and len(new["map"]) > 0


def test_batch_entries_match_the_pydantic_ones(outputs):
    planner, rows = outputs
    result = FrameResult(outputs=rows[0], model_id="m", state_valid=False)
    meta, t = FrameMeta(command=1), time.perf_counter()
    doc = plan_document(result, _Engine(planner), meta, "r/0", 1.0, t)
    new = orjson.loads(dumps({"results": [batch_entry(0, 200, doc), batch_entry(1, 422, error="x")]}))
    old = _starlette_json(BatchResponse(results=[
        BatchEntry(index=0, status=200, result=reference_response(result, _Engine(planner), meta,
                                                                  "r/0", 1.0, t)),
        BatchEntry(index=1, status=422, error="x")]))
    for d in (new, old):
        d["results"][0]["result"]["timing_ms"].pop("total")
    assert new == old
