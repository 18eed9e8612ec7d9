"""The PrismAD model against its references: dense vs sparse, batch vs singles, hand geometry."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from prismad.parameters import parameter_report
from prismad.config import BOX_DIM, EGO_MOTION_DIM, EGO_STATUS_DIM, get_config
from prismad.geometry import se2_matrix
from prismad.interface import empty_state, output_specs, state_specs
from prismad.model.fusion import select_command
from prismad.model.perception import warp_boxes, warp_polylines
from prismad.model.prismad import PrismAD, plan_step_from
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


def fake_perception(cfg, batch: int, seed: int = 0) -> dict:
    """Random perception outputs and history in the model's shapes (``PERCEPTION_KEYS``), for
    :func:`plan_step_from`: the planning step without images (milliseconds on ``xs``).
    Confidences are distinct, so every top-k is unambiguous."""
    g = torch.Generator().manual_seed(seed)
    d, q = cfg.embed_dims, cfg.planner.queue_length
    n, nm, nt = cfg.detection.num_anchors, cfg.map.num_anchors, cfg.detection.num_temporal

    def rnd(*shape):
        return torch.randn(*shape, generator=g)

    def conf(k):
        return torch.stack([torch.randperm(k, generator=g) for _ in range(batch)]).float() / k

    return {
        "det_feature": rnd(batch, n, d), "det_embed": rnd(batch, n, d), "det_conf": conf(n),
        "det_anchor": rnd(batch, n, BOX_DIM), "det_logits": rnd(batch, n, cfg.num_det_classes),
        "det_slot": torch.randint(-1, nt, (batch, n), generator=g),
        "map_feature": rnd(batch, nm, d), "map_embed": rnd(batch, nm, d), "map_conf": conf(nm),
        "ego_token": rnd(batch, 1, d),
        "agent_hist": rnd(batch, q, nt, d), "agent_hist_mask": torch.rand(batch, q, nt, generator=g) < 0.7,
        "ego_hist": rnd(batch, q, d), "ego_hist_mask": torch.rand(batch, q, generator=g) < 0.7,
        "ego_motion": rnd(batch, cfg.ego_motion_rows, EGO_MOTION_DIM),
    }


def independent_fusion(logits, per_expert, command, top_k, expert_mask) -> dict:
    """The routed outputs by the paper's rules, written apart from the model's gate / fusion
    code: the interaction expert plus the K - 1 highest-logit allowed others (a tie goes to
    geometry), softmax over those as exp / sum, M = sum_e w_e M_e, mode probabilities
    sum_e w_e softmax(score_e), then the command's modes and the most probable one."""
    b = logits.shape[0]
    weights, active = [], torch.zeros(b, 3, dtype=torch.bool)
    for head in range(2):
        z = logits[:, 3 * head:3 * head + 3].double()
        w = torch.zeros(b, 3, dtype=torch.float64)
        for r in range(b):
            others = sorted((e for e in (1, 2) if expert_mask[r, e]), key=lambda e: -float(z[r, e]))
            chosen = [0] + others[:int(top_k[r]) - 1]
            ex = torch.exp(z[r, chosen] - z[r, chosen].max())
            w[r, chosen] = ex / ex.sum()
            active[r, chosen] = True
        weights.append(w)
    wm, wp = weights

    def probs(score):
        ex = torch.exp(score.double() - score.double().amax(-1, keepdim=True))
        return ex / ex.sum(-1, keepdim=True)

    def wsum(w, values):
        return sum(w[:, e].view(-1, *[1] * (v.dim() - 1)) * v.double() for e, v in enumerate(values))

    motion = wsum(wm, [o["motion"] for o in per_expert])
    motion_prob = wsum(wm, [probs(o["motion_score"]) for o in per_expert])
    plan = wsum(wp, [o["plan"] for o in per_expert])
    plan_prob = wsum(wp, [probs(o["plan_score"]) for o in per_expert])
    rows = torch.arange(b)
    modes, prob = plan[rows, command], plan_prob[rows, command]
    return {
        "plan": modes[rows, prob.argmax(-1)].float(), "plan_modes": modes.float(), "plan_mode_scores": prob.float(),
        "agent_motion": motion.float(), "agent_motion_scores": motion_prob.float(),
        "route_motion": wm.float(), "route_plan": wp.float(), "expert_active": active,
    }


