"""The synthetic driving world: scene layouts, agents, traffic rules, a 10 Hz simulation.

A scene is generated from one integer seed (:func:`generate_scene`): a road network (a
signalised 4-way junction whose arms carry straights and curves, or a long curvy corridor
with mid-block zebra crossings), parked vehicles and roadside barriers/cones, moving
vehicles (cars, trucks, buses, cyclists) on lanes and through the junction, pedestrians on
crossings and sidewalks, and the ego on a route. Every vehicle, the ego included, follows its
lane with an intelligent-driver model (IDM): it keeps its desired speed, slows for curves
(lateral acceleration budget), follows the nearest obstacle in its corridor (vehicles,
pedestrians, the ego), stops at red lights (unless it can no longer stop comfortably) and,
when turning left, yields to oncoming traffic. Pedestrians cross during their walk phase (or
at random times at mid-block crossings) and do not yield, so vehicles must.

Hazards (``build_world(..., hazards=True)``, the default; drawn from their own random stream
``SeedSequence([seed, 7])`` on top of the same layout, so ``hazards=False`` gives the scene as it
was before they existed; closed loop builds its base scenes without them). Rates per scene or
per vehicle (the constants ``P_*``), measured on val in README "The synthetic world":

- stopped / broken-down vehicles: the ego's lead vehicle (when there is one) brakes at
  2.5-5 m/s^2 to a stop in its lane with p = 0.35; a vehicle already stands in the ego's lane
  3-14 s of driving ahead with p = 0.12; every other vehicle stops in its lane with p = 0.03.
  A stopped vehicle stays (broken down) with p = 0.4, else drives on after 3-10 s.
- a pedestrian steps out between two parked cars (from the kerb where the road has no
  shoulder), 14+ m from any zebra crossing, on the ego's route with p = 0.3, when the ego is
  2-4 s away, and crosses the road at 1.3-1.9 m/s.
- cut-ins: a car 10-30 m behind the ego in a lane beside it, 20-40 % faster, with p = 0.5
  (corridors and straight junction routes); vehicles already in the lanes beside the ego's cut
  in with p = 0.5 each (at most 3). A cut-in starts when the gap ahead of the ego is 3-22 m
  and takes 2-4 s. Other vehicles on multi-lane roads change lanes with p = 0.15 when the
  target lane is free. Lane changes are a quintic lateral offset in arc length (the yaw
  follows the motion), and switch the vehicle to the target lane at the end; followers react
  as soon as its box enters their corridor.
- oncoming cars in the lane at the centre line drift 1.35-1.6 m over it (ramp 1.2-2 s, hold
  0.5-2 s, back) when 25-60 m ahead of the ego, p = 0.7 per such car (at most 5 per scene).

Every vehicle's IDM, the ego's included, reacts to them (the GT future brakes or stops).
``Scene.hazard`` records per step which actor is in a manoeuvre (the ``hazard`` evaluation
subset, :func:`prismad.data.groundtruth.hazard_for_agent`).

The world runs 5 s of burn-in, then records 26 s at 10 Hz: 20 s of scene (40 samples at
2 Hz, nuScenes-like) plus 6 s so every sample has a complete 12-step agent and 6-step ego
future. :class:`World` is also the stepping engine of closed loop (:mod:`prismad.data.sim`).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from prismad.config import DET_CLASSES, WHEELBASE
from prismad.data import roads as R
from prismad.data.roads import LANE_WIDTH, Network, Path

SIM_DT = 0.1
SAMPLE_EVERY = 5  # 10 Hz steps per 2 Hz sample
SCENE_SAMPLES = 40  # 20 s at 2 Hz
FUTURE_SAMPLES = 12  # 6 s of agent future at 2 Hz
EGO_FUTURE = 6  # 3 s of ego future at 2 Hz
BURN_IN = 5.0
RECORD_SAMPLES = SCENE_SAMPLES + FUTURE_SAMPLES  # 52 samples: 0 .. 25.5 s
RECORD_STEPS = (RECORD_SAMPLES - 1) * SAMPLE_EVERY  # 255 steps of 0.1 s

# Ego geometry: open-loop collision box (docs/ARCHITECTURE.md §3), rear axle origin.
EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT = 4.084, 1.85, 1.6
EGO_CENTER_OFFSET = 0.5  # box centre ahead of the rear axle
HAZARD_KINDS = ("stop", "step_out", "cut_in", "lane_change", "drift")
HAZARD_TAIL = 2.0  # s: an agent counts as hazardous this long after its manoeuvre ended
EGO_REACTION = 0.0  # s: the ego driver's reaction time to other actors (World._ego_view)
MAX_EGO_REACTION = 3.0
STEER_MIN_DS = 0.02  # m per 0.1 s step: below, the ego stands still and its steering is held

SPLIT_SEED_BASE = {"train": 0, "val": 10_000_000, "test": 20_000_000, "turning": 30_000_000}
TURNING_SCENES = 17

CLASS_INDEX = {name: i for i, name in enumerate(DET_CLASSES)}

# (length, width, height) ranges per class
SIZES = {
    "car": ((4.0, 4.9), (1.75, 2.0), (1.45, 1.8)),
    "truck": ((6.0, 9.0), (2.3, 2.55), (2.8, 3.5)),
    "bus": ((10.5, 12.5), (2.5, 2.8), (3.1, 3.5)),
    "construction_vehicle": ((5.0, 7.0), (2.5, 2.8), (2.8, 3.3)),
    "trailer": ((7.0, 10.0), (2.4, 2.6), (3.0, 3.8)),
    "motorcycle": ((1.9, 2.2), (0.7, 0.9), (1.4, 1.6)),
    "bicycle": ((1.7, 1.9), (0.55, 0.7), (1.6, 1.8)),
    "pedestrian": ((0.55, 0.8), (0.55, 0.75), (1.55, 1.9)),
    "barrier": ((1.8, 2.5), (0.4, 0.6), (0.9, 1.1)),
    "traffic_cone": ((0.35, 0.45), (0.35, 0.45), (0.6, 0.8)),
}


@dataclass
class Agent:
    """One actor. ``kind``: 'vehicle' (IDM on ``path``), 'ped' (walks ``path``), 'static'."""

    id: int
    cls: str
    kind: str
    length: float
    width: float
    height: float
    path: Path | None = None
    s: float = 0.0
    v: float = 0.0
    v0: float = 10.0  # desired speed
    a_max: float = 1.5
    b_comf: float = 2.5
    headway: float = 1.4
    gap0: float = 2.0
    stop_s: float = math.inf  # arc length of the stop line on the path
    exit_s: float = -math.inf  # arc length where the path leaves the junction
    arm_in: int = -1
    turn: str = "none"
    t_start: float = 0.0  # pedestrians wait until then
    reactive: bool = True  # False: keeps its speed whatever is ahead (target actors)
    alive: bool = True
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    accel: float = 0.0
    color: tuple = (128, 128, 128)
    is_ego: bool = False
    external: bool = False  # pose set from outside (closed-loop ego)
    interaction_decel: float = 0.0  # how much agents (not rules) reduced the IDM accel
    # hazard manoeuvre (see :mod:`prismad.data.world` docstring): None or a dict with 'kind'
    # ('stop', 'step_out', 'cut_in', 'lane_change', 'drift'), 'state' ('pending', 'active',
    # 'done') and its parameters; ``lat`` / ``lat_slope``: lateral offset (m, + left) from the
    # path and its derivative d lat / d s (lane changes, drifts)
    man: dict | None = None
    lat: float = 0.0
    lat_slope: float = 0.0
    hz_t0: float = math.inf  # start / end time of the hazard manoeuvre
    hz_t1: float = math.inf

    @property
    def ground_speed(self) -> float:
        """Speed along the actual motion (the path speed plus the lateral component)."""
        return self.v * math.sqrt(1.0 + self.lat_slope * self.lat_slope)

    def hazard_code(self, t: float) -> int:
        """HAZARD_KINDS code (1-based) while the manoeuvre is ongoing or ended less than
        HAZARD_TAIL s ago, else 0."""
        if self.man is None or not self.hz_t0 <= t <= self.hz_t1 + HAZARD_TAIL:
            return 0
        return HAZARD_KINDS.index(self.man["kind"]) + 1

    def update_pose(self) -> None:
        if self.path is not None:
            x, y, h = self.path.pose(self.s)
            if self.lat or self.lat_slope:
                x, y = x - self.lat * math.sin(h), y + self.lat * math.cos(h)
                h = h + math.atan(self.lat_slope)
            self.x, self.y, self.yaw = float(x), float(y), float(h)
            if self.s >= self.path.length - 0.05 and self.kind == "vehicle" and not self.is_ego:
                self.alive = False

    @property
    def center(self) -> tuple[float, float]:
        """Box centre: the ego's box sits ``EGO_CENTER_OFFSET`` ahead of its rear axle."""
        if self.is_ego:
            return (self.x + EGO_CENTER_OFFSET * math.cos(self.yaw),
                    self.y + EGO_CENTER_OFFSET * math.sin(self.yaw))
        return self.x, self.y


