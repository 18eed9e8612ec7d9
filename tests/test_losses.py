"""Losses and anchors on hand-built cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from prismad.train.anchors import kmeans, motion_anchors, plan_anchors
from prismad.train.losses import (
    BOX_WEIGHTS,
    box_weights,
    detection_loss,
    map_loss,
    motion_loss,
    plan_loss,
    sigmoid_focal_loss,
    winner_takes_all,
)


def test_winner_takes_all_picks_the_closest_mode():
    gt = torch.tensor([[1.0, 0.0], [2.0, 0.0]])
    modes = torch.stack([gt + 3.0, gt + 0.1, gt - 1.0])  # mode 1 is closest
    mask = torch.tensor([True, True])
    best, l1 = winner_takes_all(modes, gt, mask)
    assert int(best) == 1
    assert math.isclose(float(l1), 0.2, rel_tol=1e-6)  # |0.1| + |0.1| per step, mean of 2 steps
    # a masked step is ignored: mode 0 fits the first step exactly and the second is masked
    modes2 = torch.stack([torch.tensor([[1.0, 0.0], [9.0, 9.0]]), gt + 0.5])
    best2, _ = winner_takes_all(modes2, gt, torch.tensor([True, False]))
    assert int(best2) == 0


def test_focal_loss_matches_hand_value():
    logit = torch.tensor([[0.0]])
    # p = 0.5; positive: alpha * (1 - p)^2 * -log(p) = 0.25 * 0.25 * ln 2
    assert math.isclose(float(sigmoid_focal_loss(logit, torch.ones(1, 1))), 0.0625 * math.log(2), rel_tol=1e-6)
    # negative: (1 - alpha) * p^2 * -log(1 - p) = 0.75 * 0.25 * ln 2
    assert math.isclose(float(sigmoid_focal_loss(logit, torch.zeros(1, 1))), 0.1875 * math.log(2), rel_tol=1e-6)


def _box(x, y, cls_yaw=0.0):
    return torch.tensor([x, y, 0.8, math.log(4.5), math.log(1.9), math.log(1.6),
                         math.sin(cls_yaw), math.cos(cls_yaw), 0.0, 0.0, 0.0])


def test_detection_matching_assigns_the_nearest_anchor_and_loss_is_zero_at_the_target():
    gt = torch.stack([_box(10, 0), _box(-5, 3)])[None]
    labels = torch.tensor([[0, 8]])
    anchors = torch.stack([_box(-5.2, 3.1), _box(30, 30), _box(10.1, 0.0)])[None]
    logits = torch.full((1, 3, 10), -4.0)
    _, assign = detection_loss([(logits, anchors, None)], gt, labels)
    assert assign.tolist() == [[1, -1, 0]]
    exact = torch.stack([_box(-5, 3), _box(30, 30), _box(10, 0)])[None]
    terms, _ = detection_loss([(logits, exact, None)], gt, labels)
    assert float(terms["det_box"]) < 1e-6


def test_map_loss_accepts_either_direction():
    line = torch.stack([torch.linspace(0, 19, 20), torch.zeros(20)], -1)
    gt = line[None, None]
    labels = torch.tensor([[2]])
    logits = torch.zeros(1, 1, 3)
    fwd = map_loss([(logits, line.reshape(1, 1, 40), None)], gt, labels)
    rev = map_loss([(logits, line.flip(0).reshape(1, 1, 40), None)], gt, labels)
    assert float(fwd["map_line"]) < 1e-6 and float(rev["map_line"]) < 1e-6


def test_plan_loss_uses_only_the_command_modes():
    gt = torch.stack([torch.arange(1, 7) * 1.0, torch.zeros(6)], -1)[None]
    plan = torch.zeros(1, 3, 6, 6, 2)
    plan[0, 2, 4] = gt[0]  # STRAIGHT mode 4 is exact
    plan[0, 0, 0] = gt[0]  # so is a RIGHT mode, which must not count
    scores = torch.zeros(1, 3, 6)
    terms = plan_loss(plan, scores, torch.tensor([2]), gt, torch.ones(1, 6, dtype=torch.bool))
    assert float(terms["plan_reg"]) < 1e-6
    assert math.isclose(float(terms["plan_cls"]), math.log(6), rel_tol=1e-5)  # uniform scores
    terms_left = plan_loss(plan, scores, torch.tensor([1]), gt, torch.ones(1, 6, dtype=torch.bool))
    assert float(terms_left["plan_reg"]) > 1.0


def test_motion_loss_is_relative_to_the_agent():
    # agent predicted at (10, 0), GT at (11, 0): same displacement -> zero regression loss
    fut_rel = torch.stack([torch.arange(1, 13) * 0.5, torch.zeros(12)], -1)
    motion = torch.zeros(1, 1, 6, 12, 2)
    motion[0, 0, 3] = fut_rel + torch.tensor([10.0, 0.0])
    gt_boxes = _box(11, 0)[None, None]
    terms = motion_loss(motion, torch.zeros(1, 1, 6), torch.tensor([[0]]), torch.tensor([[[10.0, 0.0]]]),
                        torch.tensor([[0]]), (fut_rel + torch.tensor([11.0, 0.0]))[None, None],
                        torch.ones(1, 1, 12, dtype=torch.bool), gt_boxes)
    assert float(terms["motion_reg"]) < 1e-6
    unmatched = motion_loss(motion, torch.zeros(1, 1, 6), torch.tensor([[0]]), torch.tensor([[[10.0, 0.0]]]),
                            torch.tensor([[-1]]), fut_rel[None, None], torch.ones(1, 1, 12, dtype=torch.bool),
                            gt_boxes)
    assert float(unmatched["motion_reg"]) == 0.0


def test_kmeans_finds_two_clusters_and_anchor_frames():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(0, 0.1, (50, 2)), rng.normal(5, 0.1, (50, 2))])
    c = np.sort(kmeans(x, 2)[:, 0])
    assert abs(c[0]) < 0.1 and abs(c[1] - 5) < 0.1
    # an agent heading +y (yaw 90°) moving 1 m/step along +y: in its own frame that's +x
    steps = np.arange(1, 13)
    fut = np.stack([np.full(12, 3.0), 2.0 + steps], -1)[None].repeat(6, 0)
    box = np.array([3.0, 2.0, 0, 0, 0, 0, 1.0, 0.0, 0, 0, 0])[None].repeat(6, 0)
    anchors = motion_anchors(fut, np.ones((6, 12), bool), box, np.zeros(6, int), 1, 6, 12)
    assert np.allclose(anchors[0, :, :, 0].numpy(), steps, atol=1e-2)  # repeated samples: jittered
    assert np.allclose(anchors[0, :, :, 1].numpy(), 0.0, atol=1e-2)
    ego = np.stack([np.arange(1, 7) * 1.0, np.zeros(6)], -1)[None].repeat(6, 0)
    pa = plan_anchors(ego, np.ones((6, 6), bool), np.full(6, 2), 3, 6, 6, fallback=np.zeros((3, 6, 6, 2)))
    assert pa.shape == (3, 6, 6, 2) and np.allclose(pa[2, :, -1, 0].numpy(), 6.0, atol=1e-2)


def test_detection_targets_leave_out_unobserved_and_out_of_range_boxes():
    from prismad.train.losses import labels_in_range
    from prismad.train.trainer import detection_targets

    boxes = torch.zeros(1, 4, 11)
    boxes[0, :, 0] = torch.tensor([5.0, 10.0, 50.0, 20.0])  # the third is beyond +-40 m
    labels = torch.tensor([[0, 8, 0, -1]])
    vis = torch.tensor([[120, 0, 40, 0]], dtype=torch.int32)
    assert labels_in_range(boxes, labels, 40.0).tolist() == [[0, 8, -1, -1]]
    assert labels_in_range(boxes, labels, 40.0, vis).tolist() == [[0, -1, -1, -1]]
    batch = {"gt_boxes": boxes, "gt_labels": labels, "gt_visible_px": vis}
    assert detection_targets(batch, 40.0).tolist() == [[0, -1, -1, -1]]
    assert detection_targets(batch, 40.0, "all").tolist() == [[0, 8, -1, -1]]
    # a batch that does not say (nuScenes: its converter keeps observed boxes only)
    assert detection_targets({"gt_boxes": boxes, "gt_labels": labels}, 40.0).tolist() == [[0, 8, -1, -1]]
    with pytest.raises(ValueError, match="detection targets"):
        detection_targets(batch, 40.0, "seen")


def test_velocity_weight_scales_only_the_velocity_error_of_the_box_l1():
    w = box_weights(4.0)
    assert w[8:10].tolist() == [4.0, 4.0] and torch.equal(w[:8], BOX_WEIGHTS[:8]) and w[10] == 0
    assert torch.equal(box_weights(), BOX_WEIGHTS)
    gt = torch.zeros(1, 1, 11)
    gt[0, 0, 7] = 1.0
    anchor = gt.clone()
    anchor[0, 0, 0] = 0.5  # x off by 0.5 (weight 2)
    anchor[0, 0, 8] = 1.5  # vx off by 1.5
    logits = torch.zeros(1, 1, 10)
    labels = torch.zeros(1, 1, dtype=torch.long)
    one, _ = detection_loss([(logits, anchor, None)], gt, labels)
    four, _ = detection_loss([(logits, anchor, None)], gt, labels, box_weights(4.0))
    assert math.isclose(float(one["det_box"]), 2 * 0.5 + 1.5, rel_tol=1e-6)
    assert math.isclose(float(four["det_box"]), 2 * 0.5 + 4 * 1.5, rel_tol=1e-6)


def test_forced_matching_keeps_a_carried_query_on_its_object_in_every_layer_but_the_first():
    # query 2 is nearest GT 0, but query 0 (a carried instance, further away) was matched to
    # that object last frame: from the second layer on it keeps it, and Hungarian matches the
    # rest (GT 1 -> query 1); the first layer (the learned anchors alone) is not forced
    gt = torch.stack([_box(10, 0), _box(-5, 3)])[None]
    labels = torch.tensor([[0, 8]])
    anchors = torch.stack([_box(12, 1), _box(-5.2, 3.1), _box(10.1, 0.0)])[None]
    logits = torch.full((1, 3, 10), -4.0)
    forced = torch.tensor([[0, -1, -1]])
    layer = (logits, anchors, None)
    _, plain = detection_loss([layer, layer], gt, labels)
    assert plain.tolist() == [[-1, 1, 0]]
    _, assign = detection_loss([layer, layer], gt, labels, forced=forced)
    assert assign.tolist() == [[0, 1, -1]]
    _, first_only = detection_loss([layer], gt, labels, forced=forced)
    assert first_only.tolist() == [[-1, 1, 0]]
    # the box loss follows the assignment: query 0 pays its 2 m + 1 m offset (x2 weights)
    terms_f, _ = detection_loss([layer, layer], gt, labels, forced=forced)
    terms_p, _ = detection_loss([layer, layer], gt, labels)
    assert float(terms_f["det_box"]) > float(terms_p["det_box"]) + 2.0


def test_forced_matching_ignores_padding_and_repeated_claims():
    gt = torch.stack([_box(10, 0), _box(-5, 3), _box(0, 0)])[None]
    labels = torch.tensor([[0, -1, 8]])  # row 1 is padding (not a target)
    anchors = torch.stack([_box(0.1, 0), _box(10, 0.2), _box(20, 20), _box(9.9, 0)])[None]
    logits = torch.full((1, 4, 10), -4.0)
    layer = (logits, anchors, None)
    # query 2 claims the padding row: ignored, Hungarian decides (query 3 is the nearest to row 0)
    forced = torch.tensor([[-1, -1, 1, -1]])
    _, a = detection_loss([layer, layer], gt, labels, forced=forced)
    assert a.tolist() == [[2, -1, -1, 0]]
    forced = torch.tensor([[-1, 0, -1, 0]])  # two claims of row 0: the first one wins
    _, a = detection_loss([layer, layer], gt, labels, forced=forced)
    assert a.tolist() == [[2, 0, -1, -1]]


def test_track_targets_follow_the_bank_slot_to_this_frames_gt_row():
    from prismad.train.losses import bank_track_ids, track_targets

    prev = torch.tensor([[7, 9, -1]])        # bank slots 0..2: GT ids 7, 9, none
    slot = torch.tensor([[1, 0, 2, -1]])     # queries 0..2 carried from slots 1, 0, 2; query 3 new
    gt_ids = torch.tensor([[9, 5, 7, -1]])
    labels = torch.tensor([[0, 1, -1, -1]])  # id 7 is here but not a target this frame
    assert track_targets(prev, slot, gt_ids, labels).tolist() == [[0, -1, -1, -1]]
    # and back: the final assignment gives the ids the kept bank instances carry on
    assign = torch.tensor([[0, -1, 1, -1]])
    keep = torch.tensor([[2, 0, 3]])
    assert bank_track_ids(assign, gt_ids, keep).tolist() == [[5, 9, -1]]


def test_a_gated_track_further_than_the_gate_is_matched_by_hungarian():
    gt = torch.stack([_box(10, 0), _box(-5, 3)])[None]
    labels = torch.tensor([[0, 8]])
    anchors = torch.stack([_box(12, 1), _box(-5.2, 3.1), _box(10.1, 0.0)])[None]  # query 0: 2.24 m off
    logits = torch.full((1, 3, 10), -4.0)
    layer = (logits, anchors, None)
    forced = torch.tensor([[0, -1, -1]])
    _, a = detection_loss([layer, layer], gt, labels, forced=forced, gate=3.0)
    assert a.tolist() == [[0, 1, -1]]  # within the gate: kept
    _, a = detection_loss([layer, layer], gt, labels, forced=forced, gate=2.0)
    assert a.tolist() == [[-1, 1, 0]]  # lost: Hungarian gives the object to the nearest query
