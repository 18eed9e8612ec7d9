"""Training-only perception supervision (query denoising, dense image targets) and the ego
token's motion input, against hand-computed cases."""

import math

import torch

from prismad.config import get_config
from prismad.model.partition import ego_motion_from
from prismad.model.prismad import PrismAD
from prismad.train.perception_aux import (
    DenseAuxHead,
    box_denoising_loss,
    box_denoising_queries,
    dense_aux_loss,
    dense_aux_targets,
    lagged_copies,
    line_denoising_queries,
)


def _box(x, y, z=0.8, l=4.5, w=1.9, h=1.6, yaw=0.0):
    return [x, y, z, math.log(l), math.log(w), math.log(h), math.sin(yaw), math.cos(yaw), 0.0, 0.0, 0.0]


def _pinhole(f=100.0, cx=64.0, cy=24.0):
    """ego -> image for a camera at the ego origin looking along +x (z_cam = x_ego)."""
    cam = torch.tensor([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0, 0, 0, 1.0]])
    k = torch.tensor([[f, 0, cx, 0], [0, f, cy, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])
    return k @ cam


def test_ego_motion_is_the_backward_velocity_in_the_previous_frame():
    yaw, dt = 0.1, 0.5
    # previous ego at the origin; current ego 5 m ahead, 1 m left, turned by yaw
    cur2world = torch.eye(4)
    cur2world[0, 0], cur2world[0, 1], cur2world[1, 0], cur2world[1, 1] = (
        math.cos(yaw), -math.sin(yaw), math.sin(yaw), math.cos(yaw))
    cur2world[0, 3], cur2world[1, 3] = 5.0, 1.0
    prev2cur = torch.linalg.inv(cur2world)[None]
    out = ego_motion_from(prev2cur, torch.tensor([dt]), torch.tensor([True]))
    torch.testing.assert_close(out[0], torch.tensor([10.0, 2.0, math.sin(yaw) / dt, 1.0]))
    # no previous frame: zeros, flag off
    out = ego_motion_from(prev2cur, torch.tensor([dt]), torch.tensor([False]))
    assert torch.equal(out, torch.zeros(1, 4))


def test_dense_targets_peak_at_the_projected_centre_with_its_depth():
    ego2img = _pinhole()[None, None]  # one camera
    gt = torch.tensor([[_box(20.0, 0.0, 0.0), _box(10.0, 2.0, 0.0), _box(-10.0, 0.0, 0.0), [0.0] * 11]])
    labels = torch.tensor([[0, 8, 0, -1]])
    heat, log_depth, mask = dense_aux_targets(gt, labels, ego2img, (12, 32), (128, 48), 10)
    # box 0: u = 64, v = 24 -> cell (x 16, y 6) of a 32x12 grid (stride 4)
    assert heat[0, 0, 0, 6, 16] == 1.0 and mask[0, 0, 6, 16]
    assert abs(float(log_depth[0, 0, 6, 16]) - math.log(20.0)) < 1e-5
    # box 1 (pedestrian class 8): u = 64 - 100 * 2 / 10 = 44 -> cell x 11, depth 10
    assert heat[0, 0, 8, 6, 11] == 1.0 and abs(float(log_depth[0, 0, 6, 11]) - math.log(10.0)) < 1e-5
    # behind the camera and padding: nothing; the car class has exactly one peak
    assert int((heat[0, 0, 0] == 1.0).sum()) == 1 and int(mask.sum()) == 2
    # the Gaussian falls off with the distance to the cell centre (16.5, 6.5): cell (17, 6)
    # is 1.5 and 0.5 cells away from the centre (16.0, 6.0)
    assert abs(float(heat[0, 0, 0, 6, 17]) - math.exp(-(1.5**2 + 0.5**2) / 2)) < 1e-5


def test_dense_loss_is_lower_for_the_right_answer():
    ego2img = _pinhole()[None, None]
    gt = torch.tensor([[_box(20.0, 0.0, 0.0)]])
    heat_t, depth_t, mask = dense_aux_targets(gt, torch.tensor([[0]]), ego2img, (12, 32), (128, 48), 10)
    good = torch.logit(heat_t.clamp(1e-3, 1 - 1e-3))
    bad = torch.zeros_like(good)
    lg = dense_aux_loss(good, depth_t, heat_t, depth_t, mask)
    lb = dense_aux_loss(bad, depth_t + 1.0, heat_t, depth_t, mask)
    assert float(lg["aux_heatmap"]) < float(lb["aux_heatmap"])
    assert float(lg["aux_depth"]) == 0.0 and abs(float(lb["aux_depth"]) - 1.0) < 1e-6


def test_box_denoising_queries_stay_near_or_away_from_their_box():
    gt = torch.tensor([[_box(10.0, 5.0), _box(-20.0, 3.0, l=0.6, w=0.6), _box(50.0, 0.0), [0.0] * 11]])
    labels = torch.tensor([[0, 8, 0, -1]])
    g = torch.Generator().manual_seed(0)
    anchor, gidx, pos = box_denoising_queries(gt, labels, range_xy=40.0, generator=g, max_gt=4)
    k = 2
    # box 2 is out of range and box 3 is padding: only boxes 0 and 1 get copies
    assert gidx[0].tolist() == [0, 1, 0, 1]
    assert pos[0].tolist() == [True, True, False, False]
    # a second frame with one box: its missing copies are marked -1
    gt2 = torch.cat([gt, gt])
    labels2 = torch.tensor([[0, 8, 0, -1], [-1, 8, -1, -1]])
    _, gidx2, pos2 = box_denoising_queries(gt2, labels2, range_xy=40.0, generator=g, max_gt=4)
    assert gidx2[1].tolist() == [1, -1, 1, -1] and pos2[1].tolist() == [True, False, False, False]
    for q in range(2):
        d_pos = (anchor[0, q, :2] - gt[0, q, :2]).norm()
        d_neg = (anchor[0, k + q, :2] - gt[0, q, :2]).norm()
        size = gt[0, q, 3:5].exp()
        assert d_pos <= math.hypot(*(0.5 + 0.25 * size).tolist()) + 1e-5
        assert d_neg >= 2.0
    assert torch.equal(anchor[..., 8:], torch.zeros_like(anchor[..., 8:]))


def test_lagged_copies_miss_their_box_by_the_velocity_error_times_dt():
    # every uniform draw 0.5: s = 0.1 + 1.1 * 0.5 = 0.65, the Box-Muller noise
    # sqrt(-2 ln 0.5) * cos(pi) * 0.5 = -0.58871 per axis, no position noise
    gt = torch.tensor([[_box(10.0, 5.0)], [_box(-3.0, 1.0)]])
    gt[0, 0, 8:11] = torch.tensor([8.0, 0.0, 0.3])
    gt[1, 0, 8:10] = torch.tensor([0.0, -2.0])

    def half(*shape):
        return torch.full(shape, 0.5)

    out = lagged_copies(gt, torch.tensor([0.5, 0.0]), half)  # row 1: no interval -> 0.5 s
    n = math.sqrt(-2 * math.log(0.5)) * -0.5
    va0 = torch.tensor([0.65 * 8 + n, n])
    va1 = torch.tensor([n, 0.65 * -2 + n])
    assert torch.allclose(out[0, 0, 8:10], va0, atol=1e-5) and torch.allclose(out[1, 0, 8:10], va1, atol=1e-5)
    assert torch.allclose(out[0, 0, :2], torch.tensor([10.0, 5.0]) - (torch.tensor([8.0, 0.0]) - va0) * 0.5,
                          atol=1e-5)
    assert torch.allclose(out[1, 0, :2], torch.tensor([-3.0, 1.0]) - (torch.tensor([0.0, -2.0]) - va1) * 0.5,
                          atol=1e-5)
    assert out[0, 0, 10] == 0.0 and torch.equal(out[..., 2:8], gt[..., 2:8])
    # another interval scales the lag
    out2 = lagged_copies(gt, torch.tensor([0.25, 0.25]), half)
    assert torch.allclose(out2[0, 0, 0], torch.tensor(10.0 - (8.0 - va0[0].item()) * 0.25), atol=1e-5)


def test_box_denoising_with_lag_replaces_only_positives_and_lag_zero_changes_nothing():
    gt = torch.tensor([[_box(10.0, 5.0), _box(-20.0, 3.0), _box(5.0, -4.0)]])
    gt[0, :, 8:10] = torch.tensor([[6.0, 1.0], [-4.0, 0.0], [0.0, 3.0]])
    labels = torch.tensor([[0, 0, 1]])
    plain = box_denoising_queries(gt, labels, 40.0, torch.Generator().manual_seed(5))
    zero = box_denoising_queries(gt, labels, 40.0, torch.Generator().manual_seed(5), lag=0.0, dt=torch.tensor([0.5]))
    assert all(torch.equal(a, b) for a, b in zip(plain, zero))
    anchor, gidx, pos = box_denoising_queries(gt, labels, 40.0, torch.Generator().manual_seed(5), lag=1.0,
                                              dt=torch.tensor([0.5]))
    assert torch.equal(gidx, plain[1]) and torch.equal(pos, plain[2])
    k = 3
    # the negatives are drawn as before; every positive is lagged: a velocity near its box's,
    # the centre behind the box by the velocity error over 0.5 s, within the position noise
    assert torch.equal(anchor[0, k:], plain[0][0, k:])
    v, va = gt[0, :, 8:10], anchor[0, :k, 8:10]
    assert (va != 0).all()
    resid = anchor[0, :k, :2] + (v - va) * 0.5 - gt[0, :, :2]
    assert resid.abs().max() <= 0.3 + 1e-5


def test_line_denoising_negatives_are_far():
    lines = torch.zeros(1, 2, 20, 2)
    lines[0, 0, :, 0] = torch.linspace(-10, 10, 20)
    anchor, gidx, pos = line_denoising_queries(lines, torch.tensor([[0, -1]]), torch.Generator().manual_seed(1),
                                               max_gt=2)
    pts = anchor.view(1, 2, 20, 2)
    assert gidx[0].tolist() == [0, 0] and pos[0].tolist() == [True, False]
    assert (pts[0, 0] - lines[0, 0]).abs().max() <= 1.3 + 1e-5
    assert (pts[0, 1] - lines[0, 0]).norm(dim=-1).min() >= 3.0 - 1e-5


def test_denoising_pass_learns_and_leaves_the_ordinary_queries_alone():
    cfg = get_config("xs")
    torch.manual_seed(0)
    model = PrismAD(cfg)
    head = model.det_head
    feats = [torch.randn(1, cfg.num_cameras, cfg.neck.out_channels, 8, 16)]
    feats = feats * cfg.neck.num_levels if cfg.neck.num_levels == 1 else \
        [torch.randn(1, cfg.num_cameras, cfg.neck.out_channels, 8 // 2**i, 16 // 2**i) for i in range(cfg.neck.num_levels)]
    ego2img = _pinhole(f=20, cx=32, cy=16)[None, None].expand(1, cfg.num_cameras, 4, 4).contiguous()
    gt = torch.tensor([[_box(10.0, 1.0), _box(15.0, -2.0)]])
    labels = torch.tensor([[0, 1]])
    anchor, gidx, pos = box_denoising_queries(gt, labels, 40.0, torch.Generator().manual_seed(0))
    layers = head.denoise(feats, ego2img, (cfg.image_width, cfg.image_height), anchor, gidx >= 0)
    assert len(layers) == cfg.detection.num_layers
    loss = box_denoising_loss(layers, gidx, pos, gt, labels)
    total = sum(loss.values())
    total.backward()
    assert torch.isfinite(total)
    grads = [p.grad for p in head.layers.parameters() if p.grad is not None]
    assert grads and any(float(g.abs().sum()) > 0 for g in grads)
    # the learned anchors took no part in the denoising pass
    assert head.anchor.grad is None


def test_dense_head_shapes():
    cfg = get_config("xs")
    head = DenseAuxHead(cfg)
    heat, depth = head(torch.randn(2, cfg.num_cameras, cfg.neck.out_channels, 4, 8))
    assert heat.shape == (2, cfg.num_cameras, cfg.num_det_classes, 4, 8) and depth.shape == (2, cfg.num_cameras, 4, 8)


def test_stage1_from_init_continues_the_saved_dense_head(tmp_path):
    """A stage-1 run started from a stage-1 checkpoint (a longer perception schedule) takes
    the dense head saved beside it, not a random one; without a train_state.pt it starts
    fresh."""
    from prismad.data.dataset import WorldDataset
    from prismad.train.trainer import StageConfig, Trainer

    cfg = get_config("xs")
    data = WorldDataset("train", 1, cfg.image_height, cfg.image_width, keep_scenes=1)
    sc = StageConfig(stage=1, epochs=1, lanes=1, max_steps=2, warmup_steps=1)
    first = Trainer(cfg, data, tmp_path / "a", sc, progress=False)
    first.fit()
    saved = {k: v.clone() for k, v in first.dense_head.state_dict().items()}
    fresh = {k: v.clone() for k, v in Trainer(cfg, data, tmp_path / "b", sc, progress=False).dense_head.state_dict().items()}
    assert any(not torch.equal(saved[k], fresh[k]) for k in saved)  # training moved the head
    cont = Trainer(cfg, data, tmp_path / "c", sc, init_from=tmp_path / "a" / "stage1", progress=False)
    for k, v in cont.dense_head.state_dict().items():
        assert torch.equal(v, saved[k]), k
    (tmp_path / "a" / "stage1" / "train_state.pt").unlink()
    bare = Trainer(cfg, data, tmp_path / "d", sc, init_from=tmp_path / "a" / "stage1", progress=False)
    assert any(not torch.equal(v, saved[k]) for k, v in bare.dense_head.state_dict().items())
    assert cont.dense_warmup_until == 0 and bare.dense_warmup_until == sc.dense_warmup_steps


def test_a_fresh_dense_head_warms_up_without_reaching_the_backbone():
    """During the warm-up of a fresh dense head (detached features) its loss trains the head and
    leaves every backbone gradient at zero; after it, the same loss reaches the backbone."""
    from prismad.data.dataset import WorldDataset
    from prismad.sequences import collate, model_inputs
    from prismad.train.losses import weighted_total
    from prismad.train.trainer import stage_losses

    cfg = get_config("xs")
    torch.manual_seed(0)
    model = PrismAD(cfg, with_base_planner=True)
    model.set_stage(1)
    head = DenseAuxHead(cfg)
    data = WorldDataset("train", 1, cfg.image_height, cfg.image_width, keep_scenes=1)
    batch = collate([data[3]])
    inputs = model_inputs(batch, 3)
    grads = {}
    for detached in (True, False):
        model.zero_grad(set_to_none=True)
        head.zero_grad(set_to_none=True)
        out, _, aux = model(inputs, model.initial_state(1))
        terms = stage_losses(model, out, aux, batch, 1, head, inputs, dense_detached=detached)
        dense = {k: v for k, v in terms.items() if k.startswith("aux_")}
        assert dense, sorted(terms)
        weighted_total(dense).backward()
        back = [p.grad for p in model.encoder.parameters()]
        grads[detached] = sum(float(g.abs().sum()) for g in back if g is not None)
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in head.parameters() if p.requires_grad)
    assert grads[True] == 0.0 and grads[False] > 0.0


def test_cli_refuses_a_lag_share_outside_0_1(tmp_path, capsys):
    from prismad.cli import main

    for bad in ("-0.1", "1.5"):
        assert main(["train", "--config", "xs", "--out", str(tmp_path), "--dn-lag", bad]) == 2
        err = capsys.readouterr().err
        assert "--dn-lag" in err and "Traceback" not in err


def test_cli_refuses_track_matching_with_a_frozen_perception(tmp_path, capsys):
    from prismad.cli import main

    assert main(["train", "--config", "xs", "--out", str(tmp_path), "--stage", "1", "--init", str(tmp_path),
                 "--freeze-perception", "--track-match"]) == 2
    err = capsys.readouterr().err
    assert "--track-match" in err and "Traceback" not in err


def test_cli_refuses_a_track_gate_without_track_matching(tmp_path, capsys):
    from prismad.cli import main

    for argv in (["--track-gate", "3"], ["--track-match", "--track-gate", "0"]):
        assert main(["train", "--config", "xs", "--out", str(tmp_path)] + argv) == 2
        err = capsys.readouterr().err
        assert "--track-gate" in err and "Traceback" not in err