def ego_reaction_seconds(value: float | None, name: str = "ego_reaction") -> float:
    """An ego reaction time checked against 0..:data:`MAX_EGO_REACTION` (``name`` in the
    error), None meaning the world's default :data:`EGO_REACTION`."""
    if value is None:
        return EGO_REACTION
    if not 0.0 <= value <= MAX_EGO_REACTION:
        raise ValueError(f"{name}: {value} s is outside 0..{MAX_EGO_REACTION} s")
    return float(value)


def _smooth(u: float) -> tuple[float, float]:
    """Quintic smoothstep on [0, 1] and its derivative (zero slope and curvature at both ends)."""
    u = min(max(u, 0.0), 1.0)
    return u * u * u * (10 - 15 * u + 6 * u * u), 30 * u * u * (1 - u) * (1 - u)


class World:
    """The agents of one network, advanced in lock-step by :meth:`step`."""

    LOOKAHEAD_N = 25

    def __init__(self, net: Network, agents: list[Agent], t: float = 0.0, a_lat: float = 2.0,
                 ego_reaction: float | None = None):
        self.net = net
        self.agents = agents
        self.t = t
        self.a_lat = a_lat  # lateral acceleration budget on curves (comfort)
        self.ego = next(a for a in agents if a.is_ego)
        for a in agents:
            a.update_pose()
        self.hazard_agents = [a for a in agents if a.man is not None]
        self.ego_steer = 0.0  # road-wheel angle the ego applied over the last step
        self.ego_prev_row = self._ego_row()  # the ego row at the start of the last step
        # the ego driver's reaction time (s, whole steps): its IDM sees the other actors as
        # they were this long ago, moved on at their velocity then (see :meth:`_ego_view`)
        self.ego_reaction_steps = int(round(ego_reaction_seconds(ego_reaction) / SIM_DT))
        # the obstacle arrays of the last steps, oldest first: the view's and the ones after it
        self._seen: deque[np.ndarray] = deque(maxlen=self.ego_reaction_steps + 1)

    # -- rules ------------------------------------------------------------------------
    def _movement_green(self, a: Agent) -> bool:
        j = self.net.junction
        return True if j is None or a.arm_in < 0 else j.movement_green(a.arm_in, a.turn, self.t)

    def _rule_gap(self, a: Agent) -> float:
        """Gap to the virtual obstacle of a red stop line (inf when none applies).

        A vehicle that can no longer stop comfortably (more than 3.5 m/s^2) goes on, and
        one whose front is past the line clears the junction.
        """
        if a.arm_in < 0 or a.s > a.exit_s:
            return math.inf
        front = a.s + 0.5 * a.length
        if front >= a.stop_s + 0.5:
            return math.inf
        gap = a.stop_s - front
        if gap > 0 and a.v * a.v / (2 * max(gap, 0.1)) > 3.5:
            return math.inf  # too late to stop
        if not self._movement_green(a) or self._box_blocked(a):
            return gap
        return math.inf

    def _box_blocked(self, a: Agent) -> bool:
        """Don't enter the junction while a straggler of another phase is still inside it."""
        if a.stop_s - a.s > 25.0:
            return False
        j = self.net.junction
        mine = j.phase_of(a.arm_in, a.turn)
        for b in self.agents:
            if (b.alive and b.kind == "vehicle" and b.arm_in >= 0
                    and j.phase_of(b.arm_in, b.turn) != mine
                    and b.stop_s - 0.5 * b.length < b.s < b.exit_s + 0.5 * b.length):
                return True
        return False

    # -- IDM --------------------------------------------------------------------------
    def _obstacles(self):
        """Arrays of every alive actor's box (plus predicted positions of walking peds):
        columns agent index, cx, cy, yaw, length, width, vx, vy, is_ped."""
        rows = []
        for i, b in enumerate(self.agents):
            if not b.alive:
                continue
            cx, cy = b.center
            gv = b.ground_speed
            vx, vy = gv * math.cos(b.yaw), gv * math.sin(b.yaw)
            ped = 1.0 if b.kind == "ped" else 0.0
            rows.append((i, cx, cy, b.yaw, b.length, b.width, vx, vy, ped))
            if ped and b.v > 0.1:
                rows.append((i, cx + 1.5 * vx, cy + 1.5 * vy, b.yaw, b.length, b.width, 0.0, 0.0, ped))
        return np.array(rows, np.float64).reshape(-1, 9)

    def _path_table(self):
        """All actors' paths concatenated (s shifted per path) so one ``np.interp`` call
        evaluates every vehicle's look-ahead at once."""
        key = tuple(id(a.path) for a in self.agents)
        if getattr(self, "_table_key", None) == key:
            return self._table
        offs, cols, off = {}, [], 0.0
        for a in self.agents:
            if a.path is None or id(a.path) in offs:
                continue
            offs[id(a.path)] = off
            p = a.path
            cols.append(np.stack([p.s + off, p.xy[:, 0], p.xy[:, 1], p.heading, p.curvature], -1))
            off += p.length + 10.0
        table = np.concatenate(cols) if cols else np.zeros((0, 5))
        self._table, self._table_key, self._table_offs = table, key, offs
        return table

    def _idm_accels(self, obs: np.ndarray, only: int | None = None) -> dict[int, float]:
        """IDM accelerations of every moving vehicle (``only``: of that agent index alone, if
        it moves), vectorised over vehicles."""
        movers = [i for i, a in enumerate(self.agents)
                  if a.alive and a.kind == "vehicle" and not a.external and (only is None or i == only)]
        if not movers:
            return {}
        table = self._path_table()
        ag = [self.agents[i] for i in movers]
        s = np.array([a.s for a in ag])
        v = np.array([a.v for a in ag])
        v0 = np.array([a.v0 for a in ag])
        amax = np.array([a.a_max for a in ag])
        bc = np.array([a.b_comf for a in ag])
        hw = np.array([a.headway for a in ag])
        g0 = np.array([a.gap0 for a in ag])
        ln = np.array([a.length for a in ag])
        wd = np.array([a.width for a in ag])
        plen = np.array([a.path.length for a in ag])
        poff = np.array([self._table_offs[id(a.path)] for a in ag])
        reactive = np.array([a.reactive for a in ag])

        reach = np.clip(3.0 * v + 20.0, 30.0, 70.0)
        ds = reach[:, None] * np.linspace(0.0, 1.0, self.LOOKAHEAD_N)[None]  # (V, K)
        sk = s[:, None] + ds
        beyond = sk > plen[:, None]
        q = np.minimum(sk, plen[:, None]) + poff[:, None]
        px = np.interp(q, table[:, 0], table[:, 1])
        py = np.interp(q, table[:, 0], table[:, 2])
        ph = np.interp(q, table[:, 0], table[:, 3])
        kappa = np.abs(np.interp(q, table[:, 0], table[:, 4]))
        v_curve = np.sqrt(self.a_lat / np.maximum(kappa, 1e-4))
        v_des = np.minimum(v0, np.min(np.sqrt(v_curve**2 + 2.0 * bc[:, None] * ds), axis=1))
        free = amax * (1.0 - (v / np.maximum(v_des, 0.5)) ** 4)
        sqrt_ab = 2.0 * np.sqrt(amax * bc)

        def idm_term(gap, dv):
            s_star = g0 + np.maximum(0.0, v * hw + v * dv / sqrt_ab)
            return amax * (s_star / np.maximum(gap, 0.1)) ** 2

        rule_gap = np.array([self._rule_gap(a) for a in ag])
        has_rule = np.isfinite(rule_gap)
        acc_rules = free - np.where(has_rule, idm_term(np.where(has_rule, rule_gap, 1.0), v), 0.0)
        acc = acc_rules.copy()
        lead = np.full(len(ag), -1, np.int64)
        if len(obs):
            # every obstacle against every vehicle's look-ahead samples: (V, K, M)
            dx = obs[None, None, :, 1] - px[:, :, None]
            dy = obs[None, None, :, 2] - py[:, :, None]
            dist2 = dx * dx + dy * dy
            dist2[np.broadcast_to(beyond[:, :, None], dist2.shape)] = np.inf
            k = np.argmin(dist2, axis=1)  # (V, M)
            vi = np.arange(len(ag))[:, None]
            mi = np.arange(len(obs))[None, :]
            hk = ph[vi, k]
            ex, ey = dx[vi, k, mi], dy[vi, k, mi]
            ck, sk_ = np.cos(hk), np.sin(hk)
            along = ds[vi, k] + ex * ck + ey * sk_
            lat = -ex * sk_ + ey * ck
            rel = obs[None, :, 3] - hk
            cr, sr = np.abs(np.cos(rel)), np.abs(np.sin(rel))
            ext_l = obs[None, :, 4] * cr + obs[None, :, 5] * sr
            ext_w = obs[None, :, 4] * sr + obs[None, :, 5] * cr
            margin = np.where(obs[None, :, 8] > 0, 0.9, 0.25)
            hit = (along > 0.0) & (np.abs(lat) < 0.5 * wd[:, None] + 0.5 * ext_w + margin)
            hit &= np.isfinite(dist2[vi, k, mi]) & reactive[:, None]
            hit &= obs[None, :, 0] != np.array(movers)[:, None]
            gaps = np.where(hit, along - 0.5 * ln[:, None] - 0.5 * ext_l, np.inf)
            j = np.argmin(gaps, axis=1)
            rows = np.arange(len(ag))
            gap_j = gaps[rows, j]
            some = np.isfinite(gap_j)
            v_along = np.maximum(0.0, obs[j, 6] * ck[rows, j] + obs[j, 7] * sk_[rows, j])
            acc_int = free - idm_term(np.where(some, gap_j, 1.0), v - v_along)
            use = some & (acc_int < acc)
            acc = np.where(use, acc_int, acc)
            lead = np.where(use, obs[j, 0].astype(np.int64), -1)
        out = {}
        for r, i in enumerate(movers):
            a = self.agents[i]
            a._lead = int(lead[r])
            a.interaction_decel = float(max(0.0, acc_rules[r] - acc[r]))
            a._free_speed = float(v_des[r])
            out[i] = float(max(-8.0, acc[r]))
        # break mutual blocks (two vehicles each waiting for the other inside a junction)
        for i, a_i in list(out.items()):
            a = self.agents[i]
            j = a._lead
            if j >= 0 and getattr(self.agents[j], "_lead", -2) == i and i < j and a.v < 0.5:
                out[i] = max(a_i, 0.5)
        return out

    def step(self, dt: float = SIM_DT) -> None:
        """Advance every actor by ``dt`` seconds (the external ego is left where it is)."""
        before = self._ego_row()
        if self.hazard_agents:
            self._trigger_hazards()
        obs = self._obstacles()
        accels = self._idm_accels(obs)
        if self.ego_reaction_steps and not self.ego.external:
            view = self._ego_view(obs)
            if view is not None:
                ego_i = self.agents.index(self.ego)
                accels.update(self._idm_accels(view, only=ego_i))
        for i, a in enumerate(self.agents):
            if not a.alive or a.external:
                continue
            if a.kind == "vehicle":
                if not a.reactive:
                    acc = 0.0
                else:
                    acc = accels.get(i, 0.0)
                m = a.man
                if m is not None and m["kind"] == "stop" and m["state"] == "active":
                    acc = self._stop_accel(a, m, dt)
                v_new = max(0.0, a.v + acc * dt)
                a.s += 0.5 * (a.v + v_new) * dt
                a.accel = (v_new - a.v) / dt
                a.v = v_new
                if m is not None and m["state"] == "active" and m["kind"] in ("cut_in", "lane_change", "drift"):
                    self._lateral(a, m)
                a.update_pose()
            elif a.kind == "ped":
                if self.t >= a.t_start and a.s < a.path.length:
                    a.v = a.v0
                    a.s = min(a.path.length, a.s + a.v * dt)
                else:
                    a.v = 0.0
                if a.man is not None and a.man["state"] == "active" and a.s >= a.man["off_road_s"]:
                    a.man["state"], a.hz_t1 = "done", self.t + dt  # back on the far kerb
                a.update_pose()
        self.t += dt
        self._track_ego_steer(before)

    def _ego_view(self, obs: np.ndarray) -> np.ndarray | None:
        """What the ego driver reacts to now: the obstacles as they were ``ego_reaction_steps``
        steps ago, each moved on at its velocity of then for that time (a driver anticipates
        steady motion, as in Treiber's human driver model, but notices a change only after its
        reaction time: a braking lead, a cut-in, a pedestrian stepping out). Actors that
        appeared since are not seen yet. The ego's own speed and the traffic rules are current.
        None until that much history exists (the first steps of burn-in)."""
        self._seen.append(obs)
        n = self.ego_reaction_steps
        if len(self._seen) <= n:
            return None
        view = self._seen[0].copy()
        view[:, 1:3] += view[:, 6:8] * (n * SIM_DT)
        return view

    def _ego_row(self) -> tuple:
        e = self.ego
        return (e.x, e.y, e.yaw, e.v, e.accel)

    def _track_ego_steer(self, before: tuple) -> None:
        """The steering the ego applied over the step just taken (``before``: its row at the
        start of the step): backward curvature of its driven track (bicycle model), held
        while it (nearly) stands still."""
        e = self.ego
        px, py, pyaw = before[:3]
        ds = math.hypot(e.x - px, e.y - py)
        if ds >= STEER_MIN_DS:
            dyaw = (e.yaw - pyaw + math.pi) % (2 * math.pi) - math.pi
            self.ego_steer = math.atan(WHEELBASE * dyaw / ds)
        self.ego_prev_row = before


    # -- hazard manoeuvres ------------------------------------------------------------
    def _ego_frame(self, a: Agent) -> tuple[float, float, float]:
        """(ahead, left, relative yaw) of ``a``'s box centre in the ego's frame (box centre)."""
        e = self.ego
        ex, ey = e.center
        c, s_ = math.cos(e.yaw), math.sin(e.yaw)
        cx, cy = a.center
        dx, dy = cx - ex, cy - ey
        return c * dx + s_ * dy, -s_ * dx + c * dy, (a.yaw - e.yaw + math.pi) % (2 * math.pi) - math.pi

    def _lane_free(self, me: Agent, path: Path, s_on: float, back: float, ahead: float,
                   ignore_ego: bool) -> bool:
        """No other vehicle on ``path`` within [s_on - back, s_on + ahead] (|lateral| < 2 m)."""
        for b in self.agents:
            if b is me or not b.alive or b.kind != "vehicle" or (ignore_ego and b.is_ego):
                continue
            if abs(b.x - me.x) > back + ahead + 20 or abs(b.y - me.y) > back + ahead + 20:
                continue
            sb, lb = path.project(b.center)
            if abs(lb) < 2.0 and -back - 0.5 * b.length < sb - s_on < ahead + 0.5 * b.length:
                return False
        return True

    def _trigger_hazards(self) -> None:
        t, e = self.t, self.ego
        for a in self.hazard_agents:
            m = a.man
            if m["state"] != "pending" or not a.alive:
                continue
            if t > m["t_hi"]:
                m["state"] = "done"
                continue
            if t < m["t_lo"]:
                continue
            k = m["kind"]
            go = False
            if k == "stop":
                go = t >= m["t_go"]
            elif k == "step_out":
                s_e = m["ego_s"] - e.s  # distance along the ego's route to the step-out point
                go = 0.0 < s_e <= max(e.v, 3.0) * m["tta"] + 4.0
            elif k == "cut_in":
                if a.path is e.path or (a.arm_in >= 0 and a.exit_s > a.s > a.stop_s - m["length"] - 15.0):
                    continue
                s_on, lat = e.path.project(a.center)
                gap = s_on - e.s - EGO_CENTER_OFFSET - 0.5 * a.length - 0.5 * EGO_LENGTH
                rel = (a.yaw - e.yaw + math.pi) % (2 * math.pi) - math.pi
                if (0.6 * LANE_WIDTH < abs(lat) < 1.4 * LANE_WIDTH and abs(rel) < 0.3
                        and m["gap_lo"] <= gap <= m["gap_hi"] and a.v > 1.0
                        and s_on + m["length"] + 10 < e.path.length
                        and (a.arm_in < 0 or a.s < a.stop_s - m["length"] - 15.0 or a.s > a.exit_s)
                        and self._lane_free(a, e.path, s_on, 0.0, 10.0 + a.v, ignore_ego=True)):
                    go = True
                    m["target"], m["target_kw"] = e.path, dict(stop_s=e.stop_s, exit_s=e.exit_s,
                                                              arm_in=e.arm_in, turn=e.turn)
            elif k == "lane_change":
                if a.arm_in >= 0 and a.s <= a.exit_s + 5.0:
                    continue
                for tgt in m["targets"]:
                    s_on, lat = tgt.project(a.center)
                    if (0.6 * LANE_WIDTH < abs(lat) < 1.4 * LANE_WIDTH and s_on + m["length"] + 10 < tgt.length
                            and self._lane_free(a, tgt, s_on, 8.0 + a.v, 12.0 + a.v, ignore_ego=False)):
                        go = True
                        m["target"], m["target_kw"] = tgt, dict(stop_s=math.inf, exit_s=-math.inf, arm_in=-1,
                                                               turn="none")
                        break
            elif k == "drift":
                ahead, left, rel = self._ego_frame(a)
                go = (m["d_lo"] <= ahead <= m["d_hi"] and abs(left) < 2.0 * LANE_WIDTH
                      and abs(abs(rel) - math.pi) < 0.35 and a.v > 2.0
                      and (a.arm_in < 0 or a.s + m["length"] + 5.0 < a.stop_s or a.s > a.exit_s))
            if go:
                m["state"] = "active"
                a.hz_t0 = t
                if k == "step_out":
                    a.t_start = t
                if k in ("cut_in", "lane_change"):
                    s_on, lat = m["target"].project(a.center)
                    m["s0"], m["d0"], m["d1"] = a.s, a.lat, a.lat - lat
                    m["length"] = max(a.v, 3.0) * m["duration"]
                if k == "drift":
                    m["s0"] = a.s

    def _stop_accel(self, a: Agent, m: dict, dt: float) -> float:
        """Brake at the manoeuvre's deceleration to a standstill, wait, then drive on (IDM)."""
        if a.v > 1e-6:
            m["t_stopped"] = self.t + dt
            return -min(m["decel"], a.v / dt)
        if self.t >= m["t_stopped"] + m["hold"]:
            m["state"], a.hz_t1 = "done", self.t
        return 0.0

    def _lateral(self, a: Agent, m: dict) -> None:
        """Lateral offset along the manoeuvre (a smooth quintic in arc length, so the yaw
        follows the motion and a vehicle that stops mid-manoeuvre stops sideways too)."""
        u = a.s - m["s0"]
        if m["kind"] == "drift":
            lr, lh, amp = m["ramp"], m["hold_len"], m["amp"]
            if u < lr:
                f, df = _smooth(u / lr)
                a.lat, a.lat_slope = amp * f, amp * df / lr
            elif u < lr + lh:
                a.lat, a.lat_slope = amp, 0.0
            elif u < 2 * lr + lh:
                f, df = _smooth((u - lr - lh) / lr)
                a.lat, a.lat_slope = amp * (1 - f), -amp * df / lr
            else:
                a.lat, a.lat_slope = 0.0, 0.0
                m["state"], a.hz_t1 = "done", self.t
            return
        L = m["length"]
        if u < L:
            f, df = _smooth(u / L)
            a.lat = m["d0"] + (m["d1"] - m["d0"]) * f
            a.lat_slope = (m["d1"] - m["d0"]) * df / L
            return
        # done: continue on the target lane (offset by the tiny residual, no jump)
        x, y, h = (float(v) for v in a.path.pose(a.s))
        a.lat = m["d1"]
        px, py = x - a.lat * math.sin(h), y + a.lat * math.cos(h)
        tgt = m["target"]
        s_on, lat = tgt.project((px, py))
        a.path, a.s, a.lat, a.lat_slope = tgt, s_on, lat, 0.0
        for k_, v_ in m["target_kw"].items():
            setattr(a, k_, v_)
        m["state"], a.hz_t1 = "done", self.t

    # -- queries ----------------------------------------------------------------------
    def boxes(self, include_ego: bool = False) -> dict[str, np.ndarray]:
        """Current boxes of alive actors: id, class index, centre, size, yaw, velocity."""
        sel = [a for a in self.agents if a.alive and (include_ego or not a.is_ego)]
        out = {
            "id": np.array([a.id for a in sel], np.int64),
            "cls": np.array([CLASS_INDEX.get(a.cls, -1) for a in sel], np.int64),
            "xy": np.array([a.center for a in sel], np.float64).reshape(-1, 2),
            "lwh": np.array([(a.length, a.width, a.height) for a in sel], np.float64).reshape(-1, 3),
            "yaw": np.array([a.yaw for a in sel], np.float64),
            "vxy": np.array([(a.ground_speed * math.cos(a.yaw), a.ground_speed * math.sin(a.yaw)) for a in sel],
                            np.float64).reshape(-1, 2),
        }
        return out


