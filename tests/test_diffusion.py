"""The truncated-diffusion planner (``planner.kind = "diffusion"``): its schedule, a denoising
step, deterministic plans from the fixed noise sample (PyTorch, ONNX Runtime, HTTP), sparse ==
dense, expert isolation, training in every stage and the ONNX export (xs config)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from prismad.checkpoint import load_model, save_checkpoint
from prismad.config import EGO_STATUS_DIM, ModelConfig, get_config
from prismad.model.diffusion import DiffusionPlanDecoder, Schedule
from prismad.model.prismad import PrismAD, plan_step_from
from tests.conftest import make_inputs
from tests.test_model import (fake_perception, run, sparse_equals_dense_at_k,
                              sparse_equals_dense_on_mixed_routing)

ROOT = Path(__file__).resolve().parents[1]


def diffusion_cfg(base: str = "xs") -> ModelConfig:
    cfg = get_config(base)
    cfg.name = f"{base}_diffusion"
    cfg.planner.kind = "diffusion"
    return cfg.validate()


def seeded_model(cfg, seed: int = 0) -> PrismAD:
    torch.manual_seed(seed)
    model = PrismAD(cfg).eval()
    with torch.no_grad():  # routing that differs between rows
        for p in model.router.logits.parameters():
            p.mul_(8.0)
    return model


@pytest.fixture(scope="module")
def dcfg():
    return diffusion_cfg()


@pytest.fixture(scope="module")
def dmodel(dcfg):
    return seeded_model(dcfg)


# -- config ------------------------------------------------------------------------------------
def test_config_switch_round_trip_and_old_configs():
    cfg = diffusion_cfg()
    again = ModelConfig.from_json(cfg.to_json())
    assert again.to_dict() == cfg.to_dict() and again.planner.kind == "diffusion"
    assert again.planner.diffusion.infer_timesteps == (10, 0)
    # a config written before the switch existed is an anchor planner
    old = json.loads((ROOT / "configs" / "tiny_no_ego_status.json").read_text())
    assert "kind" not in old["planner"]
    assert ModelConfig.from_dict(old).planner.kind == "anchor"
    assert get_config("tiny").planner.kind == "anchor"
    # the shipped diffusion config is tiny with the diffusion planner and six anchors to denoise
    # from (tiny's anchor planner regresses one mode per command), nothing else
    tiny_d = get_config(ROOT / "configs" / "tiny_diffusion.json")
    assert tiny_d.planner.kind == "diffusion" and tiny_d.planner.plan_modes == 6
    assert get_config("tiny").planner.plan_modes == 1
    a, b = tiny_d.to_dict(), get_config("tiny").to_dict()
    for k in ("kind", "plan_modes"):
        a["planner"].pop(k), b["planner"].pop(k)
    assert a.pop("name") == "tiny_diffusion" and b.pop("name") == "tiny" and a == b
    bad = cfg.to_dict()
    bad["planner"]["kind"] = "flow"
    with pytest.raises(ValueError, match="planner.kind"):
        ModelConfig.from_dict(bad)
    bad = cfg.to_dict()
    bad["planner"]["diffusion"]["infer_timesteps"] = [10, 60]
    with pytest.raises(ValueError, match="infer_timesteps"):
        ModelConfig.from_dict(bad)


def test_anchor_planner_has_no_diffusion_parts(xs_model):
    assert not any("plan_decoder" in k or k == "plan_noise" for k in xs_model.state_dict())
    assert hasattr(xs_model.experts[0], "plan_reg")


# -- the schedule --------------------------------------------------------------------------------
def test_truncated_noise_stays_within_its_share_of_the_schedule(dcfg, dmodel):
    dc = dcfg.planner.diffusion
    sched = Schedule(dc)
    assert dc.trunc_steps / dc.train_timesteps == 0.05
    t = sched.sample_timesteps(20000, generator=torch.Generator().manual_seed(0))
    assert int(t.min()) == 0 and int(t.max()) == dc.trunc_steps - 1  # the whole share, no more
    assert max(dc.infer_timesteps) < dc.trunc_steps  # inference starts inside it too
    # noise level: sqrt(1 - alpha_bar) <= its value at the truncation, far below the full
    # schedule's (about 1: pure noise)
    sigma = (1 - sched.alpha_bar_of(t)).sqrt()
    sigma_trunc = math.sqrt(1 - sched.alpha_bar(dc.trunc_steps - 1))
    assert float(sigma.max()) == pytest.approx(sigma_trunc, rel=1e-5)
    assert sigma_trunc < 0.25 and math.sqrt(1 - sched.alpha_bar(dc.train_timesteps - 1)) > 0.99
    # the model draws it so in training (stage 2): t below the truncation, one draw per row
    model = PrismAD(dcfg)
    model.set_stage(2)
    model.train()
    drawn = model._plan_noise(4096)
    assert drawn["plan_t"].max() < dc.trunc_steps and drawn["plan_t"].min() >= 0
    assert drawn["plan_noise"].shape == (4096, *model.plan_anchors.shape)
    # noised anchors stay near their anchors: within 5 sigma_trunc (normalised units) of
    # sqrt(ab) * anchor, i.e. a few metres (sigma_trunc * norm_scale)
    dec = dmodel.experts[0].plan_decoder
    x0 = dec.normalize(model.plan_anchors)[None]
    x_t = sched.add_noise(x0, drawn["plan_noise"], drawn["plan_t"])
    ab = sched.alpha_bar_of(drawn["plan_t"]).view(-1, 1, 1, 1, 1)
    dev = (x_t - ab.sqrt() * x0).abs() / (1 - ab).sqrt()
    torch.testing.assert_close(dev, drawn["plan_noise"].abs(), atol=1e-4, rtol=1e-4)
    metres = (dec.denormalize(x_t) - model.plan_anchors).norm(dim=-1)
    assert float(metres.mean()) < sigma_trunc * max(dc.norm_scale)
    # ... and at inference the fixed sample noised to the first timestep
    x_inf = sched.add_noise(x0, model.plan_noise, dc.infer_timesteps[0])
    assert float((dec.denormalize(x_inf) - model.plan_anchors).norm(dim=-1).max()) < \
        5 * math.sqrt(1 - sched.alpha_bar(dc.infer_timesteps[0])) * max(dc.norm_scale)


def test_ddim_step_moves_a_noisy_anchor_towards_its_target(dcfg):
    """Hand-built: an anchor going straight, a target turning left; the anchor noised to t = 10.
    With the target as the predicted clean sample, each DDIM step lands closer to it, and the
    last step (to t = -1) is the target itself."""
    sched = Schedule(dcfg.planner.diffusion)
    s = torch.arange(1, 7, dtype=torch.float32)
    anchor = torch.stack([0.2 * s - 0.9, torch.zeros(6)], -1)  # normalised coordinates
    target = torch.stack([0.2 * s - 0.9, 0.02 * s ** 2], -1)
    noise = torch.randn(anchor.shape, generator=torch.Generator().manual_seed(1))
    x = sched.add_noise(anchor, noise, 10)
    dist = [float((x - target).norm())]
    for t, t_next in ((10, 5), (5, 0), (0, -1)):
        x = sched.ddim_step(x, target, t, t_next)
        dist.append(float((x - target).norm()))
    assert all(b < a for a, b in zip(dist, dist[1:])), dist
    assert dist[-1] == 0.0
    # the step is DDIM's: x_next = sqrt(ab') x0 + sqrt(1 - ab') eps with the implied eps
    x10 = sched.add_noise(anchor, noise, 10)
    eps = (x10 - math.sqrt(sched.alpha_bar(10)) * target) / math.sqrt(1 - sched.alpha_bar(10))
    want = math.sqrt(sched.alpha_bar(5)) * target + math.sqrt(1 - sched.alpha_bar(5)) * eps
    torch.testing.assert_close(sched.ddim_step(x10, target, 10, 5), want)


def test_trained_decoder_denoises_towards_the_target(dcfg):
    """The decoder trained on noisy anchors of one frame (its loss: winner-takes-all +
    classification) denoises the fixed noise sample, in 2 DDIM steps, to near the target:
    far nearer than the noisy anchors it starts from."""
    from prismad.train.losses import plan_loss

    torch.manual_seed(0)
    dec = DiffusionPlanDecoder(dcfg)
    d = dcfg.embed_dims
    c, m, s = 3, dcfg.planner.plan_modes, dcfg.planner.plan_steps
    g = torch.Generator().manual_seed(2)
    ego_q, tokens, pos = torch.randn(1, 1, d, generator=g), torch.randn(1, 5, d, generator=g), \
        torch.randn(1, 5, d, generator=g)
    anchors = PrismAD(dcfg).plan_anchors
    t_axis = torch.arange(1, s + 1, dtype=torch.float32) * 0.5
    target = torch.stack([7.0 * t_axis, 0.25 * t_axis ** 2], -1)[None]  # a gentle left turn
    command = torch.tensor([1])
    opt = torch.optim.Adam(dec.parameters(), lr=1e-3)
    sched = dec.schedule
    for _ in range(150):
        noise = torch.randn(8, c, m, s, 2)
        t = sched.sample_timesteps(8)
        out = dec(ego_q.expand(8, -1, -1), tokens.expand(8, -1, -1), pos.expand(8, -1, -1), anchors, noise, t)
        loss = 0.0
        for plan, score in out["plan_cascade"] + [(out["plan"], out["plan_score"])]:
            terms = plan_loss(plan, score, command.expand(8), target.expand(8, -1, -1), torch.ones(8, s))
            loss = loss + 2.0 * terms["plan_reg"] + terms["plan_cls"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    dec.eval()
    fixed = torch.randn((1, c, m, s, 2), generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        out = dec(ego_q, tokens, pos, anchors, fixed)
    best = out["plan_score"][0, 1].argmax()
    plan = out["plan"][0, 1, best]
    start = dec.denormalize(sched.add_noise(dec.normalize(anchors), fixed[0], 10))[1]
    start_err = float((start - target[0]).norm(dim=-1).mean(-1).min())  # nearest noisy anchor
    err = float((plan - target[0]).norm(dim=-1).mean())
    assert err < 0.1 * start_err and err < 0.5, (err, start_err)


# -- deterministic plans -----------------------------------------------------------------------
def test_same_frame_gives_the_same_plan_and_every_expert_the_same_noise(dcfg, dmodel):
    inputs = make_inputs(dcfg, 3, seed=5, top_k=[3, 2, 1])
    seen = []
    hooks = [e.register_forward_pre_hook(lambda mod, args: seen.append(args[0]["plan_noise"].clone()))
             for e in dmodel.experts]
    try:
        a, _, _ = run(dmodel, inputs, execution="dense")
    finally:
        for h in hooks:
            h.remove()
    b, _, _ = run(dmodel, inputs, execution="dense")
    assert all(torch.equal(a[k], b[k]) for k in a)  # bit-identical, run to run
    # every expert, every row: the model's one noise sample, so mode i is alike everywhere
    assert len(seen) == 3 and all(torch.equal(n, seen[0]) for n in seen)
    assert all(torch.equal(row, dmodel.plan_noise) for row in seen[0])
    # the sample is a function of the config's seed: a model built from another torch seed
    # has the same one; another diffusion.seed gives another sample and other plans
    assert torch.equal(PrismAD(dcfg).plan_noise, dmodel.plan_noise)
    other = diffusion_cfg()
    other.planner.diffusion.seed = 1
    model2 = seeded_model(other)
    assert not torch.equal(model2.plan_noise, dmodel.plan_noise)
    model2.load_state_dict({k: v for k, v in dmodel.state_dict().items() if k != "plan_noise"}, strict=False)
    c, _, _ = run(model2, inputs)
    assert not torch.allclose(c["plan_modes"], a["plan_modes"])
    # a row's plan does not depend on the batch around it
    for i in range(3):
        one, _, _ = run(dmodel, {k: v[i:i + 1] for k, v in inputs.items()})
        torch.testing.assert_close(one["plan"], a["plan"][i:i + 1], atol=1e-4, rtol=0)


def test_training_noise_is_shared_by_the_experts_of_a_frame(dcfg):
    model = PrismAD(dcfg)
    model.set_stage(2)
    model.train()
    seen = []
    hooks = [e.register_forward_pre_hook(lambda mod, args: seen.append((args[0]["plan_noise"], args[0]["plan_t"])))
             for e in model.experts]
    flat = fake_perception(dcfg, 4, seed=1)
    plan_step_from(model, flat, torch.tensor([0, 1, 2, 0]), torch.randn(4, EGO_STATUS_DIM),
                   torch.full((4,), 3), torch.ones(4, 3, dtype=torch.bool))
    for h in hooks:
        h.remove()
    assert len(seen) == 3
    for noise, t in seen[1:]:
        assert torch.equal(noise, seen[0][0]) and torch.equal(t, seen[0][1])
    assert not torch.equal(seen[0][0][0], seen[0][0][1])  # rows draw their own


# -- sparse == dense, isolation ------------------------------------------------------------------
@pytest.mark.parametrize("k", [1, 2, 3])
def test_sparse_equals_dense_for_diffusion_experts(dmodel, dcfg, k):
    sparse_equals_dense_at_k(dmodel, dcfg, k)


def test_sparse_equals_dense_mixed_k_and_masks(dmodel, dcfg):
    sparse_equals_dense_on_mixed_routing(dmodel, dcfg)


def _per_expert(model, flat, command, status):
    b = command.shape[0]
    with torch.no_grad():
        step = plan_step_from(model, flat, command, status, torch.full((b,), 3),
                              torch.ones(b, 3, dtype=torch.bool), execution="dense")
    return [{k: v for k, v in o.items() if k != "plan_cascade"} for o in step.per_expert]


@pytest.mark.parametrize("what, changed", [
    ("map", {"geometry"}),
    ("det_in_group", {"interaction"}),
    ("det_outside", set()),
    ("command", {"intent"}),
    ("ego_status", {"intent"}),
])
def test_diffusion_experts_read_only_their_own_group(dmodel, dcfg, what, changed):
    """As for the anchor planner: perturb one token group and only the expert that reads it
    changes (its diffusion decoder cross-attends to that group alone); the others stay
    bit-identical, plans included."""
    p = dcfg.planner
    flat = fake_perception(dcfg, 2, seed=11)
    command = torch.tensor([0, 2])
    status = torch.randn(2, EGO_STATUS_DIM, generator=torch.Generator().manual_seed(3))
    base = _per_expert(dmodel, flat, command, status)
    moved = {k: v.clone() for k, v in flat.items()}
    g = torch.Generator().manual_seed(12)
    rank = flat["det_conf"].argsort(1, descending=True)
    if what == "map":
        moved["map_feature"] += torch.randn(moved["map_feature"].shape, generator=g)
        moved["map_embed"] += torch.randn(moved["map_embed"].shape, generator=g)
    elif what.startswith("det"):
        idx = rank[:, p.num_agents:p.k_interaction] if what == "det_in_group" else rank[:, p.k_interaction:]
        for key in ("det_feature", "det_embed"):
            noise = torch.randn(moved[key].shape, generator=g)
            moved[key].scatter_add_(1, idx[..., None].expand(-1, -1, noise.shape[-1]), noise[:, :idx.shape[1]])
    elif what == "command":
        command = torch.tensor([1, 0])
    else:
        status = status + torch.randn(status.shape, generator=g)
    out = _per_expert(dmodel, moved, command, status)
    names = ("interaction", "geometry", "intent")
    differ = {n for n, a, b in zip(names, base, out) if not all(torch.equal(a[k], b[k]) for k in a)}
    assert differ == changed
    for n, a, b in zip(names, base, out):
        if n in changed:
            assert not torch.equal(a["plan"], b["plan"]), n  # the plan itself moved


def test_stage2_gradients_stay_inside_each_diffusion_expert(dcfg):
    torch.manual_seed(6)
    model = PrismAD(dcfg)
    model.set_stage(2)
    model.train()
    flat = fake_perception(dcfg, 3, seed=13)
    step = plan_step_from(model, flat, torch.tensor([0, 1, 2]), torch.randn(3, EGO_STATUS_DIM),
                          torch.tensor([1, 2, 3]), torch.ones(3, 3, dtype=torch.bool))
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    for e, out in enumerate(step.per_expert):
        loss = out["plan"].square().mean() + out["plan_score"].square().mean() + \
            sum(p.square().mean() for p, _ in out["plan_cascade"])
        grads = torch.autograd.grad(loss, [p for _, p in named], retain_graph=True, allow_unused=True)
        touched = {n for (n, _), gr in zip(named, grads) if gr is not None and bool(gr.abs().sum() > 0)}
        assert touched and all(n.startswith(f"experts.{e}.") for n in touched if n.startswith("experts."))
        assert any(f"experts.{e}.plan_decoder." in n for n in touched)


# -- training ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def xs_set():
    from prismad.data.dataset import WorldDataset

    cfg = get_config("xs")
    return WorldDataset("train", 2, cfg.image_height, cfg.image_width, keep_scenes=2)


def test_three_stage_training_with_the_diffusion_planner(dcfg, xs_set, tmp_path):
    """Stages 1-3 of the trainer (perception training in 1-2), a few steps each: the diffusion
    loss terms (every cascade layer) are finite and stage 3's model loads and plans."""
    from prismad.train.trainer import StageConfig, Trainer

    reports = []
    for stage in (1, 2, 3):
        init = None if stage == 1 else tmp_path / f"stage{stage - 1}"
        trainer = Trainer(dcfg, xs_set, tmp_path, StageConfig(stage=stage, epochs=1, lanes=2, max_steps=2,
                                                              lr=1e-3, warmup_steps=1),
                          init_from=init, progress=False)
        reports.append(trainer.fit())
    final = reports[0]["final"]
    assert "base/plan_reg" in final and "base/cascade0/plan_reg" in final
    assert all(math.isfinite(v) for r in reports for v in r["final"].values())
    assert "fused/plan_reg" in reports[2]["final"]
    model = load_model(tmp_path / "stage3")
    assert model.cfg.planner.kind == "diffusion"
    out, _, _ = run(model, make_inputs(model.cfg, 2))
    assert torch.isfinite(out["plan"]).all()


