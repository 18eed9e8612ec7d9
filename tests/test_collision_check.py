"""The collision-aware plan check (prismad/model/collision_check.py) against hand-computed cases,
inside the model, and through ONNX Runtime."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from prismad.metrics import EGO_CENTER_OFFSET, EGO_LENGTH
from prismad.model.collision_check import (BUFFER, MARGIN, MAX_DECEL, collision_checked_plan,
                                           plan_conflicts, retime_to_stop)
from prismad.model.prismad import PrismAD
from tests.conftest import make_inputs


def straight_plan(speed: float = 10.0) -> torch.Tensor:
    """[1, 6, 2]: straight ahead at ``speed`` (waypoints 0.5 s apart)."""
    x = speed * 0.5 * torch.arange(1, 7, dtype=torch.float32)
    return torch.stack([x, torch.zeros(6)], -1)[None]


def standing_car(x: float, y: float = 0.0, score: float = 0.9, length: float = 4.5, width: float = 1.9,
                 yaw: float = 0.0):
    """One agent standing at (x, y): boxes, scores, motion (6 modes x 12 steps), mode scores."""
    boxes = torch.tensor([[[x, y, 0.0, length, width, 1.6, np.sin(yaw), np.cos(yaw), 0.0, 0.0]]],
                         dtype=torch.float32)
    motion = torch.tensor([x, y], dtype=torch.float32).expand(1, 1, 6, 12, 2).clone()
    return boxes, torch.tensor([[score]]), motion, torch.zeros(1, 1, 6)


def test_a_car_standing_in_the_lane_is_met_at_the_hand_computed_waypoint():
    # ego box centre at x_k + 0.5, half length 2.042; the car's half length 2.25; margin 0.25:
    # a conflict where |20 - (x_k + 0.5)| < 4.542, i.e. x_k in (14.96, 24.04): waypoints 15 and 20
    hit = plan_conflicts(straight_plan(), *standing_car(20.0), min_score=0.3)
    assert hit.tolist() == [[False, False, True, True, False, False]]
    # only the first two waypoints checked: none of them meets it
    assert not plan_conflicts(straight_plan(), *standing_car(20.0), min_score=0.3, steps=2).any()
    assert plan_conflicts(straight_plan(), *standing_car(20.0), min_score=0.3, steps=3)[0, 2]
    # 3.7 m to the side (the next lane): |dy| 3.7 >= 0.925 + 0.95 + 0.25
    assert not plan_conflicts(straight_plan(), *standing_car(20.0, y=3.7), min_score=0.3).any()
    # a car turned 90 degrees across the lane: its width (1.9) now lies along the ego's axis
    hit = plan_conflicts(straight_plan(), *standing_car(20.0, yaw=np.pi / 2), min_score=0.3)
    reach = 0.5 * EGO_LENGTH + 0.95 + MARGIN
    expected = [abs(20.0 - (5.0 * k + EGO_CENTER_OFFSET)) < reach for k in range(1, 7)]
    assert hit[0].tolist() == expected


def test_agents_behind_or_unsure_do_not_count():
    plan = straight_plan()
    # a car behind the rear axle that the (wrong) motion puts into the plan's path
    boxes, scores, motion, ms = standing_car(-6.0)
    motion[..., 0] = 20.0
    assert not plan_conflicts(plan, boxes, scores, motion, ms, min_score=0.3).any()
    # below the score threshold
    assert not plan_conflicts(plan, *standing_car(20.0, score=0.29), min_score=0.3).any()


def test_the_most_likely_motion_mode_is_the_one_checked():
    plan = straight_plan()
    boxes, scores, motion, ms = standing_car(20.0)
    motion[:, :, 2] = torch.tensor([20.0, 12.0])  # mode 2 leaves the lane
    ms[:, :, 2] = 5.0
    assert not plan_conflicts(plan, boxes, scores, motion, ms, min_score=0.3).any()
    ms[:, :, 2] = -5.0  # now mode 0 (standing in the lane) is the likeliest
    assert plan_conflicts(plan, boxes, scores, motion, ms, min_score=0.3).any()


def test_retimed_plan_brakes_to_the_hand_computed_stop():
    plan = straight_plan(10.0)
    out = collision_checked_plan(plan, *standing_car(20.0), min_score=0.3)
    # first conflict at waypoint 3 (x = 15): stop BUFFER short of waypoint 2 (x = 10), from
    # 10 m/s: a = 100 / (2 * 9) = 5.56 m/s^2 (< MAX_DECEL), standing from t = 1.8 s
    stop = 10.0 - BUFFER
    a = 100.0 / (2 * stop)
    t = 0.5 * np.arange(1, 7)
    tc = np.minimum(t, 10.0 / a)
    x = 10.0 * tc - 0.5 * a * tc * tc
    np.testing.assert_allclose(out[0, :, 0].numpy(), x, atol=1e-5)
    assert out[0, :, 1].abs().max() == 0
    assert (out[0, :, 0] <= plan[0, :, 0] + 1e-6).all()


def test_retiming_follows_the_path_and_is_capped_at_max_decel():
    # a left curve: the retimed points lie on the original polyline, in order
    ang = torch.linspace(0.1, 0.6, 6)
    plan = torch.stack([12.0 * torch.sin(ang) * 2.5, 12.0 * (1 - torch.cos(ang)) * 2.5], -1)[None]
    out = retime_to_stop(plan, torch.tensor([3.0]))
    pts = torch.cat([torch.zeros(1, 2), plan[0]])
    for p in out[0]:
        seg = pts[1:] - pts[:-1]
        u = (((p - pts[:-1]) * seg).sum(-1) / (seg * seg).sum(-1)).clamp(0, 1)
        dist = (pts[:-1] + u[:, None] * seg - p).norm(dim=-1).min()
        assert dist < 1e-4
    # a stop closer than the vehicle can make: at most MAX_DECEL (v0 = 20 m/s, stop at 0)
    fast = straight_plan(20.0)
    out = retime_to_stop(fast, torch.tensor([0.0]))
    v0 = 20.0
    t = 0.5 * np.arange(1, 7)
    tc = np.minimum(t, v0 / MAX_DECEL)
    np.testing.assert_allclose(out[0, :, 0].numpy(), v0 * tc - 0.5 * MAX_DECEL * tc * tc, atol=1e-4)


def test_a_plan_without_conflict_is_returned_bit_identical():
    g = torch.Generator().manual_seed(0)
    plan = torch.cumsum(torch.rand(4, 6, 2, generator=g) * torch.tensor([5.0, 0.4]), 1)
    boxes = torch.zeros(4, 3, 10)
    boxes[..., 0], boxes[..., 1] = 30.0, 15.0  # far to the side
    boxes[..., 3:6], boxes[..., 7] = 4.0, 1.0
    motion = boxes[:, :, None, None, :2].expand(4, 3, 6, 12, 2).clone()
    out = collision_checked_plan(plan, boxes, torch.ones(4, 3), motion, torch.zeros(4, 3, 6), 0.3)
    assert torch.equal(out, plan)
    # one row gets a car in its path; the others stay bit-identical
    boxes[2, 0, :2] = plan[2, 3]
    motion[2, 0] = plan[2, 3]
    out = collision_checked_plan(plan, boxes, torch.ones(4, 3), motion, torch.zeros(4, 3, 6), 0.3)
    assert torch.equal(out[[0, 1, 3]], plan[[0, 1, 3]])
    assert not torch.equal(out[2], plan[2])


def test_the_model_applies_the_check_at_inference_only(xs_model, xs_cfg):
    cfg = dataclasses.replace(xs_cfg, planner=dataclasses.replace(xs_cfg.planner, collision_check=True,
                                                                   collision_check_score=0.0))
    checked = PrismAD(cfg)
    checked.load_state_dict(xs_model.state_dict())
    checked.eval()
    inputs = make_inputs(xs_cfg, 3, seed=1)
    with torch.no_grad():
        ref, _, _ = xs_model(inputs, xs_model.initial_state(3))
        out, _, _ = checked(inputs, checked.initial_state(3))
        # training mode (the router's noise drawn alike for both): the raw plan
        checked.train()
        torch.manual_seed(5)
        train_out, _, _ = checked(inputs, checked.initial_state(3))
        xs_model.train()
        try:
            torch.manual_seed(5)
            train_ref, _, _ = xs_model(inputs, xs_model.initial_state(3))
        finally:
            xs_model.eval()
    expected = collision_checked_plan(ref["plan"], ref["agent_boxes"], ref["agent_scores"],
                                      ref["agent_motion"], ref["agent_motion_scores"], 0.0)
    assert torch.allclose(out["plan"], expected, atol=1e-6)
    for k in ref:
        if k != "plan":
            assert torch.equal(out[k], ref[k]), k
    assert torch.equal(train_out["plan"], train_ref["plan"])
    assert not torch.allclose(out["plan"], ref["plan"])  # the case retimes a plan


class _Check(torch.nn.Module):
    def forward(self, plan, boxes, scores, motion, motion_scores):
        return collision_checked_plan(plan, boxes, scores, motion, motion_scores, 0.3)


def test_onnx_runtime_gives_the_same_checked_plans(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    g = torch.Generator().manual_seed(3)
    b, a = 32, 3
    plan = torch.cumsum(torch.rand(b, 6, 2, generator=g) * torch.tensor([6.0, 1.0]) - torch.tensor([0, 0.5]), 1)
    boxes = torch.zeros(b, a, 10)
    boxes[..., :2] = torch.rand(b, a, 2, generator=g) * torch.tensor([40.0, 16.0]) - torch.tensor([2.0, 8.0])
    boxes[..., 3] = 4.0
    boxes[..., 4] = 1.9
    yaw = torch.rand(b, a, generator=g) * 6.28
    boxes[..., 6], boxes[..., 7] = yaw.sin(), yaw.cos()
    motion = boxes[:, :, None, None, :2] + torch.randn(b, a, 6, 12, 2, generator=g)
    ms = torch.randn(b, a, 6, generator=g)
    scores = torch.rand(b, a, generator=g)
    args = (plan, boxes, scores, motion, ms)
    expected = _Check()(*args)
    assert not torch.equal(expected, plan)  # the case exercises both branches
    assert (expected == plan).all(-1).all(-1).any()
    path = tmp_path / "check.onnx"
    names = ["plan", "boxes", "scores", "motion", "motion_scores"]
    torch.onnx.export(_Check(), args, str(path), dynamo=False, input_names=names, output_names=["out"],
                      dynamic_axes={n: {0: "B"} for n in names + ["out"]}, opset_version=17)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(None, {n: t.numpy() for n, t in zip(names, args)})[0]
    np.testing.assert_allclose(got, expected.numpy(), atol=1e-5)


def test_the_switch_at_load_and_its_errors(xs_checkpoint, tmp_path):
    from export.planners import load_planner
    from prismad.checkpoint import load_model
    from serving.config import ServingConfig
    from serving.service import load_planners

    assert not load_model(xs_checkpoint).cfg.planner.collision_check
    assert load_model(xs_checkpoint, collision_check=True).cfg.planner.collision_check
    on = load_planner(xs_checkpoint, "torch", 1, collision_check=True)
    off = load_planner(xs_checkpoint, "torch", 1)
    assert on.model.cfg.planner.collision_check and not off.model.cfg.planner.collision_check
    assert on.model_id == off.model_id + "-checked"
    onnx = tmp_path / "m.onnx"
    onnx.write_bytes(b"")
    with pytest.raises(ValueError, match="export"):
        load_planner(onnx, collision_check=True)
    with pytest.raises(ValueError, match="torch backend"):
        load_planners(ServingConfig(model=str(onnx), collision_check=True))


def test_closed_loop_cli_runs_the_checked_model(xs_checkpoint, tmp_path):
    import json

    from prismad.cli import main

    out = tmp_path / "cl.json"
    rc = main(["closed-loop", "--checkpoint", str(xs_checkpoint), "--scenarios", "stationary",
               "--scenes", "1", "--runs", "1", "--image-size", "64x36", "--threads", "1",
               "--top-k", "2", "--no-baselines", "--collision-check", "--json", str(out), "--quiet"])
    assert rc == 0
    data = json.loads(out.read_text())
    assert data["protocol"]["collision_check"] is True
    res = data["results"]["prismad_top2"]
    assert res["model_id"].endswith("-checked-top2") and res["label"].endswith("+ collision check")
