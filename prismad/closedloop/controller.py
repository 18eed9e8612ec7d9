"""Trajectory tracking for closed loop: pure pursuit + speed control on a kinematic bicycle.

A planner answers every 0.5 s with waypoints at 0.5 s ... 3.0 s in the ego frame of the frame
it saw. :class:`TrajectoryTracker` turns them into a time-parameterised reference (in the world
frame, starting at the ego's pose when the frame was taken) and, at 10 Hz, into an
acceleration and a road-wheel angle:

- **steering**: pure pursuit towards the reference point ``L_d = clip(k_ld * v, 4, 15)`` m
  further along the reference than the ego's projection onto it,
  ``delta = atan(2 * wheelbase * sin(alpha) / distance)`` (exact on circular arcs);
- **speed**: ``a = a_ref + k_v (v_ref - v) + k_s (s_ref - s)`` with ``s_ref(t)`` the arc length
  the plan has covered by time ``t`` and ``s`` the ego's progress along it (a second-order
  error, slightly over-damped: ``k_v = 3``, ``k_s = 2``), clipped to ``[-8, +3]`` m/s^2.

A plan whose waypoints move less than 0.5 m in total means "stand still": full stop, wheels
straight. :class:`KinematicBicycle` integrates the commands at the simulator's sub-step
(rear-axle reference point, like the ego frame of docs/ARCHITECTURE.md §2; the speed never goes negative).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from prismad.config import WHEELBASE

PLAN_DT = 0.5  # seconds between plan waypoints (docs/ARCHITECTURE.md §2)
MAX_ACCEL = 3.0
MAX_DECEL = 8.0  # emergency braking on a dry road, about 0.8 g
MAX_STEER = 0.6  # road-wheel angle, radians
STOP_DISPLACEMENT = 0.5  # a plan moving less than this (m) is a stop


@dataclass
class VehicleState:
    """Rear-axle pose in the world frame, speed (m/s) and the last commands."""

    x: float
    y: float
    yaw: float
    v: float
    accel: float = 0.0
    steer: float = 0.0

    def copy(self) -> "VehicleState":
        return VehicleState(self.x, self.y, self.yaw, self.v, self.accel, self.steer)


class KinematicBicycle:
    """Kinematic bicycle about the rear axle: ``yaw' = v tan(delta) / L``, ``v' = a``."""

    def __init__(self, wheelbase: float = WHEELBASE, max_steer: float = MAX_STEER,
                 max_accel: float = MAX_ACCEL, max_decel: float = MAX_DECEL):
        self.wheelbase = float(wheelbase)
        self.max_steer, self.max_accel, self.max_decel = float(max_steer), float(max_accel), float(max_decel)

    def step(self, state: VehicleState, accel: float, steer: float, dt: float) -> VehicleState:
        a = float(np.clip(accel, -self.max_decel, self.max_accel))
        delta = float(np.clip(steer, -self.max_steer, self.max_steer))
        v0 = state.v
        v1 = v0 + a * dt
        if v1 < 0.0:  # stops within the step: the distance to standstill, then rest
            dist = v0 * v0 / (2.0 * -a) if a < 0 else 0.0
            v1 = 0.0
        else:
            dist = 0.5 * (v0 + v1) * dt
        dyaw = dist * math.tan(delta) / self.wheelbase
        mid = state.yaw + 0.5 * dyaw  # exact for a constant-curvature arc up to O(dyaw^3)
        chord = dist if abs(dyaw) < 1e-9 else dist * math.sin(0.5 * dyaw) / (0.5 * dyaw)
        return VehicleState(state.x + chord * math.cos(mid), state.y + chord * math.sin(mid),
                            state.yaw + dyaw, v1, a, delta)


def plan_to_world(plan_xy: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    """Ego-frame waypoints (N, 2) of a plan to the world frame of ``pose = (x, y, yaw)``."""
    p = np.asarray(plan_xy, np.float64).reshape(-1, 2)
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    return np.stack([x + c * p[:, 0] - s * p[:, 1], y + s * p[:, 0] + c * p[:, 1]], -1)


def to_ego(xy: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    """World points (..., 2) into the ego frame of ``pose``."""
    x, y, yaw = pose
    d = np.asarray(xy, np.float64) - np.array([x, y])
    c, s = math.cos(yaw), math.sin(yaw)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


class Reference:
    """A time-parameterised path: points at times ``t0 + k * dt`` (k = 0 is the start pose)."""

    def __init__(self, xy_world: np.ndarray, t0: float, dt: float = PLAN_DT):
        xy = np.asarray(xy_world, np.float64).reshape(-1, 2)
        if len(xy) < 2:
            raise ValueError("a reference needs the start point and at least one waypoint")
        self.t0, self.dt = float(t0), float(dt)
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        self.knot_s = np.concatenate([[0.0], np.cumsum(seg)])  # arc length reached at each knot
        self.knot_t = np.arange(len(xy)) * self.dt
        self.stop = float(np.linalg.norm(xy[-1] - xy[0])) < STOP_DISPLACEMENT
        # geometric path: distinct points, extended 50 m along the last direction so the
        # look-ahead never runs off the end
        keep = np.concatenate([[True], seg > 1e-3])
        pts = xy[keep]
        if len(pts) < 2:
            pts = np.stack([xy[0], xy[0] + np.array([1e-3, 0.0])])
        d = pts[-1] - pts[-2]
        d = d / max(np.linalg.norm(d), 1e-9)
        self.path = np.concatenate([pts, (pts[-1] + 50.0 * d)[None]])
        self.path_s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.path, axis=0), axis=1))])
        # segment speeds at the segment mid-times, held flat beyond the ends
        self.seg_v = seg / self.dt
        self.seg_t = (np.arange(len(seg)) + 0.5) * self.dt

    def s_ref(self, t: float) -> float:
        tau = t - self.t0
        if tau <= self.knot_t[-1]:
            return float(np.interp(tau, self.knot_t, self.knot_s))
        return float(self.knot_s[-1] + self.seg_v[-1] * (tau - self.knot_t[-1]))

    def v_ref(self, t: float) -> float:
        return float(np.interp(t - self.t0, self.seg_t, self.seg_v))

    def a_ref(self, t: float) -> float:
        tau = t - self.t0
        if len(self.seg_t) < 2 or tau <= self.seg_t[0] or tau >= self.seg_t[-1]:
            return 0.0
        i = int(np.searchsorted(self.seg_t, tau)) - 1
        return float((self.seg_v[i + 1] - self.seg_v[i]) / self.dt)

    def project(self, xy) -> tuple[float, float]:
        """(arc length, signed lateral offset, left positive) of a point on the path."""
        p = np.asarray(xy, np.float64)
        a, b = self.path[:-1], self.path[1:]
        ab = b - a
        ln2 = np.maximum((ab * ab).sum(-1), 1e-12)
        u = np.clip(((p - a) * ab).sum(-1) / ln2, 0.0, 1.0)
        q = a + u[:, None] * ab
        d = np.linalg.norm(p - q, axis=1)
        i = int(np.argmin(d))
        cross = ab[i, 0] * (p[1] - a[i, 1]) - ab[i, 1] * (p[0] - a[i, 0])
        return float(self.path_s[i] + u[i] * math.sqrt(ln2[i])), float(math.copysign(d[i], cross))

    def point_at(self, s: float) -> np.ndarray:
        s = float(np.clip(s, 0.0, self.path_s[-1]))
        return np.array([np.interp(s, self.path_s, self.path[:, 0]),
                         np.interp(s, self.path_s, self.path[:, 1])])


class TrajectoryTracker:
    """Pure pursuit (steering) + second-order progress/speed control, evaluated at 10 Hz."""

    def __init__(self, wheelbase: float = WHEELBASE, k_lookahead: float = 0.9,
                 min_lookahead: float = 4.0, max_lookahead: float = 15.0, k_v: float = 3.0,
                 k_s: float = 2.0, max_accel: float = MAX_ACCEL, max_decel: float = MAX_DECEL,
                 max_steer: float = MAX_STEER):
        self.wheelbase = float(wheelbase)
        self.k_lookahead, self.min_lookahead, self.max_lookahead = k_lookahead, min_lookahead, max_lookahead
        self.k_v, self.k_s = k_v, k_s
        self.max_accel, self.max_decel, self.max_steer = max_accel, max_decel, max_steer
        self.ref: Reference | None = None

    def set_plan(self, plan_xy: np.ndarray, pose: tuple[float, float, float], t0: float,
                 dt: float = PLAN_DT) -> Reference:
        """A new plan (ego-frame waypoints at ``dt``, 2 * dt, ...) taken at pose/time ``t0``."""
        world = plan_to_world(plan_xy, pose)
        self.ref = Reference(np.concatenate([np.array(pose[:2])[None], world]), t0, dt)
        return self.ref

    def control(self, state: VehicleState, t: float) -> tuple[float, float]:
        """(acceleration m/s^2, road-wheel angle rad) for ``state`` at time ``t``."""
        ref = self.ref
        if ref is None:
            raise RuntimeError("no plan to track: call set_plan first")
        if ref.stop:
            return -self.max_decel if state.v > 0.0 else 0.0, 0.0
        s, _ = ref.project((state.x, state.y))
        accel = ref.a_ref(t) + self.k_v * (ref.v_ref(t) - state.v) + self.k_s * (ref.s_ref(t) - s)
        accel = float(np.clip(accel, -self.max_decel, self.max_accel))
        ld = float(np.clip(self.k_lookahead * state.v, self.min_lookahead, self.max_lookahead))
        target = ref.point_at(s + ld)
        local = to_ego(target, (state.x, state.y, state.yaw))
        dist = float(np.hypot(local[0], local[1]))
        if dist < 1e-3:
            return accel, 0.0
        alpha = math.atan2(local[1], local[0])
        steer = math.atan2(2.0 * self.wheelbase * math.sin(alpha), dist)
        return accel, float(np.clip(steer, -self.max_steer, self.max_steer))


__all__ = ["KinematicBicycle", "TrajectoryTracker", "Reference", "VehicleState", "plan_to_world",
           "to_ego", "PLAN_DT", "MAX_ACCEL", "MAX_DECEL", "MAX_STEER"]