def test_output_and_state_shapes_match_the_interface(xs_model, xs_cfg):
    inputs = make_inputs(xs_cfg, 2)
    out, new_state, _ = run(xs_model, inputs)
    for spec in output_specs(xs_cfg):
        spec.check(out[spec.name], batch=2)
    for spec in state_specs(xs_cfg):
        spec.check(new_state[spec.name], batch=2)
    assert bool(new_state["valid"].all())


def sparse_equals_dense_at_k(model, cfg, k: int) -> None:
    """Six rows at top-K ``k``: sparse and dense agree (outputs and state), both match the
    paper's fusion formulas on the dense path's per-expert outputs (``independent_fusion``),
    dense ran every expert on every row and sparse each expert on exactly its rows."""
    inputs = make_inputs(cfg, 6, seed=k, top_k=[k] * 6)
    sparse, s_state, s_aux = run(model, inputs, execution="sparse")
    rows = list(s_aux["expert_rows"])
    dense, d_state, aux = run(model, inputs, execution="dense")
    assert_outputs_close(sparse, dense)
    assert_outputs_close(s_state, d_state)
    ref = independent_fusion(aux["router_logits"], aux["experts"], inputs["command"], inputs["top_k"],
                             inputs["expert_mask"])
    assert_outputs_close({key: sparse[key] for key in ref}, ref)
    assert aux["expert_rows"] == [6, 6, 6]  # dense really ran everything
    assert rows == sparse["expert_active"].sum(0).tolist()  # each expert: exactly its rows
    if k == 1:
        assert rows == [6, 0, 0]
    if k == 3:
        assert rows == [6, 6, 6]


@pytest.mark.parametrize("k", [1, 2, 3])
def test_sparse_equals_dense_for_each_k(xs_model, xs_cfg, k):
    sparse_equals_dense_at_k(xs_model, xs_cfg, k)


MIXED_TOP_K = [1, 2, 3, 2, 3, 3, 2, 1]
MIXED_MASKS = [[1, 1, 1], [1, 1, 1], [1, 1, 1], [1, 0, 1], [1, 1, 0], [1, 0, 0], [1, 1, 0], [1, 0, 1]]


def sparse_equals_dense_on_mixed_routing(model, cfg):
    """A batch of mixed top-K and masks run sparse and dense: the outputs agree, and each
    expert processed exactly the rows that activate it (geometry and intent fewer than all).
    Returns (inputs, sparse outputs, dense aux) for further checks."""
    inputs = make_inputs(cfg, 8, seed=7, top_k=MIXED_TOP_K, expert_mask=MIXED_MASKS)
    sparse, _, s_aux = run(model, inputs)
    dense, _, aux = run(model, inputs, execution="dense")
    assert_outputs_close(sparse, dense)
    rows = list(s_aux["expert_rows"])
    assert rows == sparse["expert_active"].sum(0).tolist() and rows[1] < 8 and rows[2] < 8
    return inputs, sparse, aux


def test_sparse_equals_dense_for_mixed_k_and_masks(xs_model, xs_cfg):
    inputs, sparse, aux = sparse_equals_dense_on_mixed_routing(xs_model, xs_cfg)
    ref = independent_fusion(aux["router_logits"], aux["experts"], inputs["command"], inputs["top_k"],
                             inputs["expert_mask"])
    assert_outputs_close({k: sparse[k] for k in ref}, ref)
    active = sparse["expert_active"]
    mask = torch.tensor(MIXED_MASKS, dtype=torch.bool)
    assert not bool((active & ~mask).any())  # nothing outside the mask runs
    # K clamped to the allowed experts: row 5 (mask interaction only, K=3) runs one expert.
    assert active[5].tolist() == [True, False, False]


def test_a_row_does_not_depend_on_its_batch(xs_model, xs_cfg):
    inputs = make_inputs(xs_cfg, 4, seed=3, top_k=[1, 2, 3, 2])
    batched, _, _ = run(xs_model, inputs)
    for i in range(4):
        single = {k: v[i: i + 1] for k, v in inputs.items()}
        out, _, _ = run(xs_model, single)
        # different batch sizes take different matmul blockings: float32 round-off only
        assert_outputs_close({k: v[i: i + 1] for k, v in batched.items()}, out, rtol=1e-5)


