"""The ego's motion history (``planner.ego_motion_history``, docs/ARCHITECTURE.md "Ego motion
history"): what the state carries against hand-computed poses, what the ego query reads of it,
which stage trains it, and that configs without it are unchanged."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from prismad.config import ModelConfig, get_config
from prismad.geometry import se2_matrix
from prismad.interface import state_specs
from prismad.model.prismad import PrismAD, plan_step_from
from tests.conftest import make_inputs
from tests.test_model import fake_perception


def _with_history(cfg: ModelConfig, h: int) -> ModelConfig:
    return dataclasses.replace(cfg, planner=dataclasses.replace(cfg.planner, ego_motion_history=h))


@pytest.fixture(scope="module")
def h3_model(xs_cfg):
    torch.manual_seed(1)
    model = PrismAD(_with_history(xs_cfg, 3), with_base_planner=True)
    model.set_stage(1)
    return model.eval()


def _pose(x: float, y: float, yaw: float) -> torch.Tensor:
    return torch.tensor(se2_matrix(x, y, yaw), dtype=torch.float32)


def test_state_holds_each_interval_motion_against_hand_computed_poses(h3_model):
    cfg = h3_model.cfg
    # frame 0 at the origin; frame 1 (0.5 s later) at (3, 4), turned 0.1 rad left; frame 2
    # (0.4 s later) 2 m further along the new heading and turned another 0.2 rad
    yaw1, yaw2 = 0.1, 0.3
    poses = [_pose(0.0, 0.0, 0.0), _pose(3.0, 4.0, yaw1),
             _pose(3.0 + 2.0 * math.cos(yaw1), 4.0 + 2.0 * math.sin(yaw1), yaw2)]
    dts = [0.5, 0.5, 0.4]
    state = h3_model.initial_state(1)
    rows = []
    for pose, dt in zip(poses, dts):
        inputs = make_inputs(cfg, 1, seed=3)
        inputs["ego2world"], inputs["dt"] = pose[None], torch.tensor([dt])
        with torch.no_grad():
            _, state, aux = h3_model(inputs, state)
        assert torch.equal(aux["ego_motion"], state["ego_motion"])
        rows.append(state["ego_motion"][0].clone())
    assert rows[0].shape == (cfg.ego_motion_rows, 4) == (3, 4)
    # the first frame has no previous one: every row zero, flag 0
    assert torch.equal(rows[0], torch.zeros(3, 4))
    # the first interval, in frame 0's axes: (3, 4) m in 0.5 s, sin(0.1) per 0.5 s
    first = torch.tensor([6.0, 8.0, math.sin(yaw1) / 0.5, 1.0])
    torch.testing.assert_close(rows[1][-1], first, atol=1e-5, rtol=0)
    assert torch.equal(rows[1][:2], torch.zeros(2, 4))
    # the second, in frame 1's axes: 2 m straight ahead in 0.4 s, sin(0.2) per 0.4 s; the
    # first moved up one row
    second = torch.tensor([5.0, 0.0, math.sin(yaw2 - yaw1) / 0.4, 1.0])
    torch.testing.assert_close(rows[2][-1], second, atol=1e-5, rtol=0)
    torch.testing.assert_close(rows[2][-2], first, atol=1e-5, rtol=0)
    assert torch.equal(rows[2][0], torch.zeros(4))


def test_a_new_sequence_forgets_the_motion_history(h3_model):
    cfg = h3_model.cfg
    inputs = make_inputs(cfg, 1, seed=4)
    state = h3_model.initial_state(1)
    state["ego_motion"] = torch.full_like(state["ego_motion"], float("nan"))  # valid is False
    with torch.no_grad():
        out, new_state, _ = h3_model(inputs, state)
        clean, _, _ = h3_model(inputs, h3_model.initial_state(1))
    assert torch.equal(new_state["ego_motion"], torch.zeros(1, 3, 4))
    assert torch.equal(out["plan"], clean["plan"])


def test_the_ego_query_reads_the_last_h_intervals_only(xs_cfg):
    cfg = _with_history(xs_cfg, 2)
    torch.manual_seed(2)
    model = PrismAD(cfg, with_base_planner=True)
    model.set_stage(1)
    model.eval()
    p = fake_perception(cfg, 2, seed=7)
    assert p["ego_motion"].shape == (2, 2, 4)
    args = (torch.tensor([0, 2]), torch.zeros(2, 10), torch.full((2,), 3), torch.ones(2, 3, dtype=torch.bool))
    with torch.no_grad():
        base = plan_step_from(model, p, *args).fused["plan"]
        for row in (0, 1):  # each of the two intervals changes the plan
            moved = {**p, "ego_motion": p["ego_motion"].clone()}
            moved["ego_motion"][:, row, 0] += 3.0
            assert not torch.allclose(plan_step_from(model, moved, *args).fused["plan"], base)
    # without a history the ego query is perception's token itself, whatever the motion rows say
    plain = PrismAD(xs_cfg, with_base_planner=True)
    plain.set_stage(1)
    token = torch.randn(2, 1, xs_cfg.embed_dims)
    assert plain.partition.ego_query(token, torch.randn(2, 1, 4)) is token


def test_stage1_trains_the_motion_encoder_and_later_stages_do_not(xs_cfg):
    model = PrismAD(_with_history(xs_cfg, 2), with_base_planner=True)
    fc = model.partition.ego_motion_fc
    model.set_stage(1)
    assert all(q.requires_grad for q in fc.parameters())
    model.init_experts_from_base()
    for stage in (2, 3):
        model.set_stage(stage)
        assert not any(q.requires_grad for q in fc.parameters())
    # and it is planner-side: not cached with perception
    assert all(fc is not m and fc not in list(m.modules()) for m in model.perception_modules())


def test_configs_without_it_keep_their_shapes_and_weights(xs_cfg):
    assert xs_cfg.planner.ego_motion_history == 0 and xs_cfg.ego_motion_rows == 1
    spec = {s.name: s for s in state_specs(xs_cfg)}["ego_motion"]
    assert spec.shape == ("B", 1, 4)
    assert not any("ego_motion_fc" in k for k in PrismAD(xs_cfg).state_dict())
    # a config saved before the field existed reads as 0
    data = xs_cfg.to_dict()
    del data["planner"]["ego_motion_history"]
    assert ModelConfig.from_dict(data).planner.ego_motion_history == 0
    h4 = get_config("configs/tiny_no_ego_status.json")
    assert h4.planner.ego_motion_history == 4 and {s.name: s for s in state_specs(h4)}["ego_motion"].shape[1] == 4


@pytest.mark.parametrize("h", [-1, 17])
def test_out_of_range_history_is_an_error(xs_cfg, h):
    with pytest.raises(ValueError, match="ego_motion_history"):
        _with_history(xs_cfg, h).validate()


def test_onnx_export_carries_the_motion_history_like_pytorch(xs_cfg, tmp_path):
    """A model with h = 2 exported to ONNX: over three frames of moving poses its plans and its
    state (the motion rows included) equal PyTorch's."""
    pytest.importorskip("onnxruntime")
    from export.onnx_export import export_checkpoint
    from export.ort_planner import OrtPlanner
    from prismad.checkpoint import save_checkpoint
    from prismad.planner import TorchPlanner
    from tests.test_export import assert_close, np_batch

    torch.manual_seed(3)
    model = PrismAD(_with_history(xs_cfg, 2)).eval()
    with torch.no_grad():  # a motion encoder strong enough to move the plans
        for q in model.partition.ego_motion_fc.parameters():
            q.mul_(4.0)
    ckpt = save_checkpoint(model, tmp_path / "h2")
    onnx_path = export_checkpoint(ckpt, tmp_path / "h2.onnx")["path"]
    ort, ref = OrtPlanner(onnx_path, cache=False, threads=1), TorchPlanner.from_checkpoint(ckpt)
    b = 2
    state_t, state_o = ref.initial_state(b), ort.initial_state(b)
    assert state_o["ego_motion"].shape == (b, 2, 4)
    for frame in range(3):
        inputs = np_batch(model.cfg, b, seed=20 + frame)
        inputs["ego2world"] = np.broadcast_to(se2_matrix(4.0 * frame + 0.5 * frame ** 2, 0.0, 0.05 * frame),
                                              (b, 4, 4)).astype(np.float32).copy()
        want, state_t = ref.plan(inputs, state_t)
        got, state_o = ort.plan(inputs, state_o)
        assert_close(want, got, f"frame {frame}: ")
        np.testing.assert_allclose(state_o["ego_motion"], state_t["ego_motion"], atol=1e-4)
    # the last two intervals, oldest first: 4.5 m straight ahead, then 5.5 m along x seen from
    # frame 1 (turned 0.05 rad), each in 0.5 s
    np.testing.assert_allclose(state_o["ego_motion"][0, :, 0], [9.0, 11.0 * math.cos(0.05)], atol=1e-3)
