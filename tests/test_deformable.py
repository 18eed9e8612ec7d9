"""The fast deformable aggregation against the reference one (``impl="reference"``, today's
``grid_sample`` + ``einsum``): the module at the paper config's head sizes (with small images),
its gradients, its ONNX export under ONNX Runtime, and the whole model (tiny, and the paper
heads on small images) over frames with the temporal state carried."""

from __future__ import annotations

import copy
import math
import warnings

import numpy as np
import pytest
import torch

from prismad.config import get_config
from prismad.model.perception import (DEFORMABLE_IMPLS, DeformableAggregation, SparseHead,
                                      feature_planes, feature_table, set_deformable_impl)
from prismad.model.prismad import PrismAD
from tests.conftest import make_inputs, simple_rig_ego2img

# boxes, polylines and plans must agree within 1e-4; the other float outputs (motion in
# particular, ~100 m from a random initialisation) within 1e-4 + 1e-5 x their magnitude
ABS_TOL = 1e-4
REL_TOL = 1e-5


def paper_heads_small_images(num_layers: int = 2):
    """The paper config's heads (900 / 100 anchors, 13 / 300 key points, 256-d, 8 groups,
    4 levels) on 64x176 images through a small backbone, with ``num_layers`` decoder layers
    per head (the first single-frame, the others temporal): the paper's deformable
    aggregation shapes at a fraction of its CPU time (the reference needs ~10 s per layer
    here)."""
    cfg = get_config("paper")
    cfg.name = "paper_heads"
    cfg.image_height, cfg.image_width = 64, 176
    cfg.backbone.block, cfg.backbone.layers, cfg.backbone.base_width = "basic", (1, 1, 1, 1), 8
    cfg.detection.num_layers = cfg.map.num_layers = num_layers
    return cfg.validate()


def _module_case(num_points: int, n: int, batch: int = 2, seed: int = 0, hw=(64, 176)):
    """A paper-sized DeformableAggregation and inputs whose key points fall in front of,
    beside, between and behind the six cameras (and partly outside every image)."""
    torch.manual_seed(seed)
    dims, groups, cams, levels = 256, 8, 6, 4
    agg = DeformableAggregation(dims, groups, cams, levels, num_points)
    with torch.no_grad():  # spread logits: the softmax weights are not near-uniform
        agg.weights_fc.weight.mul_(20.0)
    h, w = hw
    maps = [torch.randn(batch, cams, dims, h // s, w // s) for s in (4, 8, 16, 32)]
    # channels-last, as the encoder returns them (uint8 NHWC frames)
    maps = [m.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3) for m in maps]
    g = torch.Generator().manual_seed(seed + 1)
    centre = torch.rand(batch, n, 1, 3, generator=g) * torch.tensor([110.0, 110.0, 4.0]) - torch.tensor([55.0, 55.0, 1.0])
    spread = torch.randn(batch, n, num_points, 3, generator=g) * 2.0
    key_points = centre + spread
    key_points[:, :3] = torch.tensor([1.2, 0.0, 1.5])  # at the cameras: behind / on the image plane
    feature = torch.randn(batch, n, dims, generator=g)
    embed = torch.randn(batch, n, dims, generator=g)
    ego2img = simple_rig_ego2img(h, w).expand(batch, cams, 4, 4).clone()
    return agg, (feature, embed, key_points, maps, ego2img, (w, h))


@pytest.fixture(scope="module", params=[(13, 900), (300, 100)], ids=["detection", "map"])
def paper_case(request):
    """A paper-sized aggregation (detection: 900 instances x 13 points; map: 100 x 300), its
    inputs and the reference output (computed once: the reference takes seconds)."""
    num_points, n = request.param
    agg, args = _module_case(num_points, n, batch=1)
    with torch.no_grad():
        agg.impl = "reference"
        want = agg(*args)
    agg.impl = "fast"
    return agg, args, want


@pytest.mark.parametrize("impl", ["fast", "fast_grid"])
def test_module_matches_reference_paper_sizes(paper_case, impl):
    agg, args, want = paper_case
    with torch.no_grad():
        agg.impl = impl
        got = agg(*args)
        table = (feature_planes if impl == "fast_grid" else feature_table)(args[3])
        got_table = agg(*args, table=table)
        agg.impl = "fast"
    assert want.abs().max() > 0.1  # something was sampled
    # (logits spread over ~+-50: their float32 rounding moves the weights by ~1e-6)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(got_table, got, atol=0, rtol=0)


def test_module_gradients_match_reference():
    agg, (feature, embed, key_points, maps, ego2img, wh) = _module_case(13, 120, seed=3)
    grads = {}
    for impl in ("reference", "fast"):
        agg.impl = impl
        agg.zero_grad()
        leaves = [t.detach().clone().requires_grad_(True) for t in (feature, embed, key_points, *maps)]
        out = agg(leaves[0], leaves[1], leaves[2], leaves[3:], ego2img, wh)
        (out * torch.linspace(-1, 1, out.numel()).view_as(out)).sum().backward()
        grads[impl] = [t.grad for t in leaves] + [p.grad.clone() for p in agg.parameters()]
    for a, b in zip(grads["reference"], grads["fast"]):
        # sums of many terms that cancel: compare against each gradient's own scale
        scale = float(a.abs().max())
        assert float((a - b).abs().max()) <= 1e-5 * scale + 1e-7, (float((a - b).abs().max()), scale)


def test_factorised_softmax_is_stable_with_extreme_logits():
    """The fast path never forms the (camera, level, point) softmax; its normaliser is a sum
    over (level, point) of per-instance and per-camera factors. With logits of several hundred
    whose instance and camera maxima sit at different (level, point), a stabiliser that
    subtracted the two maxima separately would underflow to 0 / 0: the exact one does not."""
    agg, (feature, embed, key_points, maps, ego2img, wh) = _module_case(13, 120, seed=5)
    with torch.no_grad():
        agg.weights_fc.weight.mul_(15.0)  # x 300 in all: logits of several hundred
        agg.impl = "reference"
        want = agg(feature, embed, key_points, maps, ego2img, wh)
        agg.impl = "fast"
        got = agg(feature, embed, key_points, maps, ego2img, wh)
        wf = agg.weights_fc(feature + embed)
        wc = torch.nn.functional.linear(agg._camera_embed(ego2img, wh), agg.weights_fc.weight)
    assert float(wf.abs().max()) > 200 and float(wc.abs().max()) > 200
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-4)


