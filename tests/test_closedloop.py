"""Closed loop (NeuroNCAP protocol): score, controller, baselines, scenarios, HTTP loop, CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from prismad.closedloop import runner as R
from prismad.closedloop.baselines import FRONT_BUMPER, RuleBased, corridor_ttc
from prismad.closedloop.controller import (KinematicBicycle, TrajectoryTracker, VehicleState,
                                           plan_to_world, to_ego)
from prismad.closedloop.scenarios import (BASE_SCENES, CATEGORIES, Scenario, draw_scenario,
                                          nominal)
from prismad.metrics import aggregate_neuroncap, neuroncap_score


# -- score ---------------------------------------------------------------------------------
def test_score_formula_hand_made_cases():
    assert neuroncap_score(False) == 5.0
    assert neuroncap_score(True, 5.0, 10.0) == pytest.approx(2.0)  # half the reference speed
    assert neuroncap_score(True, 10.0, 10.0) == 0.0
    assert neuroncap_score(True, 12.0, 10.0) == 0.0  # never negative
    assert R.score_run({"collided": True, "impact_speed": 3.0}, {"impact_speed": 6.0}) == pytest.approx(2.0)
    assert R.score_run({"collided": False, "impact_speed": None}, {"impact_speed": 6.0}) == 5.0


def test_aggregation_runs_then_scenes_then_categories():
    runs = [  # stationary: scene a (5, 5) -> 5, scene b (2) -> 2: category 3.5
        {"category": "stationary", "scene": "a", "collided": False, "score": 5.0},
        {"category": "stationary", "scene": "a", "collided": False, "score": 5.0},
        {"category": "stationary", "scene": "b", "collided": True, "score": 2.0},
        {"category": "frontal", "scene": "a", "collided": True, "impact_speed": 4.0,
         "reference_impact_speed": 8.0},  # 2.0
        {"category": "side", "scene": "c", "collided": True, "score": 0.0},
    ]
    agg = aggregate_neuroncap(runs)
    assert agg["per_category"]["stationary"]["score"] == pytest.approx(3.5)
    assert agg["per_category"]["stationary"]["collision_rate"] == pytest.approx(50.0)
    assert agg["score"] == pytest.approx((3.5 + 2.0 + 0.0) / 3)
    assert agg["collision_rate"] == pytest.approx((50.0 + 100.0 + 100.0) / 3)


# -- controller ----------------------------------------------------------------------------
def _track(ref_fn, state: VehicleState, duration: float):
    """A perfect planner (the reference sampled at 0.5 s ... 3 s) replanned every 0.5 s,
    tracked at 10 Hz on the bicycle integrated at 0.05 s, like the closed loop."""
    bike, tracker = KinematicBicycle(), TrajectoryTracker()
    t, out, u = 0.0, [], (0.0, 0.0)
    for i in range(int(round(duration / 0.05))):
        if i % 10 == 0:
            pts = np.array([ref_fn(t + 0.5 * k)[:2] for k in range(1, 7)])
            pose = (state.x, state.y, state.yaw)
            tracker.set_plan(to_ego(pts, pose), pose, t)
        if i % 2 == 0:
            u = tracker.control(state, t)
        state = bike.step(state, *u, 0.05)
        t += 0.05
        out.append((t, state.x, state.y, state.v, *ref_fn(t)))
    return np.array(out)  # t, x, y, v, ref x, ref y, ref yaw, ref v


def test_controller_tracks_a_straight_reference():
    # 10 m/s along x; the ego starts 0.5 m off to the left and 1 m/s slow
    log = _track(lambda t: (10.0 * t, 0.0, 0.0, 10.0), VehicleState(0.0, 0.5, 0.0, 9.0), 8.0)
    settled = log[log[:, 0] >= 3.0]
    assert np.abs(settled[:, 2]).max() < 0.05  # cross-track error, m
    assert np.abs(settled[:, 1] - settled[:, 4]).max() < 0.1  # along-track error, m
    assert np.abs(settled[:, 3] - 10.0).max() < 0.1  # speed error, m/s
    assert np.abs(log[:, 2]).max() <= 0.5 + 1e-9  # no overshoot beyond the initial offset


def test_controller_tracks_a_curved_reference():
    radius, speed = 25.0, 8.0  # 2.6 m/s^2 of lateral acceleration
    w = speed / radius

    def circle(t):
        return radius * math.sin(w * t), radius * (1 - math.cos(w * t)), w * t, speed

    log = _track(circle, VehicleState(0.0, 0.0, 0.0, speed), 10.0)
    radial = np.hypot(log[:, 1], log[:, 2] - radius) - radius
    assert np.abs(radial).max() < 0.15  # cross-track error on the arc, m
    assert np.hypot(log[:, 1] - log[:, 4], log[:, 2] - log[:, 5]).max() < 0.3  # position error
    assert np.abs(log[:, 3] - speed).max() < 0.1


def test_controller_follows_a_braking_plan_and_a_stop():
    def brake(t):  # 10 m/s, 4 m/s^2 to a stop at 2.5 s (12.5 m)
        tt = min(t, 2.5)
        return 10 * tt - 2 * tt * tt, 0.0, 0.0, max(0.0, 10 - 4 * t)

    log = _track(brake, VehicleState(0.0, 0.0, 0.0, 10.0), 5.0)
    assert log[-1, 3] == 0.0
    assert abs(log[-1, 1] - 12.5) < 0.3  # stops within 0.3 m of the planned point
    # a plan that does not move is a full stop with straight wheels
    tracker = TrajectoryTracker()
    tracker.set_plan(np.zeros((6, 2)), (0.0, 0.0, 0.0), 0.0)
    a, steer = tracker.control(VehicleState(0.0, 0.0, 0.0, 5.0), 0.1)
    assert a == -8.0 and steer == 0.0


def test_bicycle_and_frames():
    bike = KinematicBicycle()
    s = bike.step(VehicleState(0.0, 0.0, 0.0, 1.0), -8.0, 0.0, 0.5)  # stops inside the step
    assert s.v == 0.0 and s.x == pytest.approx(1.0 / 16.0)
    pose = (3.0, -2.0, 0.7)
    pts = np.array([[1.0, 2.0], [5.0, -1.0]])
    np.testing.assert_allclose(to_ego(plan_to_world(pts, pose), pose), pts, atol=1e-12)


# -- rule-based corridor -------------------------------------------------------------------
def test_corridor_ttc_hand_cases():
    ego = VehicleState(0.0, 0.0, 0.0, 10.0)
    box = lambda x, y, yaw=0.0: [x, y, 4.0, 2.0, yaw]  # noqa: E731
    # a stopped car whose rear is 20 m ahead of the bumper: TTC 2 s
    ttc = corridor_ttc(ego, np.array([box(FRONT_BUMPER + 22.0, 0.0)]), np.zeros((1, 2)))
    assert ttc == pytest.approx(2.0)
    # the same car 3.6 m to the side (its near edge 2.6 m > 2.5 m): outside the corridor
    assert corridor_ttc(ego, np.array([box(FRONT_BUMPER + 22.0, 3.6)]), np.zeros((1, 2))) == math.inf
    # a car driving away faster than the ego: never closes
    assert corridor_ttc(ego, np.array([box(20.0, 0.0)]), np.array([[12.0, 0.0]])) == math.inf
    # a crossing car (yaw 90 degrees) straddling the corridor with its corners outside
    ttc = corridor_ttc(ego, np.array([[FRONT_BUMPER + 11.0, 0.0, 8.0, 1.0, math.pi / 2]]), np.zeros((1, 2)))
    assert ttc == pytest.approx(1.05)
    # behind the corridor's start (2 m ahead of the rear axle): ignored
    assert corridor_ttc(ego, np.array([box(-5.0, 0.0)]), np.zeros((1, 2))) == math.inf


# -- scenarios -----------------------------------------------------------------------------
def test_scenarios_are_seeded_and_jittered():
    for cat in CATEGORIES:
        assert len(BASE_SCENES[cat]) >= 3, cat
    base = BASE_SCENES["frontal"][0]
    a, b = draw_scenario(base, 7, 0, 0), draw_scenario(base, 7, 0, 0)
    assert a == b
    c = draw_scenario(base, 7, 1, 0)
    assert (a.lateral, a.yaw) != (c.lateral, c.yaw)
    assert abs(a.start_sample - base.start_sample) <= 1 and abs(a.lateral) <= 0.5
    assert Scenario.from_dict(a.to_dict()) == a


@pytest.fixture(scope="module")
def stationary():
    return nominal(BASE_SCENES["stationary"][0])


def test_no_reaction_run_collides_in_a_stationary_scenario(stationary):
    res = R.run_episode(R.Episode(stationary), R.NoReaction())
    assert res["collided"] and res["collided_with_target"]
    assert res["impact_speed"] > 4.0
    assert 2.5 <= res["impact_time"] <= 6.0


def test_rule_based_brakes_before_a_stationary_car(stationary):
    policy = RuleBased()
    res = R.run_episode(R.Episode(stationary), policy)
    assert not res["collided"]
    assert res["final_speed"] < 1.0 and policy.braking_time > 0.5


# -- the loop over HTTP --------------------------------------------------------------------
@pytest.fixture(scope="module")
def xs_checkpoint(tmp_path_factory):
    from prismad.checkpoint import save_checkpoint
    from prismad.config import get_config
    from prismad.model.prismad import PrismAD

    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("xs_ckpt")
    save_checkpoint(PrismAD(get_config("xs")).eval(), out)
    return out


def test_fixed_top_k_planner_overrides_the_request():
    from prismad.commands.closed_loop import FixedTopKPlanner

    class Inner:
        model_id, cfg = "m", None

        def plan(self, inputs, state):
            self.seen = inputs["top_k"].copy()
            return {}, state

    inner = Inner()
    p = FixedTopKPlanner(inner, 1)
    p.plan({"top_k": np.array([3, 2])}, {})
    assert inner.seen.tolist() == [1, 1] and p.model_id == "m-top1" and p.cfg is None


def test_loop_talks_to_a_loopback_server(xs_checkpoint, stationary, tmp_path):
    from prismad.commands.closed_loop import load_planner
    from serving.loopback import planner_server
    from prismad.closedloop.client import NeuroNCAPClient
    from prismad.closedloop.plots import strip_figure

    short = Scenario.from_dict(dict(stationary.to_dict(), duration=1.5))  # 2 priming + 1 step
    with planner_server(load_planner(xs_checkpoint, threads=1)) as url:
        with NeuroNCAPClient(url) as client:
            client.wait_alive(30)
            policy = R.ServerPolicy(client, record=True)
            ep = R.Episode(short, render_hw=(36, 64))
            res = R.run_episode(ep, policy)
            assert client.requests == 3
            assert not res["collided"] and res["end_time"] == pytest.approx(1.5)
            plans = [np.asarray(f["plan"]) for f in policy.frames]
            assert all(p.shape == (6, 2) for p in plans)
            assert [f["active"] for f in policy.frames] == [False, False, True]
            assert policy.frames[-1]["command"] in (0, 1, 2)
            # the tracker follows the last answer, taken at the ego pose of t = 1.0 s
            assert policy.tracker.ref is not None and policy.tracker.ref.t0 == pytest.approx(1.0)
            png = strip_figure({"frames": policy.frames, "result": dict(res, score=5.0),
                                "scenario": short.to_dict(), "policy": "xs",
                                "map_lines": policy.map_lines}, tmp_path / "strip.png")
            assert png.stat().st_size > 1000
            # a second run starts a new sequence (/reset) on the same server
            res2 = R.run_episode(R.Episode(short, render_hw=(36, 64)), R.ServerPolicy(client))
            assert client.requests == 6 and res2["end_time"] == pytest.approx(1.5)


def test_cli_end_to_end_and_errors(xs_checkpoint, tmp_path, capsys):
    from prismad.cli import main

    out = tmp_path / "cl.json"
    md = tmp_path / "cl.md"
    rc = main(["closed-loop", "--checkpoint", str(xs_checkpoint), "--scenarios", "stationary",
               "--scenes", "1", "--runs", "1", "--seed", "3", "--image-size", "64x36",
               "--threads", "1", "--top-k", "1,3", "--json", str(out), "--markdown", str(md),
               "--quiet"])
    assert rc == 0
    data = json.loads(out.read_text())
    names = [r["name"] for r in data["table"]]
    assert names == ["no_reaction", "rule_based", "prismad_top1", "prismad_top3"]
    assert data["table"][0]["score"] == 0.0 and data["table"][0]["collision_rate"] == 100.0
    assert data["results"]["prismad_top1"]["model_id"].endswith("-top1")
    assert len(data["scenarios"]) == 1 and data["scenarios"][0]["reference"]["collided"]
    assert "| No reaction |" in md.read_text()
    capsys.readouterr()
    assert main(["closed-loop", "--scenarios", "stationary"]) == 2  # neither --checkpoint nor --url
    assert main(["closed-loop", "--url", "http://127.0.0.1:9", "--top-k", "2"]) == 2
    assert main(["closed-loop", "--url", "http://127.0.0.1:9", "--collision-check"]) == 2
    assert main(["closed-loop", "--checkpoint", str(xs_checkpoint), "--scenarios", "rear"]) == 2
    assert main(["closed-loop", "--checkpoint", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert all(len(line) < 300 for line in err.splitlines())
    assert main(["closed-loop", "--list-scenes", "--scenarios", "side"]) == 0
    assert "side" in capsys.readouterr().out


def test_command_follows_the_logged_route_with_the_design_sign():
    # a turning-split scene whose route turns right: STRAIGHT first, then RIGHT (0) before it
    sc = Scenario("stationary", 0, "turning", 6, 80.0, 0.0, 0.0, 0.0, 0.0, run=0, attempt=0)
    ep = R.Episode(sc).reset()
    assert ep.sim.spec.ego_turn == "right"
    commands = []
    for k in range(240):  # 12 s along the log
        if k % 10 == 0:
            commands.append(ep.command())
        ep.advance(ep.logged_state(ep.t + R.SUB_DT))
    assert commands[0] == 2 and 0 in commands and 1 not in commands