# ------------------------------------------------------------------------------------
# scene generation


@dataclass
class SceneSpec:
    """The random choices of a scene (kept for inspection and the turning filter)."""

    seed: int
    layout: str  # 'junction' or 'corridor'
    ego_turn: str  # 'left' | 'right' | 'straight' | 'none'
    n_main: int
    n_cross: int
    ego_speed: float
    density: float
    extras: dict = field(default_factory=dict)


def _size(rng, cls):
    (l0, l1), (w0, w1), (h0, h1) = SIZES[cls]
    return float(rng.uniform(l0, l1)), float(rng.uniform(w0, w1)), float(rng.uniform(h0, h1))


_CAR_COLORS = [(200, 200, 200), (30, 30, 35), (150, 20, 25), (25, 45, 120), (235, 235, 230),
               (90, 95, 100), (170, 140, 90), (40, 90, 60), (200, 120, 30), (110, 20, 60)]


def _color(rng, cls):
    if cls in ("car", "truck", "trailer"):
        base = _CAR_COLORS[int(rng.integers(len(_CAR_COLORS)))]
    elif cls == "bus":
        base = [(210, 170, 30), (170, 30, 30), (30, 80, 160), (220, 220, 220)][int(rng.integers(4))]
    elif cls == "construction_vehicle":
        base = (230, 170, 20)
    elif cls in ("bicycle", "motorcycle"):
        base = (int(rng.integers(30, 220)), int(rng.integers(30, 220)), int(rng.integers(30, 220)))
    elif cls == "pedestrian":
        base = (int(rng.integers(20, 200)), int(rng.integers(20, 160)), int(rng.integers(20, 200)))
    elif cls == "barrier":
        base = (225, 225, 225) if rng.random() < 0.5 else (200, 40, 30)
    else:  # traffic_cone
        base = (245, 110, 20)
    jit = rng.integers(-15, 16, size=3)
    return tuple(int(np.clip(c + j, 0, 255)) for c, j in zip(base, jit))