def test_points_outside_every_camera_give_zero_and_match():
    agg, (feature, embed, key_points, maps, ego2img, wh) = _module_case(13, 50)
    key_points = torch.full_like(key_points, 0.0)
    key_points[..., 2] = 500.0  # straight above the ego: behind or outside every camera
    with torch.no_grad():
        agg.impl = "fast"
        got = agg(feature, embed, key_points, maps, ego2img, wh)
        agg.impl = "reference"
        want = agg(feature, embed, key_points, maps, ego2img, wh)
    torch.testing.assert_close(got, want, atol=1e-6, rtol=0)
    torch.testing.assert_close(got, agg.output_proj.bias.expand_as(got), atol=1e-6, rtol=0)


def test_impl_names_and_switch():
    cfg = get_config("xs")
    model = PrismAD(cfg)
    n = set_deformable_impl(model, "reference")
    assert n == cfg.detection.num_layers + cfg.map.num_layers
    assert not model.det_head.needs_table
    assert set_deformable_impl(model, "fast") == n and model.det_head.needs_table
    with pytest.raises(ValueError, match="impl must be one of"):
        set_deformable_impl(model, "grid")
    assert DEFORMABLE_IMPLS[0] == "fast"
    assert DeformableAggregation(32, 2, 6, 2, 7).impl == "fast"  # the default


def _assert_outputs_close(want: dict, got: dict, what: str):
    for k, a in want.items():
        b = got[k]
        if not a.is_floating_point():
            assert torch.equal(a, b), f"{what}: {k} differs"
            continue
        tol = ABS_TOL if k in ("agent_boxes", "map_polylines", "plan", "plan_modes") else \
            ABS_TOL + REL_TOL * float(a.abs().max())
        diff = float((a.double() - b.double()).abs().max()) if a.numel() else 0.0
        assert diff <= tol, f"{what}: {k} differs by {diff:.3g} (tolerance {tol:.3g})"


def _frame(cfg, batch: int, f: int) -> dict:
    inputs = make_inputs(cfg, batch, seed=f)
    inputs["dt"] = torch.full((batch,), 0.5)
    # the ego drives forward 4 m per frame: the carried instances move in the ego frame
    e2w = torch.eye(4).expand(batch, 4, 4).clone()
    e2w[:, 0, 3] = 4.0 * f
    inputs["ego2world"] = e2w
    return inputs


def _carried_state(model, batch: int) -> dict:
    """A valid incoming state of random carried instances (as if from a previous frame)."""
    g = torch.Generator().manual_seed(11)
    state = model.initial_state(batch)
    for head, prefix in ((model.det_head, "det"), (model.map_head, "map")):
        idx = torch.randperm(head.num_anchors, generator=g)[: head.num_temporal]
        state[f"{prefix}_anchor"] = head.anchor.detach()[idx].expand(batch, -1, -1).clone()
        state[f"{prefix}_feat"] = torch.randn(state[f"{prefix}_feat"].shape, generator=g)
        state[f"{prefix}_conf"] = torch.rand(state[f"{prefix}_conf"].shape, generator=g)
    state["agent_hist"] = torch.randn(state["agent_hist"].shape, generator=g)
    state["agent_hist_mask"][:] = True
    state["ego_hist"] = torch.randn(state["ego_hist"].shape, generator=g)
    state["ego_hist_mask"][:] = True
    state["valid"][:] = True
    return state