def test_routing_weights_and_rules():
    logits = torch.tensor([
        [0.0, 2.0, 1.0],
        [0.0, 1.0, 1.0],
        [5.0, -1.0, 3.0],
        [0.0, 1.0, 2.0],
        [0.0, 1.0, 2.0],
        [0.5, -1.5, 2.0],
        [0.5, -1.5, 2.0],
    ])
    top_k = torch.tensor([2, 2, 3, 1, 2, 3, 2])
    mask = torch.tensor([[1, 1, 1]] * 5 + [[1, 0, 1], [1, 1, 0]], dtype=torch.bool)
    active = top_k_active(logits, top_k, mask)
    assert active.tolist() == [
        [True, True, False],  # geometry beats intent
        [True, True, False],  # tie: the earlier expert (geometry) wins
        [True, True, True],
        [True, False, False],  # top-1 is interaction-only by construction
        [True, False, True],  # intent beats geometry
        [True, False, True],  # K = 3 clamped to the two allowed experts
        [True, True, False],  # the mask decides, even against the logits
    ]
    # softmax over the active experts, by hand: two experts with logit gap g get
    # 1 / (1 + e^g) and e^g / (1 + e^g); [5, -1, 3] -> e^z / (e^5 + e^-1 + e^3)
    s2, s1, s15 = 1 / (1 + math.exp(-2.0)), 1 / (1 + math.exp(-1.0)), 1 / (1 + math.exp(-1.5))
    expected = torch.tensor([
        [1 - s2, s2, 0.0],  # 0.1192, 0.8808
        [1 - s1, s1, 0.0],  # 0.2689, 0.7311
        [0.8788782427, 0.0021785214, 0.1189432359],
        [1.0, 0.0, 0.0],
        [1 - s2, 0.0, s2],
        [1 - s15, 0.0, s15],  # 0.1824, 0.8176
        [s2, 1 - s2, 0.0],
    ])
    w = gate(logits, active)
    assert torch.allclose(w, expected, atol=1e-6, rtol=0.0)
    assert torch.all(w[~active] == 0.0)  # exactly zero, not small