def _vehicle_class(rng, allow_cyclist=True):
    r = rng.random()
    if r < 0.72:
        return "car"
    if r < 0.83:
        return "truck"
    if r < 0.88:
        return "bus"
    if allow_cyclist and r < 0.94:
        return "bicycle" if rng.random() < 0.6 else "motorcycle"
    return "car"


class _Builder:
    def __init__(self, rng):
        self.rng = rng
        self.agents: list[Agent] = []

    def add(self, **kw) -> Agent:
        a = Agent(id=len(self.agents), **kw)
        self.agents.append(a)
        return a

    def vehicle(self, cls, path, s, v0, **kw) -> Agent:
        rng = self.rng
        l, w, h = _size(rng, cls)
        slow = cls in ("bicycle",)
        big = cls in ("truck", "bus")
        v0 = float(min(v0, rng.uniform(4.0, 6.5))) if slow else v0 * (0.85 if big else 1.0)
        return self.add(cls=cls, kind="vehicle", length=l, width=w, height=h, path=path, s=s,
                        v=v0 * float(rng.uniform(0.6, 1.0)), v0=v0,
                        a_max=float(rng.uniform(1.0, 1.8)) if not big else 0.9,
                        headway=float(rng.uniform(1.1, 1.8)), color=_color(rng, cls), **kw)

    def static(self, cls, x, y, yaw) -> Agent:
        l, w, h = _size(self.rng, cls)
        return self.add(cls=cls, kind="static", length=l, width=w, height=h, x=x, y=y, yaw=yaw,
                        color=_color(self.rng, cls))

    def pedestrian(self, path, t_start, speed) -> Agent:
        l, w, h = _size(self.rng, "pedestrian")
        return self.add(cls="pedestrian", kind="ped", length=l, width=w, height=h, path=path,
                        v0=speed, t_start=t_start, color=_color(self.rng, "pedestrian"))


def _free(occupied: list[tuple[Path, float, float]], path: Path, s: float, half: float) -> bool:
    """No already-placed vehicle on (nearly) the same spot."""
    p = path.point(s)
    for q, qs, qh in occupied:
        if np.linalg.norm(q.point(qs) - p) < half + qh + 3.0:
            return False
    return True