def _run_frames(model, cfg, batch: int, frames: int, state=None):
    outs = []
    state = model.initial_state(batch) if state is None else state
    for f in range(frames):
        out, state, _ = model(_frame(cfg, batch, f + 1), state)
        outs.append((out, dict(state)))
    return outs


@pytest.mark.parametrize("config,batch,frames", [("tiny", 2, 3), ("paper_heads", 1, 1)])
def test_model_matches_reference_over_frames(config, batch, frames):
    """tiny: three frames from an empty state; paper heads: one frame from a carried state
    (the temporal layers and the instance bank at work)."""
    cfg = paper_heads_small_images() if config == "paper_heads" else get_config(config)
    torch.manual_seed(0)
    fast = PrismAD(cfg).eval()
    ref = copy.deepcopy(fast)
    set_deformable_impl(ref, "reference")
    with torch.inference_mode():
        state = _carried_state(ref, batch) if config == "paper_heads" else None
        want = _run_frames(ref, cfg, batch, frames, state)
        got = _run_frames(fast, cfg, batch, frames, state)
    for f, ((wo, ws), (go, gs)) in enumerate(zip(want, got)):
        _assert_outputs_close(wo, go, f"{config} frame {f}")
        _assert_outputs_close(_bank_order(ws, ws), _bank_order(gs, ws), f"{config} state {f}")


def _bank_order(state: dict, like: dict) -> dict:
    """``state`` with its instance-bank rows in ``like``'s order. The bank keeps the top
    confidences in sorted order; confidences closer than float32 rounding (900 random-init
    detections sit within ~1e-6 of each other) may come out swapped, which changes nothing but
    the slots. Rows are matched by anchor within 1e-4 among confidences within 1e-5."""
    out = {k: v for k, v in state.items() if k != "valid"}
    for prefix, slot_keys in (("det", ("agent_hist", "agent_hist_mask")), ("map", ())):
        conf, anchor = state[f"{prefix}_conf"], state[f"{prefix}_anchor"]
        perm = torch.empty(conf.shape, dtype=torch.long)
        for b in range(conf.shape[0]):
            free = torch.ones(conf.shape[1], dtype=torch.bool)
            for i in range(conf.shape[1]):
                near = free & ((conf[b] - like[f"{prefix}_conf"][b, i]).abs() <= 1e-5) & \
                    ((anchor[b] - like[f"{prefix}_anchor"][b, i]).abs().amax(-1) <= 1e-4)
                j = int(near.nonzero()[0]) if near.any() else i  # unmatched: compared as is
                perm[b, i] = j
                free[j] = False
        for key in (f"{prefix}_feat", f"{prefix}_anchor", f"{prefix}_conf"):
            out[key] = torch.stack([state[key][b, perm[b]] for b in range(conf.shape[0])])
        for key in slot_keys:
            out[key] = torch.stack([state[key][b][:, perm[b]] for b in range(conf.shape[0])])
    return out


def test_training_step_matches_reference():
    """Loss and gradients of a stage-1 step (perception trained, with the training-only
    denoising queries and dense head) are the reference's."""
    from prismad.data.dataset import WorldDataset
    from prismad.train.losses import weighted_total
    from prismad.train.perception_aux import DenseAuxHead
    from prismad.sequences import collate, model_inputs
    from prismad.train.trainer import stage_losses

    cfg = get_config("xs")
    data = WorldDataset("train", 1, cfg.image_height, cfg.image_width, keep_scenes=1)
    batch = collate([data[i] for i in (5, 17)])
    inputs = model_inputs(batch, 3)
    torch.manual_seed(0)
    fast = PrismAD(cfg, with_base_planner=True)
    fast.set_stage(1)
    dense = DenseAuxHead(cfg)
    ref = copy.deepcopy(fast)
    set_deformable_impl(ref, "reference")
    results = {}
    for name, model in (("reference", ref), ("fast", fast)):
        model.train()
        out, _, aux = model(inputs, model.initial_state(2))
        terms = stage_losses(model, out, aux, batch, 1, dense, inputs, denoise=True,
                             generator=torch.Generator().manual_seed(1))
        loss = weighted_total(terms)
        model.zero_grad()
        loss.backward()
        results[name] = (loss.detach(), {n: p.grad.clone() for n, p in model.named_parameters()
                                         if p.grad is not None})
    (l_ref, g_ref), (l_fast, g_fast) = results["reference"], results["fast"]
    torch.testing.assert_close(l_fast, l_ref, atol=1e-4, rtol=1e-5)
    assert set(g_fast) == set(g_ref) and len(g_ref) > 100
    for n in g_ref:
        scale = float(g_ref[n].abs().max())
        assert float((g_fast[n] - g_ref[n]).abs().max()) <= 1e-4 * scale + 1e-6, n