def test_fusion_of_hand_made_experts_for_both_executions(xs_cfg):
    """Fixed router logits and experts with hand-set outputs: the routing weights, the fused
    trajectories and mode probabilities, and the chosen plan, against values worked out by
    hand (not with the model's gate or fusion code), sparse and dense alike."""
    modes = xs_cfg.planner.plan_modes
    assert modes == 6 and xs_cfg.planner.motion_modes == 6
    # logits: motion log(2, 1, 6), planning log(1, 3, 2) -> softmax = the numbers normalised
    logits = torch.tensor([2.0, 1.0, 6.0, 1.0, 3.0, 2.0]).log()
    plan_p = [[0.9, 0.02, 0.02, 0.02, 0.02, 0.02],  # interaction: mode 0
              [0.3, 0.35, 0.05, 0.1, 0.1, 0.1],  # geometry: mode 1
              [0.02, 0.02, 0.02, 0.02, 0.02, 0.9]]  # intent: mode 5
    motion_p = [[0.5, 0.1, 0.1, 0.1, 0.1, 0.1], [0.1, 0.5, 0.1, 0.1, 0.1, 0.1], [0.1, 0.1, 0.1, 0.1, 0.1, 0.5]]

    class Router(nn.Module):
        def forward(self, ego_token, *_):
            return logits.expand(ego_token.shape[0], 6).clone(), None

    class Expert(nn.Module):
        """Expert e (0, 1, 2) on a row tagged t: motion x = e + 1 + 100 t, y = -(e + 1); plan
        x = 10 (e + 1) + mode + 100 t, y = -(e + 1)(command + 1); the scores above."""

        def __init__(self, e):
            super().__init__()
            self.e, self.tags = e, []

        def forward(self, x):
            tag = x["ego_feat"][:, 0, 0]
            self.tags += tag.tolist()
            r, a, m, s, _ = x["motion_anchor"].shape
            c = x["plan_anchor"].shape[0]
            e1 = self.e + 1
            motion = torch.stack([(e1 + 100 * tag).view(r, 1, 1, 1).expand(r, a, m, s),
                                  torch.full((r, a, m, s), -float(e1))], -1)
            plan_x = 10 * e1 + torch.arange(modes).view(1, 1, modes, 1) + 100 * tag.view(r, 1, 1, 1)
            plan_y = -e1 * (torch.arange(c) + 1.0).view(1, c, 1, 1)
            s_plan = x["plan_anchor"].shape[2]
            plan = torch.stack([plan_x.expand(r, c, modes, s_plan), plan_y.expand(r, c, modes, s_plan)], -1)
            return {"motion": motion, "motion_score": torch.tensor(motion_p[self.e]).log().expand(r, a, m),
                    "plan": plan, "plan_score": torch.tensor(plan_p[self.e]).log().expand(r, c, modes),
                    "ego_status": torch.zeros(r, EGO_STATUS_DIM), "ego_feat": torch.zeros(r, xs_cfg.embed_dims)}

    # rows: K = 2; K = 3; K = 1; K = 3 with geometry masked out
    top_k = torch.tensor([2, 3, 1, 3])
    mask = torch.tensor([[1, 1, 1], [1, 1, 1], [1, 1, 1], [1, 0, 1]], dtype=torch.bool)
    command = torch.tensor([2, 0, 1, 2])
    wm = torch.tensor([[2 / 8, 0, 6 / 8], [2 / 9, 1 / 9, 6 / 9], [1, 0, 0], [2 / 8, 0, 6 / 8]])
    wp = torch.tensor([[1 / 4, 3 / 4, 0], [1 / 6, 3 / 6, 2 / 6], [1, 0, 0], [1 / 3, 0, 2 / 3]])
    # fused plan-mode probabilities sum_e w_e p_e, worked out: row 0 0.25 p_int + 0.75 p_geo =
    # [0.45, 0.2675, 0.0425, 0.08, 0.08, 0.08] -> mode 0 (the heavier geometry expert alone: 1)
    fused_p0 = [0.45, 0.2675, 0.0425, 0.08, 0.08, 0.08]
    best = [0, 5, 0, 5]  # row 1: p_5 = 0.02/6 + 0.1/2 + 0.9/3 = 0.3533 > p_0 = 0.3067
    for execution in ("sparse", "dense"):
        torch.manual_seed(0)
        model = PrismAD(xs_cfg).eval()
        model.router = Router()
        model.experts = nn.ModuleList(Expert(e) for e in range(3))
        flat = fake_perception(xs_cfg, 4, seed=1)
        flat["ego_token"][:, 0, 0] = torch.arange(4.0)  # the row tag the experts read
        with torch.no_grad():
            step = plan_step_from(model, flat, command, torch.zeros(4, EGO_STATUS_DIM), top_k, mask, execution)
        fused = step.fused
        assert torch.allclose(step.route_motion, wm, atol=1e-6)
        assert torch.allclose(step.route_plan, wp, atol=1e-6)
        tag = torch.arange(4.0).view(4, 1, 1, 1)
        s_m = (wm * torch.tensor([1.0, 2.0, 3.0])).sum(1).view(4, 1, 1, 1)  # sum_e w_e (e + 1)
        s_p = (wp * torch.tensor([1.0, 2.0, 3.0])).sum(1).view(4, 1, 1, 1)
        assert torch.allclose(fused["motion"][..., 0], (s_m + 100 * tag).expand_as(fused["motion"][..., 0]))
        assert torch.allclose(fused["motion"][..., 1], (-s_m).expand_as(fused["motion"][..., 1]))
        exp_mp = wm @ torch.tensor(motion_p)  # [rows, modes]
        assert torch.allclose(fused["motion_prob"], exp_mp[:, None].expand_as(fused["motion_prob"]), atol=1e-6)
        exp_pp = wp @ torch.tensor(plan_p)
        assert torch.allclose(exp_pp[0], torch.tensor(fused_p0))
        assert torch.allclose(fused["plan_prob"], exp_pp[:, None].expand_as(fused["plan_prob"]), atol=1e-6)
        plan, plan_modes, prob = select_command(fused["plan"], fused["plan_prob"], command)
        assert prob.argmax(-1).tolist() == best
        for r in range(4):
            c, m = int(command[r]), best[r]
            sp = float(s_p[r])
            want = torch.tensor([10 * sp + m + 100 * r, -sp * (c + 1)]).expand_as(plan[r])
            assert torch.allclose(plan[r], want, atol=1e-4), (execution, r)
            assert torch.allclose(plan_modes[r, :, 0, 0], 10 * sp + torch.arange(6.0) + 100 * r, atol=1e-4)
        if execution == "sparse":  # each expert saw exactly the rows that activate it
            assert [ex.tags for ex in model.experts] == [[0, 1, 2, 3], [0, 1], [0, 1, 3]]
            assert step.expert_rows == [4, 2, 3]
        else:
            assert [ex.tags for ex in model.experts] == [[0, 1, 2, 3]] * 3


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
    assert aux["expert_rows"] == [2, 2, 2]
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
    report = parameter_report(cfg)  # the component breakdown (on the meta device)
    assert report["components"] == {
        # torchvision ResNet-50 (25,557,032) without its fc (2048 x 1000 + 1000)
        "backbone": 25_557_032 - 2_049_000,
        # FPN over C2..C5 to 256: 1x1 laterals (256+512+1024+2048) x 256 + 4 biases, 4 3x3 convs
        "neck": (256 + 512 + 1024 + 2048) * 256 + 4 * 256 + 4 * (256 * 256 * 9 + 256),
        "detection_head": 23_441_986,
        "map_head": 27_496_370,
        # the ego token's image MLP and its ego-motion MLP (4 -> 256, LayerNorm, 256 -> 256;
        # the paper config has no ego status), the command embedding
        "ego_and_intent_tokens": 132_864 + (4 * 256 + 256) + 2 * 256 + (256 * 256 + 256),
        "router": 465_164,
        "expert_interaction": 9_490_480,
        "expert_geometry": 9_490_480,
        "expert_intent": 9_490_480,
    }
    with torch.device("meta"):
        model = PrismAD(cfg)
    total = sum(p.numel() for p in model.parameters())
    assert total == sum(report["components"].values()) == 106_927_824
    per_expert = sum(p.numel() for p in model.experts[0].parameters())
    shared = total - 3 * per_expert
    assert shared == 78_456_384
    # the README's table: 87.9M / 97.4M / 106.9M at top-1/2/3
    by_k = {k: shared + k * per_expert for k in (1, 2, 3)}
    assert by_k == {1: 87_946_864, 2: 97_437_344, 3: 106_927_824}
    assert {k: round(v / 1e6, 1) for k, v in by_k.items()} == {1: 87.9, 2: 97.4, 3: 106.9}
    assert report["active_by_top_k"] == {str(k): v for k, v in by_k.items()}
    assert empty_state(cfg, 1)["det_feat"].shape == (1, 600, 256)