def test_head_training_on_an_anchor_planners_frozen_perception(xs_set, tmp_path, capsys):
    """``prismad train --config <diffusion> --stage 1 --init <anchor stage 1> --freeze-perception``
    keeps the checkpoint's perception (the same cache) and trains the diffusion base planner;
    a config that differs elsewhere is refused in one line."""
    from prismad.checkpoint import load_state_dict
    from prismad.cli import main
    from prismad.train.headtrain import perception_hash
    from prismad.train.trainer import StageConfig, Trainer

    Trainer(get_config("xs"), xs_set, tmp_path / "anchor", StageConfig(stage=1, epochs=1, lanes=2, max_steps=1),
            progress=False).fit()
    anchor_ckpt = tmp_path / "anchor" / "stage1"
    cfg_path = tmp_path / "xs_diffusion.json"
    cfg_path.write_text(diffusion_cfg().to_json())
    data = f"synthetic:{tmp_path / 'data'}"
    base = ["train", "--config", str(cfg_path), "--data", data, "--num-scenes", "1", "--freeze-perception",
            "--init", str(anchor_ckpt), "--epochs", "1", "--batch-size", "8", "--lr", "1e-3"]
    assert main(base + ["--stage", "1", "--out", str(tmp_path / "d")]) == 0
    assert main(base[:-8] + ["--stage", "2", "--init", str(tmp_path / "d" / "stage1"), "--out", str(tmp_path / "d"),
                             "--epochs", "1", "--batch-size", "8", "--lr", "1e-3"]) == 0
    capsys.readouterr()
    sd_anchor, sd1 = load_state_dict(anchor_ckpt), load_state_dict(tmp_path / "d" / "stage1")
    # (the intent tokens' encoder is planner-side: it trains with the base planner)
    perception = [k for k in sd_anchor if not k.startswith(("base_planner.", "experts.", "router.", "partition.intent."))]
    assert perception and all(torch.equal(sd_anchor[k], sd1[k]) for k in perception)
    assert any(k.startswith("base_planner.plan_decoder.") for k in sd1)
    m1 = PrismAD(diffusion_cfg(), with_base_planner=True)
    m1.load_state_dict(sd1)
    m0 = PrismAD(get_config("xs"), with_base_planner=True)
    m0.load_state_dict(sd_anchor)
    assert perception_hash(m0) == perception_hash(m1)  # the perception cache is shared
    assert (tmp_path / "d" / "stage2" / "model.safetensors").is_file()
    other = diffusion_cfg()
    other.planner.k_geometry = 3
    cfg_path.write_text(other.to_json())
    assert main(base + ["--stage", "1", "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err.strip()
    assert "planner" in err and "\n" not in err


# -- ONNX and HTTP -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def exported(dmodel, tmp_path_factory):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from export.onnx_export import export_checkpoint

    out = tmp_path_factory.mktemp("donnx")
    ckpt = save_checkpoint(dmodel, out / "ckpt")
    info = export_checkpoint(ckpt, out / "xs_diffusion.onnx", execution="sparse")
    return {"ckpt": ckpt, **info}


def test_onnx_parity_gates_and_same_seed_same_plan(exported, dcfg):
    """The 2 denoising steps are unrolled in the graph; geometry and intent sit in their If;
    ONNX Runtime gives PyTorch's plans (mixed K and masks, several batch sizes), the same plan
    for the same frame every call, and skips at top-1 inside the graph."""
    import onnx

    from export.onnx_export import expert_of_node
    from export.ort_planner import OrtPlanner
    from prismad.planner import TorchPlanner
    from tests.test_export import MIXED_K, MIXED_MASK, assert_close, np_batch

    assert exported["exporter"] == "dynamo" and exported["expert_if_nodes"] == 2
    proto = onnx.load(exported["path"])
    gates = {expert_of_node(n): n for n in proto.graph.node if n.op_type == "If"}
    assert sorted(gates) == [1, 2]
    # each gated expert's then-branch holds its whole decoder: 2 steps x 2 cascade layers of
    # cross-attention (one Softmax each), plus the expert's own attention layers
    steps = len(dcfg.planner.diffusion.infer_timesteps) * dcfg.planner.diffusion.cascade_layers
    for gate in gates.values():
        then = next(a.g for a in gate.attribute if a.name == "then_branch")
        softmaxes = sum(n.op_type == "Softmax" for n in then.node)
        assert softmaxes >= steps + 2 * dcfg.planner.num_layers, softmaxes
    ort = OrtPlanner(exported["path"], cache=False, threads=1)
    torch_p = TorchPlanner.from_checkpoint(exported["ckpt"])
    assert ort.model_id == torch_p.model_id
    inputs = np_batch(dcfg, 7, seed=1, top_k=MIXED_K, expert_mask=MIXED_MASK)
    state = ort.initial_state(7)
    ref, _ = torch_p.plan(inputs, state)
    got, _ = ort.plan(inputs, state)
    assert_close(ref, got, "mixed: ")
    assert ort.expert_rows == torch_p.expert_rows
    again, _ = ort.plan(inputs, state)
    assert all(np.array_equal(again[k], got[k]) for k in got)  # same frame, same plan
    for batch, k in ((1, 1), (3, 2), (4, 1)):
        inputs = np_batch(dcfg, batch, seed=100 + batch, top_k=[k] * batch)
        state = ort.initial_state(batch)
        ref, _ = torch_p.plan(inputs, state)
        got, _ = ort.plan(inputs, state)
        assert_close(ref, got, f"batch {batch} top-{k}: ")
        if k == 1:
            assert ort.expert_rows == [batch, 0, 0] == torch_p.expert_rows


@pytest.mark.parametrize("backend", ["torch", "onnx"])
def test_same_frame_same_plan_over_http(exported, dcfg, backend):
    from fastapi.testclient import TestClient

    from prismad.planner import TorchPlanner
    from serving.app import create_app
    from serving.config import ServingConfig
    from tests.serving_helpers import encoded_frame, multipart_files, plan_direct, reference_inputs

    model = exported["ckpt"] if backend == "torch" else exported["path"]
    cfg = ServingConfig(model=str(model), backend=backend, max_batch_size=4, max_queue_delay_ms=5,
                        threads=1, warmup=True)
    app = create_app(cfg)
    images = encoded_frame(3)
    meta = {"command": "left", "top_k": 2, "include": ["plan_modes"]}
    ref = plan_direct(TorchPlanner.from_checkpoint(exported["ckpt"]),
                      [reference_inputs(dcfg, images, command=1, top_k=2)])[0]
    with TestClient(app) as client:
        assert app.state.service.wait_ready(60)
        bodies = []
        for _ in range(2):
            r = client.post("/v1/plan", files=multipart_files(images, meta))
            assert r.status_code == 200, r.text
            bodies.append(r.json())
    assert bodies[0]["trajectory"] == bodies[1]["trajectory"]
    assert bodies[0]["plan_modes"] == bodies[1]["plan_modes"]
    np.testing.assert_allclose(bodies[0]["trajectory"], ref["plan"][0], atol=1e-4)
    np.testing.assert_allclose(bodies[0]["plan_mode_scores"], ref["plan_mode_scores"][0], atol=1e-4)
