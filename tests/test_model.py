"""The PrismAD model against its references: dense vs sparse, batch vs singles, hand geometry."""

from __future__ import annotations

import math

import pytest
import torch

from prismad.config import get_config
from prismad.geometry import se2_matrix
from prismad.interface import empty_state, output_specs, state_specs
from prismad.model.perception import warp_boxes, warp_polylines
from prismad.model.prismad import PrismAD
from prismad.model.router import gate, top_k_active
from tests.conftest import make_inputs


def run(model, inputs, state=None, execution="sparse"):
    state = model.initial_state(inputs["images"].shape[0]) if state is None else state
    with torch.no_grad():
        return model(inputs, state, execution=execution)


def assert_outputs_close(a: dict, b: dict, atol=1e-5, rtol=0.0):
    assert a.keys() == b.keys()
    for k in a:
        if a[k].dtype in (torch.bool, torch.long):
            assert torch.equal(a[k], b[k]), k
        else:
            # rtol is relative to the tensor's largest magnitude (float32 round-off scale)
            diff = (a[k] - b[k]).abs().max().item()
            assert diff <= atol + rtol * b[k].abs().max().item(), f"{k}: max abs diff {diff}"


def test_output_and_state_shapes_match_the_interface(xs_model, xs_cfg):
    inputs = make_inputs(xs_cfg, 2)
    out, new_state, _ = run(xs_model, inputs)
    for spec in output_specs(xs_cfg):
        spec.check(out[spec.name], batch=2)
    for spec in state_specs(xs_cfg):
        spec.check(new_state[spec.name], batch=2)
    assert bool(new_state["valid"].all())


@pytest.mark.parametrize("k", [1, 2, 3])
def test_sparse_equals_dense_for_each_k(xs_model, xs_cfg, k):
    inputs = make_inputs(xs_cfg, 6, seed=k, top_k=[k] * 6)
    sparse, s_state, _ = run(xs_model, inputs, execution="sparse")
    rows = list(xs_model.expert_rows)
    dense, d_state, _ = run(xs_model, inputs, execution="dense")
    assert_outputs_close(sparse, dense)
    assert_outputs_close(s_state, d_state)
    assert xs_model.expert_rows == [6, 6, 6]  # dense really ran everything
    executed = sparse["expert_active"].sum(0).tolist()
    assert rows == executed  # each expert got exactly the rows that activate it
    if k == 1:
        assert rows == [6, 0, 0]
    if k == 3:
        assert rows == [6, 6, 6]


def test_sparse_equals_dense_for_mixed_k_and_masks(xs_model, xs_cfg):
    top_k = [1, 2, 3, 2, 3, 3, 2, 1]
    masks = [[1, 1, 1], [1, 1, 1], [1, 1, 1], [1, 0, 1], [1, 1, 0], [1, 0, 0], [1, 1, 0], [1, 0, 1]]
    inputs = make_inputs(xs_cfg, 8, seed=7, top_k=top_k, expert_mask=masks)
    sparse, _, _ = run(xs_model, inputs)
    rows = list(xs_model.expert_rows)
    dense, _, _ = run(xs_model, inputs, execution="dense")
    assert_outputs_close(sparse, dense)
    active = sparse["expert_active"]
    mask = torch.tensor(masks, dtype=torch.bool)
    assert not bool((active & ~mask).any())  # nothing outside the mask runs
    assert rows == active.sum(0).tolist()
    # K clamped to the allowed experts: row 5 (mask interaction only, K=3) runs one expert.
    assert active[5].tolist() == [True, False, False]
    assert rows[1] < 8 and rows[2] < 8


def test_a_row_does_not_depend_on_its_batch(xs_model, xs_cfg):
    inputs = make_inputs(xs_cfg, 4, seed=3, top_k=[1, 2, 3, 2])
    batched, _, _ = run(xs_model, inputs)
    for i in range(4):
        single = {k: v[i: i + 1] for k, v in inputs.items()}
        out, _, _ = run(xs_model, single)
        # different batch sizes take different matmul blockings: float32 round-off only
        assert_outputs_close({k: v[i: i + 1] for k, v in batched.items()}, out, rtol=1e-5)