def test_stage1_base_planner_then_experts_start_from_it(xs_cfg):
    torch.manual_seed(4)
    model = PrismAD(xs_cfg, with_base_planner=True).eval()
    model.set_stage(1)
    flat = fake_perception(xs_cfg, 2, seed=4)
    args = (torch.tensor([0, 2]), torch.randn(2, EGO_STATUS_DIM), torch.tensor([3, 3]),
            torch.ones(2, 3, dtype=torch.bool))
    with torch.no_grad():
        step = plan_step_from(model, flat, *args)
    assert len(step.per_expert) == 1 and step.expert_rows == [0, 0, 0]
    assert step.route_plan.tolist() == [[1.0, 0.0, 0.0]] * 2
    base = {k: v.clone() for k, v in model.base_planner.state_dict().items()}
    model.init_experts_from_base()
    assert model.base_planner is None
    for expert in model.experts:  # every expert is a copy of the base planner ...
        sd = expert.state_dict()
        assert sd.keys() == base.keys() and all(torch.equal(sd[k], base[k]) for k in base)
    # ... with its own storage
    ptrs = [p.data_ptr() for e in model.experts for p in e.parameters()]
    assert len(set(ptrs)) == len(ptrs)

    model.set_stage(2)
    model.train()
    step = plan_step_from(model, flat, *args)
    # the copies read different groups
    assert not torch.allclose(step.per_expert[0]["plan"], step.per_expert[1]["plan"])
    loss = sum(o[k].square().mean() for o in step.per_expert for k in ("motion", "plan", "plan_score"))
    opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.1)
    loss.backward()
    opt.step()
    after = [e.state_dict() for e in model.experts]
    for sd in after:  # every expert moved away from the base planner ...
        assert any(not torch.equal(sd[k], base[k]) for k in base)
    for i in range(3):  # ... each its own way
        for j in range(i + 1, 3):
            assert any(not torch.equal(after[i][k], after[j][k]) for k in base), (i, j)