def _populate_lane(b: _Builder, occupied, make_path, s_lo, s_hi, density, speed, lane_tag) -> None:
    """Vehicles along a lane at random gaps; ``make_path()`` returns (path, kw) per vehicle."""
    rng = b.rng
    s = s_lo + float(rng.uniform(0.0, 25.0))
    while s < s_hi:
        cls = _vehicle_class(rng, allow_cyclist=lane_tag == "outer")
        path, kw = make_path()
        l_half = 0.5 * SIZES[cls][0][1]
        if _free(occupied, path, s, l_half):
            b.vehicle(cls, path, s, speed * float(rng.uniform(0.8, 1.15)), **kw)
            occupied.append((path, s, l_half))
        s += float(rng.uniform(15.0, 55.0)) / max(density, 0.2)


def _parked_and_works(b: _Builder, net: Network, rng, avoid: list[np.ndarray]) -> None:
    """Parked vehicles on shoulders; barrier/cone groups at the road side."""
    for road in net.roads:
        if road.shoulder_right <= 0:
            continue
        off = -(road.n_out * LANE_WIDTH + 0.5 * road.shoulder_right)
        s = float(rng.uniform(15.0, 40.0))
        while s < road.ref.length - 10:
            x, y, h = road.ref.pose(s)
            n = np.array([-math.sin(h), math.cos(h)])
            p = np.array([x, y]) + off * n
            if min((np.linalg.norm(p - q) for q in avoid), default=1e9) > 14.0:
                r = rng.random()
                if r < 0.55:
                    cls = "car" if rng.random() < 0.85 else str(rng.choice(
                        ["truck", "construction_vehicle", "trailer"]))
                    b.static(cls, float(p[0]), float(p[1]), float(h + rng.normal(0, 0.03)))
                elif r < 0.65:
                    cls = "barrier" if rng.random() < 0.5 else "traffic_cone"
                    for k in range(int(rng.integers(2, 5))):
                        q = p + (k * (2.4 if cls == "barrier" else 1.5)) * np.array([math.cos(h), math.sin(h)])
                        b.static(cls, float(q[0]), float(q[1]), float(h))
            s += float(rng.uniform(8.0, 30.0))


def _pedestrians(b: _Builder, net: Network, rng, density: float, record_t: float) -> None:
    for c in net.crossings:
        road = net.roads[c.road]
        n = int(rng.poisson(1.2 * density))
        for _ in range(n):
            s = float(rng.uniform(c.s0 + 0.6, c.s1 - 0.6))
            x, y, h = road.ref.pose(s)
            nrm = np.array([-math.sin(h), math.cos(h)])
            p0 = np.array([x, y]) - (road.half_right + 1.5) * nrm
            p1 = np.array([x, y]) + (road.half_left + 1.5) * nrm
            if rng.random() < 0.5:
                p0, p1 = p1, p0
            path = Path(np.linspace(p0, p1, 20))
            speed = float(rng.uniform(1.0, 1.6))
            if c.arm >= 0 and net.junction is not None:
                t_start = _walk_start(net, c.arm, rng, path.length / speed, record_t)
            else:
                t_start = float(rng.uniform(-2.0, 18.0))
            b.pedestrian(path, t_start, speed)
    # sidewalk walkers: along a kerb, both directions
    for road in net.roads:
        for _ in range(int(rng.poisson(1.5 * density * road.ref.length / 200.0))):
            side = 1.0 if rng.random() < 0.5 else -1.0
            off = side * ((road.half_left if side > 0 else road.half_right) + 1.8)
            lane = road.ref.offset(off)
            s0 = float(rng.uniform(0.0, max(1.0, lane.length - 40.0)))
            seg = Path(lane.xy[(lane.s >= s0) & (lane.s <= s0 + 40.0)])
            if rng.random() < 0.5:
                seg = seg.reversed()
            b.pedestrian(seg, float(rng.uniform(-5.0, 3.0)), float(rng.uniform(0.9, 1.5)))


def _walk_start(net: Network, arm: int, rng, cross_time: float, record_t: float) -> float:
    """The start of a pedestrian phase (all vehicle lights red) within the recording."""
    j = net.junction
    t = -BURN_IN + float(rng.uniform(0.0, record_t))
    for _ in range(2000):
        if j.walk_phase(t) and not j.walk_phase(t - 0.1):
            return t + float(rng.uniform(0.0, 1.5))
        t += 0.1
    return t