def test_routing_weights_and_rules():
    logits = torch.tensor([[0.0, 2.0, 1.0], [0.0, 1.0, 1.0], [5.0, -1.0, 3.0], [0.0, 1.0, 2.0]])
    top_k = torch.tensor([2, 2, 3, 1])
    mask = torch.ones(4, 3, dtype=torch.bool)
    active = top_k_active(logits, top_k, mask)
    assert active.tolist() == [
        [True, True, False],  # geometry beats intent
        [True, True, False],  # tie: the earlier expert (geometry) wins
        [True, True, True],
        [True, False, False],  # top-1 is interaction-only by construction
    ]
    w = gate(logits, active)
    assert torch.all(w[~active] == 0.0)  # exactly zero, not small
    assert torch.allclose(w.sum(1), torch.ones(4))
    # a mask restricts the choice: geometry excluded -> intent is the second expert
    masked = top_k_active(logits[:1], torch.tensor([2]), torch.tensor([[True, False, True]]))
    assert masked.tolist() == [[True, False, True]]


@pytest.mark.parametrize(
    "top_k, mask, message",
    [
        ([0], [[1, 1, 1]], "top_k must be 1, 2 or 3"),
        ([4], [[1, 1, 1]], "top_k must be 1, 2 or 3"),
        ([2], [[0, 1, 1]], "must keep the interaction expert"),
        ([2], [[0, 0, 0]], "allows no expert"),
    ],
)
def test_routing_input_errors(xs_model, xs_cfg, top_k, mask, message):
    inputs = make_inputs(xs_cfg, 1, top_k=top_k, expert_mask=mask)
    with pytest.raises(ValueError, match=message):
        run(xs_model, inputs)


def test_router_noise_only_in_training(xs_cfg):
    torch.manual_seed(1)
    model = PrismAD(xs_cfg)
    inputs = make_inputs(xs_cfg, 2)
    model.eval()
    a = run(model, inputs)[2]["router_logits"]
    b = run(model, inputs)[2]["router_logits"]
    assert torch.equal(a, b)
    model.train()
    c = run(model, inputs)[2]["router_logits"]
    d = run(model, inputs)[2]["router_logits"]
    assert not torch.equal(c, d)


def test_stage3_trains_only_the_router(xs_cfg):
    torch.manual_seed(2)
    model = PrismAD(xs_cfg)
    model.set_stage(3)
    model.train()
    inputs = make_inputs(xs_cfg, 3, top_k=[2, 3, 2])
    bn = model.encoder.backbone.bn1
    bn_before = (bn.running_mean.clone(), bn.running_var.clone())
    with torch.no_grad():
        before, _, aux0 = model(inputs, model.initial_state(3))
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    out, _, aux = model(inputs, model.initial_state(3))
    loss = (out["plan_modes"] - 1.0).square().mean() + out["agent_motion"].square().mean()
    loss.backward()
    for name, p in model.named_parameters():
        if name.startswith("router."):
            assert p.requires_grad
        else:
            assert p.grad is None, name
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.router.parameters())
    opt.step()
    with torch.no_grad():
        _, _, aux1 = model(inputs, model.initial_state(3))
    assert torch.equal(aux0["det"]["feature"], aux1["det"]["feature"])
    assert torch.equal(aux0["ego_token"], aux1["ego_token"])
    assert torch.equal(bn.running_mean, bn_before[0]) and torch.equal(bn.running_var, bn_before[1])


def test_stage2_runs_every_expert_with_its_own_outputs(xs_cfg):
    torch.manual_seed(3)
    model = PrismAD(xs_cfg).eval()
    model.set_stage(2)
    out, _, aux = run(model, make_inputs(xs_cfg, 2, top_k=[1, 1]))
    assert model.expert_rows == [2, 2, 2]
    assert aux["router_logits"] is None
    assert all(o is not None and o["plan"].shape[0] == 2 for o in aux["experts"])
    assert all(p.requires_grad for p in model.experts.parameters())
    assert all(p.requires_grad for p in model.det_head.parameters())
    assert not any(p.requires_grad for p in model.router.parameters())  # unused in stage 2


def test_invalid_state_is_ignored_even_if_nan(xs_model, xs_cfg):
    inputs = make_inputs(xs_cfg, 2, seed=5, top_k=[2, 3])
    clean, clean_state, _ = run(xs_model, inputs)
    nan_state = {k: (torch.full_like(v, float("nan")) if v.is_floating_point() else v)
                 for k, v in clean_state.items()}
    nan_state["valid"] = torch.zeros(2, dtype=torch.bool)
    nan_state["agent_hist_mask"] = torch.ones_like(nan_state["agent_hist_mask"])
    out, new_state, _ = run(xs_model, inputs, nan_state)
    assert_outputs_close(clean, out, atol=0.0)
    assert all(not torch.isnan(v).any() for v in new_state.values() if v.is_floating_point())