def _isolation_step(model, flat, command, status):
    b = command.shape[0]
    with torch.no_grad():
        step = plan_step_from(model, flat, command, status, torch.full((b,), 3), torch.ones(b, 3, dtype=torch.bool),
                              execution="dense")
    return step.per_expert, step.router_logits


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("what, changed", [
    ("map", {"geometry"}),
    ("det_in_group", {"interaction"}),
    ("det_outside", set()),
    ("command", {"intent"}),
    ("ego_status", {"intent"}),
])
def test_each_expert_reads_only_its_own_group(xs_model, xs_cfg, what, changed):
    """Perturb one token group: only the expert that reads it (and the router, which reads
    the det and map tokens, the command and the ego status) changes; the others are
    bit-identical. The intent group is the command / status tokens and the ego token."""
    p = xs_cfg.planner
    assert xs_cfg.use_ego_status and p.num_agents < p.k_interaction < xs_cfg.detection.num_anchors
    flat = fake_perception(xs_cfg, 2, seed=11)
    command, status = torch.tensor([0, 2]), torch.randn(2, EGO_STATUS_DIM, generator=torch.Generator().manual_seed(3))
    base, base_logits = _isolation_step(xs_model, flat, command, status)
    moved = {k: v.clone() for k, v in flat.items()}
    g = torch.Generator().manual_seed(12)
    rank = flat["det_conf"].argsort(1, descending=True)  # det instances by confidence
    if what == "map":  # every map instance's feature and position
        moved["map_feature"] += torch.randn(moved["map_feature"].shape, generator=g)
        moved["map_embed"] += torch.randn(moved["map_embed"].shape, generator=g)
    elif what.startswith("det"):
        # in the group: ranks A..k-1 (in X_inter, not among the top-A agents, whose features
        # are every expert's motion queries); outside: ranks >= k, in no group at all
        idx = rank[:, p.num_agents:p.k_interaction] if what == "det_in_group" else rank[:, p.k_interaction:]
        for key in ("det_feature", "det_embed"):
            noise = torch.randn(moved[key].shape, generator=g)
            moved[key].scatter_add_(1, idx[..., None].expand(-1, -1, noise.shape[-1]),
                                    noise[:, :idx.shape[1]])
    elif what == "command":
        command = torch.tensor([1, 0])
    else:
        status = status + torch.randn(status.shape, generator=g)
    out, logits = _isolation_step(xs_model, moved, command, status)
    names = ("interaction", "geometry", "intent")
    assert {n for n, a, b in zip(names, base, out) if not _same(a, b)} == changed
    assert torch.equal(logits, base_logits) == (not changed)


def test_stage2_gradients_stay_inside_each_expert(xs_cfg):
    torch.manual_seed(6)
    model = PrismAD(xs_cfg)
    model.set_stage(2)
    model.train()
    flat = fake_perception(xs_cfg, 3, seed=13)
    step = plan_step_from(model, flat, torch.tensor([0, 1, 2]), torch.randn(3, EGO_STATUS_DIM),
                          torch.tensor([1, 2, 3]), torch.ones(3, 3, dtype=torch.bool))
    assert step.expert_rows == [3, 3, 3]  # stage 2: every expert on every row
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    for e, out in enumerate(step.per_expert):
        loss = sum(v.square().mean() for v in out.values())  # every output of expert e
        grads = torch.autograd.grad(loss, [p for _, p in named], retain_graph=True, allow_unused=True)
        touched = {n for (n, _), gr in zip(named, grads) if gr is not None and bool(gr.abs().sum() > 0)}
        own = {n for n, _ in named if n.startswith(f"experts.{e}.")}
        assert not {n for n in touched if n.startswith("experts.")} - own, e
        assert not {n for n in touched if n.startswith("router.")}
        assert len(touched & own) >= 0.9 * len(own), e  # and it does train its own weights