def _random_rigid(rng) -> np.ndarray:
    a = float(rng.uniform(-math.pi, math.pi))
    m = np.eye(3)
    m[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    m[:2, 2] = rng.uniform(-800.0, 800.0, size=2)
    return m


def build_world(seed: int, force_turn: str | None = None, hazards: bool = True,
                ego_reaction: float | None = None) -> tuple[World, SceneSpec]:
    """Lay out a scene from ``seed`` and return its world at the start of the burn-in
    (``hazards=False``: without the hazard manoeuvres)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 1]))
    layout = "junction" if (force_turn is not None or rng.random() < 0.85) else "corridor"
    ego_speed = float(rng.uniform(7.5, 13.5))
    density = float(rng.uniform(0.5, 1.4))
    b = _Builder(rng)
    occupied: list = []
    if layout == "junction":
        n_main = int(rng.choice([1, 2, 2, 3]))
        n_cross = int(rng.choice([1, 1, 2, 2, 3]))
        if force_turn is not None:
            turn = force_turn
            d_stop = float(rng.uniform(5.0, 35.0))
        else:
            turn = str(rng.choice(["left", "right", "straight"], p=[0.33, 0.33, 0.34]))
            d_stop = float(rng.uniform(5.0, 45.0))
        start_back = d_stop + BURN_IN * ego_speed
        shoulders = [float(rng.choice([0.0, 2.5])) for _ in range(4)]
        arm_len = [280.0, 170.0, start_back + 90.0, 170.0]
        arm_len[{"left": 1, "right": 3, "straight": 0}[turn]] = 280.0
        net = R.build_junction_network(rng, n_main, n_cross, arm_len, curve_prob=0.35, shoulders=shoulders)
        j = net.junction
        j.green = (float(rng.uniform(9.0, 13.0)), float(rng.uniform(4.0, 6.0)),
                   float(rng.uniform(6.0, 9.0)), float(rng.uniform(3.5, 5.0)))
        j.clearance = 2.0
        j.walk = float(rng.uniform(5.0, 7.0))
        # phase the lights so the ego meets its green about seven times in ten
        t_arrive = d_stop / ego_speed
        g0, g1 = j.slot(j.phase_of(2, turn))
        if rng.random() < 0.7:
            u = float(rng.uniform(g0 - 2.0, g1 - 1.0))
        else:
            u = float(rng.uniform(g1, g0 + j.cycle - 2.0))
        j.offset = (u - t_arrive) % j.cycle
        net.transform(_random_rigid(rng))
        arm_out = {"left": 1, "right": 3, "straight": 0}[turn]
        lane = 0 if turn == "left" else (n_main - 1 if turn == "right" else int(rng.integers(n_main)))
        n_out = n_cross if arm_out % 2 else n_main
        path, stop_s, exit_s = R.route_path(net, 2, lane, arm_out, min(lane, n_out - 1))
        ego_s = stop_s - start_back
        ego = b.add(cls="car", kind="vehicle", length=EGO_LENGTH, width=EGO_WIDTH, height=EGO_HEIGHT,
                    path=path, s=ego_s, v=ego_speed * float(rng.uniform(0.7, 1.0)), v0=ego_speed,
                    a_max=1.5, headway=1.4, stop_s=stop_s, exit_s=exit_s, arm_in=2, turn=turn,
                    is_ego=True, color=(0, 0, 0))
        occupied.append((path, ego_s, 2.5))
        _lead_vehicle(b, occupied, rng, path, ego_s, ego_speed,
                      dict(stop_s=stop_s, exit_s=exit_s, arm_in=2, turn=turn))
        # traffic on every lane of every arm
        for arm in range(4):
            road = net.roads[arm]
            n = road.n_in
            for li in range(n):
                choices = ["straight"] + (["left"] if li == 0 else []) + (["right"] if li == n - 1 else [])

                def mk(arm=arm, li=li, choices=choices):
                    t = str(rng.choice(choices))
                    ao = {"straight": (arm + 2) % 4, "left": (arm + 3) % 4, "right": (arm + 1) % 4}[t]
                    no = net.roads[ao].n_out
                    p, ss, es = R.route_path(net, arm, li, ao, min(li, no - 1))
                    return p, dict(stop_s=ss, exit_s=es, arm_in=arm, turn=t)

                _, probe_kw = mk()
                hi = probe_kw["stop_s"] - 4.0  # queue up to the stop line
                lo = 0.0 if arm == 2 else max(0.0, hi - 160.0)
                _populate_lane(b, occupied, mk, lo, hi, 0.6 * density, ego_speed,
                               "outer" if li == n - 1 else "inner")
            for li in range(road.n_out):
                lp = road.lane("out", li)
                _populate_lane(b, occupied, lambda lp=lp: (lp, {}), 20.0, min(lp.length - 30.0, 170.0),
                               0.6 * density, ego_speed, "outer" if li == road.n_out - 1 else "inner")
        avoid = [net.junction.center]
    else:
        turn = "none"
        n_main = int(rng.choice([1, 2, 2, 3]))
        n_cross = 0
        n_in = int(rng.choice([0, 1, 2])) if n_main > 1 else 1
        shoulder = float(rng.choice([0.0, 2.5]))
        length = 120.0 + (BURN_IN + 30.0) * ego_speed + 100.0
        net = R.build_corridor_network(rng, n_main, n_in, length, curve_prob=0.6, shoulder=shoulder,
                                       midblock=int(rng.integers(0, 3)))
        net.transform(_random_rigid(rng))
        road = net.roads[0]
        lane = int(rng.integers(n_main))
        path = road.lane("out", lane)
        ego_s = 40.0
        ego = b.add(cls="car", kind="vehicle", length=EGO_LENGTH, width=EGO_WIDTH, height=EGO_HEIGHT,
                    path=path, s=ego_s, v=ego_speed * float(rng.uniform(0.7, 1.0)), v0=ego_speed,
                    a_max=1.5, headway=1.4, is_ego=True, color=(0, 0, 0))
        occupied.append((path, ego_s, 2.5))
        _lead_vehicle(b, occupied, rng, path, ego_s, ego_speed, {})
        for li in range(road.n_out):
            lp = road.lane("out", li)
            _populate_lane(b, occupied, lambda lp=lp: (lp, {}), max(0.0, ego_s - 40.0),
                           min(lp.length - 40.0, ego_s + 40.0 * ego_speed), density,
                           ego_speed, "outer" if li == road.n_out - 1 else "inner")
        for li in range(road.n_in):
            lp = road.lane("in", li)
            _populate_lane(b, occupied, lambda lp=lp: (lp, {}), 0.0, lp.length - 40.0, 0.8 * density,
                           ego_speed, "outer" if li == road.n_in - 1 else "inner")
        avoid = []
    _parked_and_works(b, net, rng, avoid)
    _pedestrians(b, net, rng, density, SCENE_SAMPLES / 2.0)
    if hazards:  # their own random stream: the scene without them is the same as before
        _hazards(b.agents, net, np.random.default_rng(np.random.SeedSequence([int(seed), 7])), ego,
                 ego_speed, turn if layout == "junction" else None, lane)
    world = World(net, b.agents, t=-BURN_IN, a_lat=float(rng.uniform(1.6, 2.4)), ego_reaction=ego_reaction)
    spec = SceneSpec(seed=int(seed), layout=layout, ego_turn=turn, n_main=n_main, n_cross=n_cross,
                     ego_speed=ego_speed, density=density)
    return world, spec


# ------------------------------------------------------------------------------------
# hazards (rates in the module docstring)

P_STOP_LEAD = 0.35  # the ego's lead vehicle (if any) stops in the lane
P_STOPPED_AHEAD = 0.12  # a vehicle already stands in the ego's lane ahead (double-parked, broken down)
P_BROKEN_DOWN = 0.4  # a stopping vehicle stays (broken down); else it drives on after 3-10 s
P_STOP_ANY = 0.03  # per other vehicle: stops somewhere in its lane
P_STEP_OUT = 0.3  # a pedestrian steps out between parked cars ahead of the ego
P_CUT_IN = 0.5  # per vehicle in a lane beside the ego's (at most 3 per scene): cuts in
P_LANE_CHANGE = 0.15  # per vehicle on a multi-lane road: changes lanes
P_CUT_IN_SPAWN = 0.5  # a faster car behind the ego in the lane beside it, that overtakes and cuts in
P_DRIFT = 0.7  # per oncoming car in the lane at the centre line (at most 5): drifts over it


def _lane_of(net: Network, pt, yaw: float):
    """(road index, 'out' | 'in', lane index) of the lane a point with heading ``yaw`` is in."""
    for k, road in enumerate(net.roads):
        s_r, lat = road.ref.project(pt)
        if not 0.0 < s_r < road.ref.length or not -road.half_right - 0.5 < lat < road.half_left + 0.5:
            continue
        h = float(road.ref.pose(s_r)[2])
        d = (yaw - h + math.pi) % (2 * math.pi) - math.pi
        if abs(d) < 0.6 and lat < 0:
            li = int(-lat // LANE_WIDTH)
            if li < road.n_out:
                return k, "out", li
        if abs(abs(d) - math.pi) < 0.6 and lat > 0:
            li = int(lat // LANE_WIDTH)
            if li < road.n_in:
                return k, "in", li
    return None


def _hazards(agents: list[Agent], net: Network, rng, ego: Agent, ego_speed: float, junction_turn,
             ego_lane: int) -> None:
    """Attach hazard manoeuvres to the traffic (and add the actors some need)."""
    hb = _Builder(rng)
    hb.agents = agents
    if rng.random() < P_CUT_IN_SPAWN:
        _cut_in_spawn(hb, net, rng, ego, ego_speed, junction_turn, ego_lane)
    lanes: dict = {}

    def lane_path(k, d, li):
        if (k, d, li) not in lanes:
            lanes[(k, d, li)] = net.roads[k].lane(d, li)
        return lanes[(k, d, li)]

    # the lanes the ego drives: (road, direction, lane)
    ego_lanes = []
    for u in (0.0, 0.3, 0.6, 0.9):
        q = ego.path.point(ego.s + u * (ego.path.length - ego.s))
        h = float(ego.path.pose(ego.s + u * (ego.path.length - ego.s))[2])
        lo = _lane_of(net, q, h)
        if lo is not None and lo not in ego_lanes:
            ego_lanes.append(lo)
    vehicles = [a for a in agents if a.kind == "vehicle" and not a.is_ego]
    where = {a.id: _lane_of(net, a.path.point(a.s), float(a.path.pose(a.s)[2])) for a in vehicles}
    # stopped / breaking-down vehicles
    lead = None
    for a in vehicles:
        if a.path is ego.path and a.s > ego.s and (lead is None or a.s < lead.s):
            lead = a

    def stop(a, t_go, decel):
        hold = math.inf if rng.random() < P_BROKEN_DOWN else float(rng.uniform(3.0, 10.0))
        a.man = dict(kind="stop", state="pending", t_lo=-BURN_IN, t_hi=math.inf, t_go=t_go,
                     decel=decel, hold=hold, t_stopped=t_go)

    if lead is not None and rng.random() < P_STOP_LEAD:
        stop(lead, float(rng.uniform(0.5, 14.0)), float(rng.uniform(2.5, 5.0)))
    if rng.random() < P_STOPPED_AHEAD:
        s_v = ego.s + ego_speed * (BURN_IN + float(rng.uniform(3.0, 14.0)))
        q = ego.path.point(s_v)
        clear = all(np.hypot(*(np.array(b.center) - q)) > 12.0 for b in vehicles)
        if s_v < ego.path.length - 30 and clear and (junction_turn is None or not
                                                     ego.stop_s - 20 < s_v < ego.exit_s + 10):
            a = hb.vehicle(_vehicle_class(rng, allow_cyclist=False), ego.path, s_v, ego_speed,
                           stop_s=ego.stop_s, exit_s=ego.exit_s, arm_in=ego.arm_in, turn=ego.turn)
            a.v = 0.0
            stop(a, -BURN_IN, 4.0)
    for a in vehicles:
        if a.man is None and rng.random() < P_STOP_ANY:
            stop(a, float(rng.uniform(-3.0, 17.0)), float(rng.uniform(2.5, 5.0)))
    # cut-ins from the lanes beside the ego's, lane changes on multi-lane roads
    beside = {(k, d, li + o) for k, d, li in ego_lanes for o in (-1, 1)}
    n_cut = 0
    for a in vehicles:
        w = where[a.id]
        if a.man is not None or w is None:
            continue
        if w in beside and n_cut < 3 and a.cls not in ("bicycle",) and rng.random() < P_CUT_IN:
            dur = float(rng.uniform(2.0, 4.0))
            a.man = dict(kind="cut_in", state="pending", t_lo=0.0, t_hi=17.0, duration=dur,
                         length=max(a.v0, 3.0) * dur, gap_lo=float(rng.uniform(3.0, 8.0)),
                         gap_hi=float(rng.uniform(12.0, 22.0)))
            ahead, _ = ego.path.project(a.center)
            if ahead > ego.s:  # ahead of the ego: slower, so the ego catches up
                a.v0 = min(a.v0, ego_speed * float(rng.uniform(0.75, 0.95)))
            else:  # behind: faster, it overtakes and cuts in in front of the ego
                a.v0 = max(a.v0, ego_speed * float(rng.uniform(1.15, 1.4)))
            n_cut += 1
            continue
        k, d, li = w
        n_dir = net.roads[k].n_out if d == "out" else net.roads[k].n_in
        if a.arm_in < 0 and n_dir > 1 and rng.random() < P_LANE_CHANGE:
            targets = [lane_path(k, d, j) for j in (li - 1, li + 1) if 0 <= j < n_dir]
            order = rng.permutation(len(targets))
            t0 = float(rng.uniform(-4.0, 16.0))
            dur = float(rng.uniform(2.5, 4.0))
            a.man = dict(kind="lane_change", state="pending", t_lo=t0, t_hi=t0 + 4.0, duration=dur,
                         length=max(a.v0, 3.0) * dur, targets=[targets[i] for i in order])
    # oncoming cars drifting over the centre line (and back)
    opposite = {(k, "in" if d == "out" else "out", 0) for k, d, _ in ego_lanes}
    n_drift = 0
    for a in vehicles:
        if a.man is None and where[a.id] in opposite and a.cls == "car" and n_drift < 5 \
                and rng.random() < P_DRIFT:
            v = max(a.v0, 3.0)
            ramp, hold = v * float(rng.uniform(1.2, 2.0)), v * float(rng.uniform(0.5, 2.0))
            d_lo = float(rng.uniform(25.0, 45.0))
            a.man = dict(kind="drift", state="pending", t_lo=-1.0, t_hi=17.0, amp=float(rng.uniform(1.35, 1.6)),
                         ramp=ramp, hold_len=hold, length=2 * ramp + hold, d_lo=d_lo, d_hi=d_lo + 15.0)
            n_drift += 1
    # a pedestrian stepping out between parked cars, ahead of the ego (not at a crossing)
    if rng.random() < P_STEP_OUT:
        _step_out(hb, net, rng, ego, ego_speed, junction_turn)


def _cut_in_spawn(hb: _Builder, net: Network, rng, ego: Agent, ego_speed: float, junction_turn,
                  ego_lane: int) -> None:
    """A car 10-30 m behind the ego in a lane beside it, 20-40 % faster: it overtakes and cuts
    in (the cut-in manoeuvre is attached by :func:`_hazards`)."""
    n = net.roads[0].n_out if junction_turn is None else net.roads[2].n_in
    sides = [li for li in (ego_lane - 1, ego_lane + 1) if 0 <= li < n]
    if not sides or (junction_turn is not None and junction_turn != "straight"):
        return
    li = sides[int(rng.integers(len(sides)))]
    if junction_turn is None:
        path, kw = net.roads[0].lane("out", li), {}
    else:
        path, ss, es = R.route_path(net, 2, li, 0, min(li, net.roads[0].n_out - 1))
        kw = dict(stop_s=ss, exit_s=es, arm_in=2, turn="straight")
    s_e, _ = path.project(ego.path.point(ego.s))
    s_c = s_e - float(rng.uniform(10.0, 30.0))
    q = path.point(s_c)
    if s_c < 0 or any(np.hypot(*(np.array(a.center) - q)) < 10.0 for a in hb.agents if a.kind == "vehicle"):
        return
    a = hb.vehicle("car", path, s_c, ego_speed * float(rng.uniform(1.2, 1.4)), **kw)
    a.v = min(a.v0, ego.v * 1.1)
    dur = float(rng.uniform(2.0, 4.0))
    a.man = dict(kind="cut_in", state="pending", t_lo=0.0, t_hi=17.0, duration=dur, length=a.v0 * dur,
                 gap_lo=float(rng.uniform(3.0, 8.0)), gap_hi=float(rng.uniform(12.0, 22.0)))


def _step_out(hb: _Builder, net: Network, rng, ego: Agent, ego_speed: float, junction_turn) -> None:
    for _ in range(6):
        s_p = ego.s + ego_speed * (BURN_IN + float(rng.uniform(2.0, 14.0)))
        if s_p > ego.path.length - 30 or (junction_turn is not None and ego.stop_s - 15 < s_p < ego.exit_s + 20):
            continue
        q = ego.path.point(s_p)
        if any(np.hypot(*(np.mean(c.polygon, 0) - q)) < 14.0 for c in net.crossings):
            continue
        lo = _lane_of(net, q, float(ego.path.pose(s_p)[2]))
        if lo is None:
            continue
        road = net.roads[lo[0]]
        s_r, _ = road.ref.project(q)
        if not 12.0 < s_r < road.ref.length - 12.0:
            continue
        x, y, h = (float(v) for v in road.ref.pose(s_r))
        nrm, fwd = np.array([-math.sin(h), math.cos(h)]), np.array([math.cos(h), math.sin(h)])
        if road.shoulder_right > 0 or road.shoulder_left > 0:
            side = -1.0 if road.shoulder_right > 0 and (road.shoulder_left <= 0 or rng.random() < 0.5) else 1.0
        else:
            side = -1.0 if rng.random() < 0.5 else 1.0
        half_from = road.half_right if side < 0 else road.half_left
        half_to = road.half_left if side < 0 else road.half_right
        p0 = np.array([x, y]) + side * (half_from + 1.2) * nrm
        p1 = np.array([x, y]) - side * (half_to + 1.2) * nrm
        shoulder = road.shoulder_right if side < 0 else road.shoulder_left
        if shoulder > 0:  # two parked cars with the gap the pedestrian comes through
            centre = np.array([x, y]) + side * (half_from - 0.5 * shoulder) * nrm
            for a in hb.agents:  # make room: parked actors on that spot go
                if a.kind == "static" and np.hypot(*(np.array(a.center) - centre)) < 9.0:
                    a.alive = False
            for sgn in (-1.0, 1.0):
                l_car = float(rng.uniform(4.0, 4.9))
                c = centre + sgn * (0.5 * l_car + 0.6) * fwd
                yaw = h if side < 0 else h + math.pi
                car = hb.static("car", float(c[0]), float(c[1]), float(yaw + rng.normal(0, 0.03)))
                car.length = l_car
        path = Path(np.linspace(p0, p1, 24))
        ped = hb.pedestrian(path, math.inf, float(rng.uniform(1.3, 1.9)))
        ped.man = dict(kind="step_out", state="pending", t_lo=-1.0, t_hi=17.0, ego_s=s_p,
                       tta=float(rng.uniform(2.0, 4.0)), off_road_s=path.length - 1.2)
        return


def _lead_vehicle(b: _Builder, occupied, rng, path: Path, ego_s: float, ego_speed: float, kw) -> None:
    """Often a slower vehicle ahead of the ego in its lane, so the ego must follow it."""
    if rng.random() > 0.55:
        return
    s = ego_s + BURN_IN * ego_speed * 0.6 + float(rng.uniform(12.0, 40.0))
    if s > path.length - 20:
        return
    cls = "bicycle" if rng.random() < 0.15 else _vehicle_class(rng, allow_cyclist=False)
    if _free(occupied, path, s, 0.5 * SIZES[cls][0][1]):
        a = b.vehicle(cls, path, s, ego_speed * float(rng.uniform(0.45, 0.85)), **kw)
        occupied.append((path, s, 0.5 * a.length))


# ------------------------------------------------------------------------------------
# recorded scenes


@dataclass
class Scene:
    """One simulated scene: the network, actor attributes and recorded tracks.

    ``ego`` [RECORD_STEPS + 1, 5] at 10 Hz: x, y, yaw (rear axle), speed, accel.
    ``tracks`` [RECORD_SAMPLES, N, 5] at 2 Hz: box centre x, y, yaw, speed, alive (0/1).
    ``ego_interaction`` [RECORD_STEPS + 1]: deceleration the ego's IDM took because of agents.
    ``ego_held`` [RECORD_STEPS + 1]: speed below 80% of the free (rules-only) desired speed
    while an agent was the binding constraint.
    """

    seed: int
    spec: SceneSpec
    net: Network
    agents: list[Agent]  # attributes (class, size, colour); poses come from ``tracks``
    ego: np.ndarray
    tracks: np.ndarray
    ego_interaction: np.ndarray
    signal: np.ndarray  # [RECORD_SAMPLES, 4] green flag per junction arm (all True: no junction)
    ego_lead: np.ndarray  # [RECORD_STEPS + 1] id of the ego's IDM lead actor (-1: none)
    ego_kappa: np.ndarray  # [RECORD_STEPS + 1] planned-route curvature at the ego (look-ahead
    # smoothed: not causal, not an input; ego status uses ``ego_steer``)
    timestamp0: int  # microseconds of sample 0
    appearance: dict
    # [RECORD_STEPS + 1] road-wheel angle (rad, + left) the ego applied at each step: the
    # backward curvature of its own driven track, atan(WHEELBASE * dyaw / ds) over the last
    # 0.1 s step, held while it moves less than STEER_MIN_DS (stopped)
    ego_steer: np.ndarray = None
    ego_prev: np.ndarray = None  # (5,) the ego row of the last burn-in step (history of step 0)
    # [RECORD_STEPS + 1, N] int8: per step and actor, 1 + HAZARD_KINDS index while the actor's
    # hazard manoeuvre is ongoing (or ended < HAZARD_TAIL s ago), else 0
    hazard: np.ndarray = None

    @property
    def num_samples(self) -> int:
        return SCENE_SAMPLES

    def ego_pose(self, sample: int) -> tuple[float, float, float]:
        x, y, yaw = self.ego[sample * SAMPLE_EVERY, :3]
        return float(x), float(y), float(yaw)

    def ego2world(self, sample: int) -> np.ndarray:
        from prismad.geometry import se2_matrix

        return se2_matrix(*self.ego_pose(sample))

    def timestamp(self, sample: int) -> int:
        return self.timestamp0 + sample * 500_000

    @property
    def ego_turns(self) -> bool:
        """Whether the ego turned at the junction during the 40 samples."""
        return bool(self.spec.extras.get("turned_in_scene", False))


def simulate_scene(seed: int, force_turn: str | None = None, hazards: bool = True,
                   ego_reaction: float | None = None) -> Scene:
    """Generate and simulate one scene (deterministic for ``seed``); ``hazards=False``: the
    traffic without the hazard manoeuvres (closed-loop base scenes); ``ego_reaction``: the
    ego driver's reaction time in s (default :data:`EGO_REACTION`)."""
    world, spec = build_world(seed, force_turn, hazards=hazards, ego_reaction=ego_reaction)
    n_burn = int(round(BURN_IN / SIM_DT))
    for _ in range(n_burn):
        world.step(SIM_DT)
    n = len(world.agents)
    ego_rec = np.zeros((RECORD_STEPS + 1, 5))
    inter = np.zeros(RECORD_STEPS + 1)
    lead = np.full(RECORD_STEPS + 1, -1, np.int64)
    kap = np.zeros(RECORD_STEPS + 1)
    tracks = np.zeros((RECORD_SAMPLES, n, 5))
    signal = np.ones((RECORD_SAMPLES, 4), bool)
    ego = world.ego
    steer_rec = np.zeros(RECORD_STEPS + 1)
    hz = np.zeros((RECORD_STEPS + 1, n), np.int8)
    ego_prev = np.array(world.ego_prev_row, np.float64)
    for step in range(RECORD_STEPS + 1):
        if step:
            world.step(SIM_DT)
        ego_rec[step] = (ego.x, ego.y, ego.yaw, ego.v, ego.accel)
        steer_rec[step] = world.ego_steer
        for a in world.hazard_agents:
            hz[step, a.id] = a.hazard_code(world.t)
        inter[step] = ego.interaction_decel
        lead[step] = getattr(ego, "_lead", -1)
        kap[step] = float(ego.path.curv(ego.s))
        if step % SAMPLE_EVERY == 0:
            k = step // SAMPLE_EVERY
            for i, a in enumerate(world.agents):
                cx, cy = a.center
                tracks[k, i] = (cx, cy, a.yaw, a.ground_speed, 1.0 if a.alive else 0.0)
            if world.net.junction is not None:
                signal[k] = [world.net.junction.arm_green(arm, world.t) for arm in range(4)]
    # did the ego pass the junction's turn within the scene window?
    turned = False
    if spec.ego_turn in ("left", "right"):
        # heading change over the scene (and the 3 s of future the last sample plans for)
        yaw = np.unwrap(ego_rec[: (SCENE_SAMPLES - 1 + EGO_FUTURE) * SAMPLE_EVERY + 1, 2])
        turned = bool(abs(yaw[-1] - yaw[0]) > math.radians(60))
    spec.extras["turned_in_scene"] = turned
    # hazard manoeuvres that started within the 20 s of scene, by kind
    started = [a.man["kind"] for a in world.hazard_agents if 0.0 <= a.hz_t0 < SCENE_SAMPLES / 2.0
               or (a.hz_t0 < 0.0 and a.hz_t1 >= 0.0)]
    spec.extras["hazards"] = {k: started.count(k) for k in HAZARD_KINDS}
    app_rng = np.random.default_rng(np.random.SeedSequence([int(seed), 2]))
    return Scene(seed=int(seed), spec=spec, net=world.net, agents=world.agents, ego=ego_rec,
                 tracks=tracks, ego_interaction=inter, signal=signal, ego_lead=lead, ego_kappa=kap,
                 timestamp0=1_600_000_000_000_000 + int(seed) * 100_000_000,
                 appearance=appearance_params(app_rng), ego_steer=steer_rec, ego_prev=ego_prev,
                 hazard=hz)


def appearance_params(rng: np.random.Generator) -> dict:
    """Per-scene colours and lighting (mild variation so models cannot key on one colour)."""
    sun_az = rng.uniform(-math.pi, math.pi)
    sun_el = rng.uniform(0.35, 1.2)
    return {
        "sky_top": tuple(int(v) for v in np.clip(np.array([90, 140, 205]) + rng.integers(-25, 26, 3), 0, 255)),
        "sky_horizon": tuple(int(v) for v in np.clip(np.array([190, 205, 220]) + rng.integers(-20, 21, 3), 0, 255)),
        "ground": tuple(int(v) for v in np.clip(np.array([95, 120, 70]) + rng.integers(-30, 31, 3), 0, 255)),
        "road": tuple(int(v) for v in np.clip(np.array([78, 78, 82]) + rng.integers(-14, 15) + rng.integers(-4, 5, 3), 0, 255)),
        "sidewalk": tuple(int(v) for v in np.clip(np.array([150, 148, 140]) + rng.integers(-20, 21, 3), 0, 255)),
        "marking": tuple(int(v) for v in np.clip(np.array([230, 230, 225]) + rng.integers(-20, 10, 3), 0, 255)),
        "centre": tuple(int(v) for v in np.clip(np.array([230, 190, 40]) + rng.integers(-20, 20, 3), 0, 255)),
        "sun": (math.cos(sun_el) * math.cos(sun_az), math.cos(sun_el) * math.sin(sun_az), math.sin(sun_el)),
        "ambient": float(rng.uniform(0.45, 0.65)),
        "brightness": float(rng.uniform(0.8, 1.15)),
        "tint": tuple(float(v) for v in rng.uniform(0.93, 1.07, 3)),
        "noise": float(rng.uniform(2.0, 6.0)),
        "noise_seed": int(rng.integers(0, 2**31 - 1)),
    }


def scene_seed(split: str, index: int) -> int:
    """Seed of scene ``index`` of ``split`` (splits use disjoint seed ranges)."""
    if split not in SPLIT_SEED_BASE:
        raise ValueError(f"unknown split {split!r}: use one of {sorted(SPLIT_SEED_BASE)}")
    if not 0 <= index < 10_000_000:
        raise ValueError("scene index out of range")
    return SPLIT_SEED_BASE[split] + int(index)


def load_split_scene(split: str, index: int, hazards: bool = True, ego_reaction: float | None = None) -> Scene:
    """Scene ``index`` of a split. The turning split holds whole scenes whose route turns
    left or right at a junction within the scene: candidate seeds are tried in order until
    one does (deterministic)."""
    if split != "turning":
        return simulate_scene(scene_seed(split, index), hazards=hazards, ego_reaction=ego_reaction)
    for attempt in range(20):
        seed = scene_seed(split, 0) + index * 100 + attempt
        turn = "left" if (index + attempt) % 2 == 0 else "right"
        scene = simulate_scene(seed, force_turn=turn, hazards=hazards, ego_reaction=ego_reaction)
        if scene.ego_turns:
            return scene
    return scene
