"""benchmarks/ego_motion_probe.py: the per-interval ego motion it feeds the blind MLP against
hand-computed poses (the values the model's state keeps), and the blind planner's schedules."""

from __future__ import annotations

import math

import numpy as np
import pytest

from benchmarks.ego_motion_probe import features
from prismad.eval.baselines import blind_plans, train_blind_planner
from prismad.geometry import se2_matrix


def _targets():
    # one scene of three frames: origin; (3, 4) turned 0.1 rad after 0.5 s; 2 m further along
    # the new heading, turned 0.2 rad more, after 0.4 s; then a new scene's first frame
    poses = [se2_matrix(0, 0, 0), se2_matrix(3, 4, 0.1),
             se2_matrix(3 + 2 * math.cos(0.1), 4 + 2 * math.sin(0.1), 0.3), se2_matrix(50, 0, 1.0)]
    return {"ego2world": np.stack(poses).astype(np.float64), "frame_index": np.array([0, 1, 2, 0]),
            "dt": np.array([0.0, 0.5, 0.4, 0.0])}


def test_intervals_match_hand_computed_motion_oldest_first():
    x = features(_targets(), 2)
    assert x.shape == (4, 8)
    first = [6.0, 8.0, math.sin(0.1) / 0.5, 1.0]  # frame 0 -> 1, in frame 0's axes
    second = [5.0, 0.0, math.sin(0.2) / 0.4, 1.0]  # frame 1 -> 2, in frame 1's axes
    np.testing.assert_allclose(x[1], [0, 0, 0, 0] + first, atol=1e-5)
    np.testing.assert_allclose(x[2], first + second, atol=1e-5)
    # a scene's first frame has no interval, whatever the frames before it in the array
    np.testing.assert_array_equal(x[0], np.zeros(8))
    np.testing.assert_array_equal(x[3], np.zeros(8))


def test_blind_planner_schedules_fit_a_learnable_rule_and_reject_unknown_ones():
    rng = np.random.default_rng(0)
    v = rng.uniform(2, 12, (512, 3)).astype(np.float32)
    cmd = rng.integers(0, 3, 512)
    future = (v[:, :1, None] * np.arange(1, 7)[None, :, None] * 0.5 * np.array([1.0, 0.0])).astype(np.float32)
    mask = np.ones((512, 6), bool)
    for schedule, steps in (("full-batch", 400), ("minibatch", 1500)):
        model = train_blind_planner(cmd, v, future, mask, epochs=steps, schedule=schedule)
        err = np.abs(blind_plans(model, cmd, v) - future).mean()
        assert err < 0.1 * np.abs(future).mean(), (schedule, err)
    with pytest.raises(ValueError, match="schedule"):
        train_blind_planner(cmd, v, future, mask, schedule="sgd")
