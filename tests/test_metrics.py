"""Open-loop planning metrics, NeuroNCAP scoring and the geometry helpers they use."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from prismad.metrics import (
    EGO_LENGTH,
    OpenLoopMetrics,
    aggregate_neuroncap,
    ego_boxes_corners,
    neuroncap_score,
    plan_collision,
    plan_l2,
    trajectory_collisions,
)
from prismad.geometry import box_corners_2d, boxes_intersect, yaw_from_trajectory

STEPS = np.arange(1, 7, dtype=np.float64)


def straight(x_step=2.0, y=0.0):
    """[6, 2] waypoints (x_step * t, y), t = 1..6."""
    return np.stack([x_step * STEPS, np.full(6, y)], -1)


def agents_from(list_of_boxes, n=1):
    """Agent arrays for one sample from [(step_index, cx, cy, length, width, yaw), ...]."""
    a = len(list_of_boxes)
    centers = np.zeros((n, a, 6, 2))
    yaws = np.zeros((n, a, 6))
    sizes = np.ones((n, a, 2))
    valid = np.zeros((n, a, 6), bool)
    for j, (t, cx, cy, length, width, yaw) in enumerate(list_of_boxes):
        centers[:, j, :] = (cx, cy)
        yaws[:, j, :] = yaw
        sizes[:, j] = (length, width)
        valid[:, j, t] = True
    return centers, yaws, sizes, valid


def no_agents(n):
    return np.zeros((n, 0, 6, 2)), np.zeros((n, 0, 6)), np.zeros((n, 0, 2)), np.zeros((n, 0, 6), bool)


# ----------------------------------------------------------------------------- L2


def l2_case():
    gt = np.stack([straight(1.0)] * 3)  # gt waypoints (t, 0)
    pred = gt.copy()
    # sample A: lateral offsets -> per-step errors 1, 1, 2, 2, 3, 3
    pred[0, :, 1] += [1, 1, 2, 2, 3, 3]
    # sample B: errors 1, 3, 0, 2, 1, 5 (the last one is a (3, 4) offset: sqrt(9 + 16) = 5)
    pred[1, :, 1] += [1, 3, 0, 2, 1, 4]
    pred[1, 5, 0] += 3
    # sample C: incomplete future (step 6 missing, NaN there) and a wild plan: skipped
    gt[2, 5] = np.nan
    pred[2] += 100.0
    mask = np.ones((3, 6), bool)
    mask[2, 5] = False
    return pred, gt, mask


def test_plan_l2_hand_computed_running_mean_and_skip():
    pred, gt, mask = l2_case()
    out = plan_l2(pred, gt, mask)
    # per-step mean over A and B: e = [(1+1)/2, (1+3)/2, (2+0)/2, (2+2)/2, (3+1)/2, (3+5)/2]
    #                               = [1, 2, 1, 2, 2, 4]
    # L2@1s = (1 + 2) / 2 = 1.5;  L2@2s = (1 + 2 + 1 + 2) / 4 = 1.5
    # L2@3s = (1 + 2 + 1 + 2 + 2 + 4) / 6 = 2.0;  avg = (1.5 + 1.5 + 2.0) / 3 = 5/3
    # (the errors *at* 1 s / 2 s / 3 s would be 2, 2, 4: the metric is not those)
    np.testing.assert_allclose(out["l2_per_step"], [1, 2, 1, 2, 2, 4])
    assert out["l2_1s"] == pytest.approx(1.5)
    assert out["l2_2s"] == pytest.approx(1.5)
    assert out["l2_3s"] == pytest.approx(2.0)
    assert out["l2_avg"] == pytest.approx(5.0 / 3.0)
    assert out["num_samples"] == 2 and out["num_skipped"] == 1


def test_plan_l2_mask_forms_torch_and_empty():
    pred, gt, mask = l2_case()
    ref = plan_l2(pred, gt, mask)
    # SparseDrive's per-coordinate mask [N, 6, 2] and torch tensors give the same result
    out = plan_l2(torch.from_numpy(pred).float(), torch.from_numpy(gt),
                  torch.from_numpy(np.repeat(mask[..., None], 2, -1)).float())
    assert out["l2_3s"] == pytest.approx(ref["l2_3s"], rel=1e-6)
    assert out["num_samples"] == 2
    empty = plan_l2(pred, gt, np.zeros((3, 6), bool))
    assert empty["num_samples"] == 0 and math.isnan(empty["l2_avg"])
    with pytest.raises(ValueError):
        plan_l2(pred[:, :5], gt[:, :5], mask[:, :5])


# ----------------------------------------------------------------------------- collision


def test_collision_needs_the_half_metre_offset():
    # Plan straight ahead at 4 m/s: waypoint 1 at (2, 0), yaw 0. Ego box centre (2.5, 0)
    # spans x in [2.5 - 2.042, 2.5 + 2.042] = [0.458, 4.542]; without the offset it would
    # span [-0.042, 4.042]. A 1 x 1 box centred at x = 4.792 spans [4.292, 5.292]: it is
    # hit only because of the 0.5 m offset.
    pred = straight(2.0)[None]
    gt = straight(2.0, y=6.0)[None]  # the GT drives 6 m to the left: never touches it
    agents = agents_from([(0, 4.792, 0.0, 1.0, 1.0, 0.0)])
    mask = np.ones((1, 6), bool)
    out = plan_collision(pred, gt, mask, *agents)
    # per step [100, 0, 0, 0, 0, 0] % -> @1s 100/2 = 50, @2s 100/4 = 25, @3s 100/6
    np.testing.assert_allclose(out["collision_per_step"], [100, 0, 0, 0, 0, 0])
    assert out["collision_1s"] == pytest.approx(50.0)
    assert out["collision_2s"] == pytest.approx(25.0)
    assert out["collision_3s"] == pytest.approx(100.0 / 6.0)
    assert out["collision_avg"] == pytest.approx((50 + 25 + 100 / 6) / 3)
    assert out["gt_collision_per_step"] == [0.0] * 6
    no_offset = plan_collision(pred, gt, mask, *agents, center_offset=0.0)
    assert no_offset["collision_avg"] == 0.0
    # the agent is valid only at step 1: the same box at step 2 (plan at x = 4.5) is ignored
    assert trajectory_collisions(pred, *agents).tolist() == [[True] + [False] * 5]


def test_collision_where_gt_collides_is_not_counted():
    pred = straight(2.0)[None]
    gt = straight(2.0, y=6.0)[None]
    # agent 1 (step 1): only the plan hits it (as above)
    # agent 2 (step 2): 2 m long, 8 m wide at (4.5, 3): y in [-1, 7] covers the plan's box at
    # (4.5, 0) and the GT's box at (4.5, 6): the GT collides there, so step 2 is not counted
    agents = agents_from([(0, 4.792, 0.0, 1.0, 1.0, 0.0), (1, 4.5, 3.0, 2.0, 8.0, 0.0)])
    mask = np.ones((1, 6), bool)
    assert trajectory_collisions(pred, *agents)[0, :2].tolist() == [True, True]
    assert trajectory_collisions(gt, *agents)[0, :2].tolist() == [False, True]
    out = plan_collision(pred, gt, mask, *agents)
    np.testing.assert_allclose(out["collision_per_step"], [100, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(out["gt_collision_per_step"], [0, 100, 0, 0, 0, 0])
    # GT identical to the plan: every planned collision coincides with a GT one -> 0 %
    same = plan_collision(pred, pred, mask, *agents)
    assert same["collision_avg"] == 0.0
    np.testing.assert_allclose(same["gt_collision_per_step"], [100, 100, 0, 0, 0, 0])


def test_collision_denominator_skip_and_invalid_agents():
    # 3 samples: #0 collides at step 1 (counted), #1 collides at step 1 together with its GT
    # (not counted, but still in the denominator), #2 has an incomplete future (skipped even
    # though its plan collides). Step-1 rate = 1 / 2 = 50 %.
    pred = np.stack([straight(2.0)] * 3)
    gt = np.stack([straight(2.0, y=6.0), straight(2.0), straight(2.0, y=6.0)])
    centers, yaws, sizes, valid = agents_from([(0, 4.792, 0.0, 1.0, 1.0, 0.0)], n=3)
    mask = np.ones((3, 6), bool)
    mask[2, 3] = False
    out = plan_collision(pred, gt, mask, centers, yaws, sizes, valid)
    assert out["num_samples"] == 2 and out["num_skipped"] == 1
    np.testing.assert_allclose(out["collision_per_step"], [50, 0, 0, 0, 0, 0])
    # an agent that is not valid never collides, whatever its box says
    out = plan_collision(pred, gt, mask, centers, yaws, sizes, np.zeros_like(valid))
    assert out["collision_avg"] == 0.0
    # no agents at all
    assert plan_collision(pred, gt, mask, *no_agents(3))["collision_avg"] == 0.0


def test_ego_box_heading_and_stationary_plan():
    # a plan going straight left (+y): box rotated by pi/2, its centre 0.5 m further along +y
    traj = np.stack([np.zeros(6), 2.0 * STEPS], -1)
    c = ego_boxes_corners(traj)
    centre = c[0].mean(0)
    np.testing.assert_allclose(centre, [0.0, 2.5], atol=1e-12)
    extent = c[0].max(0) - c[0].min(0)
    np.testing.assert_allclose(extent, [1.85, EGO_LENGTH], atol=1e-12)
    # a plan that barely moves (first-to-last < 0.5 m) faces +x whatever its wiggles
    still = np.stack([0.05 * STEPS, 0.05 * STEPS], -1)
    c = ego_boxes_corners(still)
    extent = c[2].max(0) - c[2].min(0)
    np.testing.assert_allclose(extent, [EGO_LENGTH, 1.85], atol=1e-12)
    np.testing.assert_allclose(c[2].mean(0), still[2] + [0.5, 0.0], atol=1e-12)


def test_accumulator_matches_one_shot_and_takes_torch():
    rng = np.random.default_rng(0)
    n, a = 17, 5
    gt = np.cumsum(rng.normal([1.5, 0.0], [0.5, 0.4], size=(n, 6, 2)), axis=1)
    pred = gt + rng.normal(0, 1.0, size=gt.shape)
    mask = rng.random((n, 6)) > 0.05
    centers = rng.uniform([-2, -6], [14, 6], size=(n, a, 6, 2))
    yaws = rng.uniform(-np.pi, np.pi, size=(n, a, 6))
    sizes = rng.uniform([1.0, 0.8], [5.0, 2.5], size=(n, a, 2))
    valid = rng.random((n, a, 6)) > 0.3
    ref = {**plan_l2(pred, gt, mask), **plan_collision(pred, gt, mask, centers, yaws, sizes, valid)}
    assert ref["collision_avg"] > 0.0  # the random case does exercise collisions
    acc = OpenLoopMetrics()
    for sl in (slice(0, 5), slice(5, 6), slice(6, n)):
        acc.update(*(torch.from_numpy(x[sl]) for x in (pred, gt, mask, centers, yaws, sizes, valid)))
    got = acc.compute()
    for key in ("l2_1s", "l2_2s", "l2_3s", "l2_avg",
                "collision_1s", "collision_2s", "collision_3s", "collision_avg"):
        assert got[key] == pytest.approx(ref[key], rel=1e-9, abs=1e-12), key
    assert got["num_samples"] == ref["num_samples"] and got["num_skipped"] == ref["num_skipped"]
    acc.reset()
    assert acc.compute()["num_samples"] == 0


# ----------------------------------------------------------------------------- yaw


def test_yaw_straight_turn_and_stationary():
    np.testing.assert_allclose(yaw_from_trajectory(straight(2.0)), np.zeros(6), atol=1e-12)
    np.testing.assert_allclose(yaw_from_trajectory(straight(-2.0)), np.full(6, np.pi))
    # a 90 degree left turn: p = (1,0), (2,0), (2,1), (2,2), origin prepended
    #   i=0: p1 - origin = (2, 0) -> 0;   i=1: p2 - p0 = (1, 1) -> pi/4
    #   i=2: p3 - p1 = (0, 2) -> pi/2;    i=3 (last, backward): p3 - p2 = (0, 1) -> pi/2
    turn = np.array([[1.0, 0.0], [2.0, 0.0], [2.0, 1.0], [2.0, 2.0]])
    np.testing.assert_allclose(yaw_from_trajectory(turn), [0, np.pi / 4, np.pi / 2, np.pi / 2])
    # near-stationary: first-to-last displacement 0.25 * sqrt(2) = 0.354 < 0.5 -> all 0,
    # although it creeps at 45 degrees; 0.6 m along +y is enough to get pi/2
    creep = np.stack([0.05 * STEPS, 0.05 * STEPS], -1)
    np.testing.assert_allclose(yaw_from_trajectory(creep), np.zeros(6))
    move = np.stack([np.zeros(6), 0.12 * STEPS], -1)  # |p6 - p1| = 0.6
    np.testing.assert_allclose(yaw_from_trajectory(move), np.full(6, np.pi / 2))
    # batched, with the rule applied per trajectory
    both = yaw_from_trajectory(np.stack([creep, move]))
    assert both.shape == (2, 6)
    np.testing.assert_allclose(both[:, 0], [0.0, np.pi / 2])


# ----------------------------------------------------------------------------- SAT


def _rot(v, yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def test_boxes_intersect_rotated_touch_overlap_separate():
    yaw = math.radians(30.0)
    a = box_corners_2d(0.0, 0.0, 2.0, 1.0, yaw)
    # the same box moved by exactly its length along its own (rotated) x axis: edges touch
    for d, expect in ((2.0, True), (1.9, True), (2.01, False)):
        off = _rot([d, 0.0], yaw)
        b = box_corners_2d(off[0], off[1], 2.0, 1.0, yaw)
        assert bool(boxes_intersect(a, b)) is expect, d
        assert bool(boxes_intersect(b, a)) is expect, d
    # two diamonds (unit squares at 45 degrees) touching corner to corner at (sqrt2/2, 0)
    d1 = box_corners_2d(0.0, 0.0, 1.0, 1.0, np.pi / 4)
    d2 = box_corners_2d(math.sqrt(2.0), 0.0, 1.0, 1.0, np.pi / 4)
    assert boxes_intersect(d1, d2)
    d3 = box_corners_2d(math.sqrt(2.0) + 0.01, 0.0, 1.0, 1.0, np.pi / 4)
    assert not boxes_intersect(d1, d3)


def test_boxes_intersect_separated_only_along_the_rotated_boxs_axis():
    # A: axis-aligned unit square. B: unit square at 45 degrees centred at (1, 1).
    # On A's axes B spans [1 - 0.707, 1 + 0.707] = [0.293, 1.707], overlapping A's [-0.5, 0.5]
    # on both x and y (their bounding boxes overlap). On B's axis (1, 1)/sqrt2, A spans
    # [-0.707, 0.707] and B spans sqrt2 +- 0.5 = [0.914, 1.914]: separated there only.
    a = box_corners_2d(0.0, 0.0, 1.0, 1.0, 0.0)
    b = box_corners_2d(1.0, 1.0, 1.0, 1.0, np.pi / 4)
    assert (b.min(0) < a.max(0)).all()  # the bounding boxes do overlap
    assert not boxes_intersect(a, b)
    assert not boxes_intersect(b, a)
    # closer along the diagonal (0.8 < 0.854 = (0.5 + 0.707) / sqrt2) they do overlap
    b2 = box_corners_2d(0.8, 0.8, 1.0, 1.0, np.pi / 4)
    assert boxes_intersect(a, b2) and boxes_intersect(b2, a)


def _segments_cross(p1, p2, q1, q2):
    def orient(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    o1, o2 = orient(p1, p2, q1), orient(p1, p2, q2)
    o3, o4 = orient(q1, q2, p1), orient(q1, q2, p2)
    return (o1 * o2 < 0) and (o3 * o4 < 0)


def _inside(pt, poly):  # convex, counter-clockwise
    return all((poly[(i + 1) % 4][0] - poly[i][0]) * (pt[1] - poly[i][1])
               - (poly[(i + 1) % 4][1] - poly[i][1]) * (pt[0] - poly[i][0]) >= 0 for i in range(4))


def test_boxes_intersect_agrees_with_edge_crossing_reference_batched():
    rng = np.random.default_rng(1)
    n = 300
    ca = box_corners_2d(0.0, 0.0, rng.uniform(0.5, 5, n), rng.uniform(0.5, 3, n),
                        rng.uniform(-np.pi, np.pi, n))
    cb = box_corners_2d(rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.uniform(0.5, 5, n),
                        rng.uniform(0.5, 3, n), rng.uniform(-np.pi, np.pi, n))
    got = boxes_intersect(ca, cb)
    assert got.shape == (n,)
    ref = np.array([
        any(_segments_cross(p[i], p[(i + 1) % 4], q[j], q[(j + 1) % 4])
            for i in range(4) for j in range(4))
        or _inside(p[0], q) or _inside(q[0], p)
        for p, q in zip(ca, cb)
    ])
    assert 0 < ref.sum() < n
    np.testing.assert_array_equal(got, ref)
    # broadcasting: one box against many
    assert boxes_intersect(ca[:1], cb).shape == (n,)


# ----------------------------------------------------------------------------- NeuroNCAP


def test_neuroncap_score_formula():
    assert neuroncap_score(False) == 5.0
    assert neuroncap_score(False, 7.0, 3.0) == 5.0
    assert neuroncap_score(True, 0.0, 8.0) == 4.0
    assert neuroncap_score(True, 4.0, 8.0) == pytest.approx(2.0)
    assert neuroncap_score(True, 6.0, 8.0) == pytest.approx(1.0)
    assert neuroncap_score(True, 8.0, 8.0) == 0.0
    assert neuroncap_score(True, 12.0, 8.0) == 0.0  # clamped at 0
    with pytest.raises(ValueError):
        neuroncap_score(True, 1.0, 0.0)
    with pytest.raises(ValueError):
        neuroncap_score(True)


def test_aggregate_neuroncap_runs_then_scenes_then_categories():
    def run(cat, scene, collided, vi=None, vr=8.0):
        return {"category": cat, "scene": scene, "collided": collided,
                "impact_speed": vi, "reference_impact_speed": vr}

    runs = [
        run("stationary", "0103", False),                        # 5
        run("stationary", "0106", True, 8.0),                    # 0
        run("stationary", "0106", True, 10.0),                   # 0 (clamped)
        run("stationary", "0106", True, 9.0),                    # 0
        run("frontal", "0103", False),                           # 5
        run("frontal", "0103", True, 6.0),                       # 4 * (1 - 6/8) = 1
        {"category": "side", "scene": "0110", "collided": True, "score": 2.0},  # given
    ]
    out = aggregate_neuroncap(runs)
    # scenes: stationary/0103 = 5, stationary/0106 = 0, frontal/0103 = (5 + 1)/2 = 3,
    #         side/0110 = 2
    # categories: stationary = (5 + 0)/2 = 2.5, frontal = 3, side = 2 -> score 7.5/3 = 2.5
    # a flat mean over runs would be (5+0+0+0+5+1+2)/7 = 13/7 = 1.857, and runs -> categories
    # without scenes (5/4 + 3 + 2)/3 = 2.083: the order matters.
    assert out["score"] == pytest.approx(2.5)
    assert out["flat_score"] == pytest.approx(13 / 7)
    assert out["per_category"]["stationary"]["score"] == pytest.approx(2.5)
    assert out["per_category"]["stationary"]["num_scenes"] == 2
    assert out["per_category"]["stationary"]["num_runs"] == 4
    assert out["per_scene"]["frontal/0103"]["score"] == pytest.approx(3.0)
    assert out["per_scene"]["stationary/0103"]["num_runs"] == 1  # same scene id, other category
    # collision rate, same order: stationary (0 + 100)/2 = 50, frontal 50, side 100 -> 66.67 %
    # (flat: 5 of 7 runs = 71.4 %)
    assert out["collision_rate"] == pytest.approx(200 / 3)
    assert out["flat_collision_rate"] == pytest.approx(500 / 7)
    assert out["num_runs"] == 7
    with pytest.raises(ValueError):
        aggregate_neuroncap([run("rear", "0001", False)])
    with pytest.raises(ValueError):
        aggregate_neuroncap([])


def test_trajectory_collisions_equal_all_pairs_sat():
    # the circle prefilter must not change the result of the exact all-pairs test
    rng = np.random.default_rng(2)
    n, a = 40, 12
    traj = np.cumsum(rng.normal([1.5, 0.0], [0.6, 0.5], size=(n, 6, 2)), axis=1)
    centers = rng.uniform([-3, -5], [12, 5], size=(n, a, 6, 2))
    yaws = rng.uniform(-np.pi, np.pi, size=(n, a, 6))
    sizes = rng.uniform([0.5, 0.5], [6.0, 2.5], size=(n, a, 6, 2))  # per-step sizes
    valid = rng.random((n, a, 6)) > 0.2
    centers[~valid] = np.nan  # invalid agents may carry garbage
    got = trajectory_collisions(traj, centers, yaws, sizes, valid)
    ego = ego_boxes_corners(traj)
    boxes = box_corners_2d(np.nan_to_num(centers[..., 0]), np.nan_to_num(centers[..., 1]),
                           sizes[..., 0], sizes[..., 1], yaws)
    ref = (boxes_intersect(ego[:, None], boxes) & valid).any(1)
    assert 0 < ref.sum() < ref.size
    np.testing.assert_array_equal(got, ref)


# -- perception quality ----------------------------------------------------------------------

def test_average_precision_hand_computed():
    from prismad.eval.perception_metrics import average_precision

    # scores 0.9 TP, 0.8 FP, 0.7 TP; 2 GT -> P/R: (1, .5), (.5, .5), (.67, 1)
    # monotone precision: 1 on (0, .5], .667 on (.5, 1] -> AP = .5 + .5 * 2/3
    assert average_precision(np.array([0.9, 0.8, 0.7]), np.array([True, False, True]), 2) == pytest.approx(0.5 + 1 / 3)
    assert average_precision(np.array([0.9]), np.array([True]), 1) == 1.0
    assert average_precision(np.zeros(0), np.zeros(0, bool), 3) == 0.0
    assert np.isnan(average_precision(np.array([0.5]), np.array([False]), 0))


def test_detection_map_matches_by_class_distance_and_score():
    from prismad.eval.perception_metrics import detection_map

    gt = np.array([[10.0, 0.0], [20.0, 5.0]])
    frame = {"gt": gt, "gt_label": np.array([0, 0]),
             # a hit at 0.3 m, a duplicate of it with a lower score, one 3 m off, one of another class
             "pred": np.array([[10.3, 0.0], [10.1, 0.0], [23.0, 5.0], [20.0, 5.0]]),
             "pred_label": np.array([0, 0, 0, 1]), "pred_score": np.array([0.9, 0.5, 0.8, 0.99])}
    res = detection_map([frame], num_classes=2)
    assert set(res["per_class"]) == {0}  # class 1 has no GT: not averaged
    ap = res["per_class"][0]["ap_by_threshold"]
    # 0.5 m and 1 m: TP(0.9), FP(0.8), FP(0.5dup) -> AP 0.5; 4 m: TP, TP, FP -> 1.0; 2 m as 1 m
    assert ap == [0.5, 0.5, 0.5, 1.0]
    assert res["map"] == pytest.approx(0.625)


def test_chamfer_distance_of_shifted_and_reversed_polylines():
    from prismad.eval.perception_metrics import chamfer_distance, map_map

    line = np.stack([np.linspace(0, 10, 20), np.zeros(20)], -1)
    shifted = line + np.array([0.0, 0.7])
    d = chamfer_distance(np.stack([shifted, line[::-1]]), line[None])
    assert d[0, 0] == pytest.approx(0.7) and d[1, 0] == pytest.approx(0.0)
    res = map_map([{"pred": shifted[None], "pred_label": np.array([0]), "pred_score": np.array([0.9]),
                    "gt": line[None], "gt_label": np.array([0])}], num_classes=3)
    assert res["per_class"][0]["ap_by_threshold"] == [0.0, 1.0, 1.0]  # 0.7 m: misses only at 0.5 m


def test_steering_from_yaw_rate_is_the_bicycle_model_above_one_metre_per_second():
    from prismad.config import MIN_STEER_SPEED, WHEELBASE, steering_from_yaw_rate

    assert WHEELBASE == 2.588 and MIN_STEER_SPEED == 1.0
    # 0.1 rad/s at 5 m/s: curvature 0.02 /m, road-wheel angle atan(2.588 * 0.02)
    assert math.isclose(steering_from_yaw_rate(0.1, 5.0), math.atan(0.05176), rel_tol=1e-12)
    assert math.isclose(steering_from_yaw_rate(-0.1, 5.0), -math.atan(0.05176), rel_tol=1e-12)
    assert math.isclose(steering_from_yaw_rate(0.1, -2.0), math.atan(-0.1294), rel_tol=1e-12)
    assert steering_from_yaw_rate(0.5, 0.99) == 0.0 and steering_from_yaw_rate(0.5, 0.0) == 0.0
    assert steering_from_yaw_rate(0.5, 1.0) == math.atan(2.588 * 0.5)


def test_query_class_decoding_and_the_observed_boxes_metric():
    """perception_quality on hand-made outputs: the second query's best class is car (0.6) but
    it sits on the truck, so only its truck score (0.5) can find the truck; the car at 30 m is
    unobserved, so it counts against car AP in ``detection`` and not in ``detection_observed``."""
    import torch

    from prismad.config import DET_CLASSES, MAP_CLASSES
    from prismad.eval.evaluate import _instances, perception_quality

    car, truck = DET_CLASSES.index("car"), DET_CLASSES.index("truck")
    k = len(DET_CLASSES)

    def logit(p):
        return float(np.log(p / (1 - p)))

    logits = torch.full((1, 2, k), logit(0.01))
    logits[0, 0, car] = logit(0.9)
    logits[0, 1, car], logits[0, 1, truck] = logit(0.6), logit(0.5)
    anchor = torch.zeros(1, 2, 11)
    anchor[0, :, 0] = torch.tensor([10.2, 20.1])
    anchor[0, 0, 8] = 2.0  # the car's vx
    map_logits = torch.full((1, 1, len(MAP_CLASSES)), logit(0.01))
    aux = {"det": {"anchor": anchor, "logits": logits},
           "map": {"anchor": torch.zeros(1, 1, 40), "logits": map_logits}}
    inst = _instances(aux, 1)
    assert len(inst) == 1 and len(inst[0]["det_label"]) == 2 * k  # one prediction per class

    gt_boxes = np.zeros((4, 11), np.float32)
    gt_boxes[:3, 0] = [10.0, 20.0, 30.0]
    gt_boxes[0, 8] = 5.0
    targets = {"gt_boxes": gt_boxes, "gt_labels": np.array([car, truck, car, -1]),
               "gt_visible_px": np.array([300, 80, 0, 0], np.int32),
               "gt_map_polylines": np.zeros((1, 20, 2), np.float32), "gt_map_labels": np.array([-1])}

    class OneFrame:
        def targets(self, idx):
            return targets

    q = perception_quality(inst, OneFrame(), [0], 40.0)
    det, obs = q["detection"]["per_class"], q["detection_observed"]["per_class"]
    # car: TP (0.9) then FP (the truck's 0.6): recall 1/2 of two GT, 1/1 of the one observed
    assert det["car"]["ap_by_threshold"] == [0.5, 0.5, 0.5, 0.5] and det["car"]["num_gt"] == 2
    assert obs["car"]["ap_by_threshold"] == [1.0, 1.0, 1.0, 1.0] and obs["car"]["num_gt"] == 1
    # truck: found by the second query's truck score; best-class decoding would give 0
    assert det["truck"]["ap"] == 1.0 and obs["truck"]["ap"] == 1.0
    assert q["detection"]["map"] == pytest.approx(0.75) and q["detection_observed"]["map"] == 1.0
    # velocity: the car matched at 0.2 m (|2 - 5| = 3 m/s), the truck by its truck score (0)
    assert q["velocity"]["per_class"] == {"car": {"ave": 3.0, "matches": 1}, "truck": {"ave": 0.0, "matches": 1}}
    assert q["velocity"]["mave"] == 1.5
    assert "carried" not in q["velocity"]  # outputs without instance-bank slots: no split
    # with slots: the car query (slot 3) was carried, the other (-1) is new; the one moving
    # match (the car, 2 against 5 m/s) counts as carried
    aux["det"]["slot"] = torch.tensor([[3, -1]])
    v = perception_quality(_instances(aux, 1), OneFrame(), [0], 40.0)["velocity"]
    assert v["carried"] == {"moving_matches": 1, "moving_pred_speed": 2.0, "moving_gt_speed": 5.0}
    assert v["new"]["moving_matches"] == 0
    # without the pixel counts (nuScenes targets), only the metric over every box
    del targets["gt_visible_px"]
    assert "detection_observed" not in perception_quality(inst, OneFrame(), [0], 40.0)


def test_velocity_error_against_a_hand_computed_case():
    from prismad.eval.perception_metrics import velocity_error

    names = ("car", "truck", "barrier")
    frame = {
        "pred": np.array([[10.0, 0.0], [20.5, 0.0], [30.0, 0.0], [40.0, 5.0], [50.0, 0.0]]),
        "pred_label": np.array([0, 0, 0, 1, 2]),
        "pred_score": np.array([0.9, 0.8, 0.2, 0.7, 0.9]),
        "pred_vel": np.array([[1.0, 0.0], [0.0, 0.0], [9.0, 9.0], [3.0, 4.0], [5.0, 0.0]]),
        "gt": np.array([[10.5, 0.0], [20.0, 0.0], [30.0, 0.0], [40.0, 0.0], [50.0, 0.0]]),
        "gt_label": np.array([0, 0, 0, 1, 2]),
        "gt_vel": np.array([[4.0, 0.0], [0.0, 0.0], [8.0, 0.0], [0.0, 0.0], [0.0, 0.0]]),
    }
    v = velocity_error([frame], 3, names, skip=("barrier",))
    # car: matches 0 -> 0 (|1 - 4| = 3) and 1 -> 1 (0); the third is below the score; the truck
    # is 5 m off (no match at 2 m); the barrier is skipped
    assert v["per_class"] == {"car": {"ave": 1.5, "matches": 2}}
    assert v["mave"] == 1.5
    assert v["moving_matches"] == 1 and v["moving_pred_speed"] == 1.0 and v["moving_gt_speed"] == 4.0


def test_velocity_error_splits_the_moving_matches_into_carried_and_new():
    from prismad.eval.perception_metrics import velocity_error

    frame = {
        "pred": np.array([[10.0, 0.0], [20.0, 0.0], [30.0, 0.0], [40.0, 0.0]]),
        "pred_label": np.array([0, 0, 0, 0]),
        "pred_score": np.array([0.9, 0.8, 0.7, 0.6]),
        "pred_vel": np.array([[3.0, 0.0], [1.0, 0.0], [0.0, 2.0], [0.0, 0.0]]),
        "pred_carried": np.array([True, False, False, True]),
        "gt": np.array([[10.0, 0.5], [20.0, 0.0], [30.0, 0.0], [40.0, 0.0]]),
        "gt_label": np.array([0, 0, 0, 0]),
        "gt_vel": np.array([[4.0, 0.0], [5.0, 0.0], [0.0, 6.0], [0.2, 0.0]]),
    }
    v = velocity_error([frame], 1, ("car",))
    # moving: the carried car (3 against 4 m/s) and two new ones (1 against 5, 2 against 6);
    # the fourth GT moves at 0.2 m/s, below the 0.5 m/s of "moving"
    assert v["carried"] == {"moving_matches": 1, "moving_pred_speed": 3.0, "moving_gt_speed": 4.0}
    assert v["new"] == {"moving_matches": 2, "moving_pred_speed": 1.5, "moving_gt_speed": 5.5}
    assert v["moving_matches"] == 3 and v["moving_pred_speed"] == 2.0 and v["moving_gt_speed"] == 5.0
    # without the flag on every frame there is no split
    del frame["pred_carried"]
    assert "carried" not in velocity_error([frame], 1, ("car",))