def test_state_changes_the_next_frame(xs_model, xs_cfg):
    inputs = make_inputs(xs_cfg, 1, seed=6)
    first, state, _ = run(xs_model, inputs)
    second, _, _ = run(xs_model, inputs, state)
    assert not torch.allclose(first["plan_modes"], second["plan_modes"])


def test_anchor_warp_matches_hand_computed_ego_motion():
    # A box at (10, 2, 0.5) heading +x at 2 m/s; after dt = 0.5 s it is at (11, 2) in the
    # previous ego frame. The ego moved 5 m forward and turned 90° left, so in the new frame
    # the point (11, 2) is (2 - 0, -(11 - 5)) = (2, -6), heading -90°, velocity (0, -2).
    prev = torch.eye(4, dtype=torch.float64)
    cur = torch.tensor(se2_matrix(5.0, 0.0, math.pi / 2))
    prev2cur = (torch.linalg.inv(cur) @ prev).float()[None]
    box = torch.tensor([[[10.0, 2.0, 0.5, 1.5, 0.6, 0.4, 0.0, 1.0, 2.0, 0.0, 0.0]]])
    out = warp_boxes(box, prev2cur, torch.tensor([0.5]))[0, 0]
    assert torch.allclose(out[0:3], torch.tensor([2.0, -6.0, 0.5]), atol=1e-5)
    assert torch.allclose(out[3:6], box[0, 0, 3:6])
    assert torch.allclose(out[6:8], torch.tensor([-1.0, 0.0]), atol=1e-5)  # sin, cos of -90°
    assert torch.allclose(out[8:11], torch.tensor([0.0, -2.0, 0.0]), atol=1e-5)
    line = torch.tensor([[[6.0, 1.0, 7.0, 1.0]]])
    assert torch.allclose(warp_polylines(line, prev2cur), torch.tensor([[[1.0, -1.0, 1.0, -2.0]]]), atol=1e-5)


def test_carried_instances_enter_the_next_frame_warped(xs_model, xs_cfg):
    inputs = make_inputs(xs_cfg, 1, seed=8)
    _, state, _ = run(xs_model, inputs)
    moved = dict(inputs, ego2world=torch.tensor(se2_matrix(3.0, 1.0, 0.3), dtype=torch.float32)[None])
    seen = {}
    hook = xs_model.det_head.layers[1].register_forward_pre_hook(lambda m, args: seen.update(anchor=args[1]))
    try:
        run(xs_model, moved, state)
    finally:
        hook.remove()
    prev2cur = torch.linalg.solve(moved["ego2world"], state["ego2world"])
    expected = warp_boxes(state["det_anchor"], prev2cur, moved["dt"])
    nt = xs_cfg.detection.num_temporal
    assert torch.allclose(seen["anchor"][:, :nt], expected, atol=1e-5)


def test_paper_config_on_meta_device():
    cfg = get_config("paper")
    with torch.device("meta"):
        model = PrismAD(cfg)
    total = sum(p.numel() for p in model.parameters())
    per_expert = sum(p.numel() for p in model.experts[0].parameters())
    assert all(sum(p.numel() for p in e.parameters()) == per_expert for e in model.experts)
    assert sum(p.numel() for p in model.encoder.backbone.parameters()) == 23_508_032
    assert 60e6 < total < 130e6
    assert empty_state(cfg, 1)["det_feat"].shape == (1, 600, 256)


def test_stage1_base_planner_then_experts_start_from_it(xs_cfg):
    torch.manual_seed(4)
    model = PrismAD(xs_cfg, with_base_planner=True).eval()
    model.set_stage(1)
    inputs = make_inputs(xs_cfg, 2)
    out, _, aux = run(model, inputs)
    assert len(aux["experts"]) == 1 and model.expert_rows == [0, 0, 0]
    assert out["route_plan"].tolist() == [[1.0, 0.0, 0.0]] * 2
    model.init_experts_from_base()
    assert model.base_planner is None
    base = aux["experts"][0]
    model.set_stage(2)
    _, _, aux2 = run(model, inputs)
    # the three experts start as copies of the base planner but read different groups
    assert not torch.allclose(aux2["experts"][0]["plan"], aux2["experts"][1]["plan"])
    assert base["plan"].shape == aux2["experts"][0]["plan"].shape