def test_onnx_export_of_the_module_matches_reference(paper_case, tmp_path):
    ort = pytest.importorskip("onnxruntime")
    agg, (feature, embed, key_points, maps, ego2img, wh), want = paper_case
    want = want.numpy()

    class Wrapper(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.agg = agg

        def forward(self, feature, embed, key_points, ego2img, *maps):
            return self.agg(feature, embed, key_points, list(maps), ego2img, wh)

    args = (feature, embed, key_points, ego2img, *maps)
    with torch.no_grad():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            program = torch.onnx.export(Wrapper(), args, dynamo=True, opset_version=20, verbose=False)
    path = tmp_path / "agg.onnx"
    program.save(str(path))
    ops = [node.op_type for node in program.model_proto.graph.node]
    # the visible samples only (NonZero), one GridSample per level, summed into the instances
    assert {"NonZero", "GridSample", "ScatterND"} <= set(ops) and ops.count("GridSample") == 4
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    feeds = {i.name: np.ascontiguousarray(a.numpy()) for i, a in zip(sess.get_inputs(), args)}
    got = sess.run(None, feeds)[0]
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=1e-5)


def test_feature_table_rows():
    maps = [torch.randn(2, 6, 8, 4, 6), torch.randn(2, 6, 8, 2, 3)]
    table, hw = feature_table(maps)
    assert hw == ((4, 6), (2, 3)) and table.shape == (2 * 6 * (24 + 6), 8)
    b, cam, y, x = 1, 4, 1, 2
    row = (b * 6 + cam) * 30 + 24 + y * 3 + x
    torch.testing.assert_close(table[row], maps[1][b, cam, :, y, x])
    assert math.isclose(float(table[(b * 6 + cam) * 30 + 1 * 6 + 5, 3]), float(maps[0][b, cam, 3, 1, 5]))


def test_feature_planes_layout():
    """One image per level: the (batch, camera) maps top to bottom, a zero row above the first
    and below each."""
    maps = [torch.randn(2, 3, 4, 5, 6), torch.randn(2, 3, 4, 2, 3)]
    planes, hw = feature_planes(maps)
    assert hw == ((5, 6), (2, 3))
    assert planes[0].shape == (1, 4, 1 + 2 * 3 * 6, 6) and planes[1].shape == (1, 4, 1 + 2 * 3 * 3, 3)
    b, cam, y = 1, 2, 3
    top = 1 + (b * 3 + cam) * 6
    torch.testing.assert_close(planes[0][0, :, top + y], maps[0][b, cam, :, y])
    zero_rows = [0] + [1 + m * 6 + 5 for m in range(6)]
    assert float(planes[0][0, :, zero_rows].abs().max()) == 0.0


@pytest.mark.parametrize("impl", ["fast", "fast_grid"])
def test_batched_points_at_the_image_borders_match_reference(impl):
    """Several frames in a batch, and key points just outside the cameras' borders (inside the
    visibility margin, where a corner row of a fine level would read the neighbouring camera
    in the stacked image): the same as the reference."""
    agg, (feature, embed, key_points, maps, ego2img, wh) = _module_case(13, 60, batch=3, seed=5)
    w_img, h_img = wh
    # move half of the points onto rays through pixels just outside / at the image borders of
    # the front camera
    cam = ego2img[0, 0]
    inv = torch.linalg.inv(cam)
    g = torch.Generator().manual_seed(7)
    m = key_points.shape[1] // 2
    u = torch.rand(3, m, 13, generator=g) * (w_img + 8) - 4
    v = torch.where(torch.rand(3, m, 13, generator=g) < 0.5, torch.full((3, m, 13), -1.2),
                    torch.full((3, m, 13), h_img + 1.2)) + torch.randn(3, m, 13, generator=g) * 0.5
    depth = torch.rand(3, m, 13, generator=g) * 30 + 2
    pix = torch.stack([u * depth, v * depth, depth, torch.ones_like(depth)], -1)
    key_points[:, :m] = (pix @ inv.T)[..., :3]
    with torch.no_grad():
        agg.impl = impl
        got = agg(feature, embed, key_points, maps, ego2img, wh)
        agg.impl = "reference"
        want = agg(feature, embed, key_points, maps, ego2img, wh)
    # fast_grid: a row coordinate in the stacked image (hundreds of rows) carries ~1e-5 px of
    # float32 rounding into the bilinear weights
    tol = 1e-5 if impl == "fast" else 5e-5
    torch.testing.assert_close(got, want, atol=tol, rtol=tol)
