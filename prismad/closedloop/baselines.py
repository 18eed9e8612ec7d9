"""Closed-loop baselines that need no model: no reaction and NeuroNCAP's rule-based planner.

- :class:`~prismad.closedloop.runner.NoReaction` (in the runner): the ego keeps its logged path
  and speed profile; it hits the target by construction (score 0: a sanity row).
- :class:`RuleBased`: NeuroNCAP's baseline. It follows the logged route at the logged speed
  profile and brakes as hard as the vehicle can (8 m/s^2) while any object is inside a 5 m
  wide corridor ahead — from 2 m in front of the rear axle (the ego frame's origin) to
  :data:`CORRIDOR_LENGTH` m — with a time to collision under 2 s. TTC: the gap from the ego's
  front bumper to the object's nearest point in the corridor, over the closing speed (ego speed
  minus the object's velocity along the ego heading); an object already at the bumper counts
  as TTC 0. It runs in-process with the simulator's ground truth (every actor, any class), as
  NeuroNCAP's does with its ground-truth objects.
"""

from __future__ import annotations

import math

import numpy as np

from prismad.closedloop.controller import MAX_ACCEL, MAX_DECEL, VehicleState
from prismad.closedloop.runner import CONTROL_EVERY, SUB_DT, Episode, NoReaction, Policy
from prismad.data.sim import NEURONCAP_EGO
from prismad.data.world import EGO_CENTER_OFFSET
from prismad.geometry import box_corners_2d

CORRIDOR_WIDTH = 5.0
CORRIDOR_START = 2.0
CORRIDOR_LENGTH = 60.0
TTC_THRESHOLD = 2.0
FRONT_BUMPER = EGO_CENTER_OFFSET + NEURONCAP_EGO[0] / 2.0  # 2.509 m ahead of the rear axle


def corridor_ttc(ego: VehicleState, boxes: np.ndarray, velocities: np.ndarray,
                 start: float = CORRIDOR_START, length: float = CORRIDOR_LENGTH,
                 width: float = CORRIDOR_WIDTH) -> float:
    """Smallest time to collision of objects in the corridor ahead (inf: none closing).

    ``boxes`` (N, 5): centre x, y, length, width, yaw (world); ``velocities`` (N, 2) world.
    """
    if len(boxes) == 0:
        return math.inf
    b = np.asarray(boxes, np.float64)
    corners = box_corners_2d(b[:, 0], b[:, 1], b[:, 2], b[:, 3], b[:, 4])  # (N, 4, 2)
    c, s = math.cos(ego.yaw), math.sin(ego.yaw)
    d = corners - np.array([ego.x, ego.y])
    lx = c * d[..., 0] + s * d[..., 1]
    ly = -s * d[..., 0] + c * d[..., 1]
    # densify the edges so a box crossing the corridor with its corners outside still counts
    u = np.linspace(0.0, 1.0, 9)[:, None, None]
    ex = (lx[None] * (1 - u) + np.roll(lx, -1, axis=-1)[None] * u)  # (9, N, 4)
    ey = (ly[None] * (1 - u) + np.roll(ly, -1, axis=-1)[None] * u)
    inside = (ex >= start) & (ex <= start + length) & (np.abs(ey) <= width / 2.0)
    hit = inside.any(axis=(0, 2))
    # a box surrounding the corridor's start (ego overlapping already)
    if not hit.any():
        return math.inf
    near = np.where(inside, ex, np.inf).min(axis=(0, 2))[hit]
    v_obj = np.asarray(velocities, np.float64)[hit]
    v_along = c * v_obj[:, 0] + s * v_obj[:, 1]
    closing = ego.v - v_along
    gap = np.maximum(near - FRONT_BUMPER, 0.0)
    ttc = np.where(gap <= 0.0, 0.0, np.where(closing > 1e-6, gap / np.maximum(closing, 1e-6), np.inf))
    return float(ttc.min())


class RuleBased(Policy):
    """NeuroNCAP's rule-based baseline on ground truth (see the module docstring)."""

    name = "rule_based"

    def __init__(self, ttc_threshold: float = TTC_THRESHOLD, k_speed: float = 2.0):
        self.ttc_threshold = ttc_threshold
        self.k_speed = k_speed
        self.braking_time = 0.0

    def begin(self, ep: Episode) -> None:
        self.s = None
        self.braking_time = 0.0

    def _objects(self, ep: Episode):
        agents = [a for a in ep.sim.world.agents if a.alive and not a.is_ego]
        boxes = np.array([(a.center[0], a.center[1], a.length, a.width, a.yaw) for a in agents]).reshape(-1, 5)
        vel = np.array([(a.v * math.cos(a.yaw), a.v * math.sin(a.yaw)) for a in agents]).reshape(-1, 2)
        return boxes, vel

    def drive(self, ep: Episode, substep: int) -> VehicleState:
        route = ep.sim.route
        st = ep.state
        if self.s is None:
            self.s, _ = route.project((st.x, st.y))
        if substep % CONTROL_EVERY == 0 or not hasattr(self, "_a"):
            boxes, vel = self._objects(ep)
            ttc = corridor_ttc(st, boxes, vel)
            if ttc < self.ttc_threshold:
                self._a = -MAX_DECEL
            else:
                v_log = ep.logged_speed(ep.t + SUB_DT * CONTROL_EVERY)
                self._a = float(np.clip(self.k_speed * (v_log - st.v), -MAX_DECEL, MAX_ACCEL))
        a = self._a
        if a < 0:
            self.braking_time += SUB_DT
        v1 = max(0.0, st.v + a * SUB_DT)
        ds = 0.5 * (st.v + v1) * SUB_DT if st.v + a * SUB_DT >= 0 else st.v * st.v / (2 * -a)
        self.s += ds
        x, y, yaw = (float(v) for v in route.pose(self.s))
        return VehicleState(x, y, yaw, v1, a, 0.0)


__all__ = ["RuleBased", "NoReaction", "corridor_ttc", "CORRIDOR_WIDTH", "CORRIDOR_START",
           "CORRIDOR_LENGTH", "TTC_THRESHOLD"]
