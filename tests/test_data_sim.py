"""Closed-loop stepping API: reset, external ego, targets on a collision course."""

import math

import numpy as np
import pytest

from prismad.data.sim import ClosedLoopSim


@pytest.mark.parametrize("kind", ["stationary", "frontal", "side"])
def test_target_on_collision_course(kind):
    sim = ClosedLoopSim(32, 64)
    sim.reset("val", 1, start_sample=0)
    speed = 8.0
    sim.set_ego_pose(*sim.ego_pose(), speed=speed)
    tid = sim.insert_target(kind, distance=25.0, lateral=0.2, yaw=0.05, seed=1)
    images, ego2img = sim.render()
    assert images.shape == (6, 32, 64, 3) and ego2img.shape == (6, 4, 4)
    hit = False
    s = sim.world.ego.s
    for _ in range(16):  # the no-reaction ego: keeps to its route at constant speed
        s += speed * 0.5
        x, y, yaw = (float(v) for v in sim.route.pose(s))
        sim.set_ego_pose(x, y, yaw, speed)
        sim.step(0.5)
        if tid in sim.collisions():
            hit = True
            assert sim.relative_speed(tid) > 1.0
            break
    assert hit
    obs = sim.observation()
    assert obs["ego2world"].shape == (4, 4) and obs["command"] in (0, 1, 2)


def test_ego_box_clear_at_start():
    sim = ClosedLoopSim(32, 64)
    sim.reset("val", 0)
    assert sim.collisions() == []
    with pytest.raises(ValueError):
        sim.insert_target("sideways")
