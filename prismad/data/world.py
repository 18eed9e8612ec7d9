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

The world runs 5 s of burn-in, then records 26 s at 10 Hz: 20 s of scene (40 samples at
2 Hz, nuScenes-like) plus 6 s so every sample has a complete 12-step agent and 6-step ego
future. :class:`World` is also the stepping engine of closed loop (:mod:`prismad.data.sim`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from prismad.config import DET_CLASSES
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

# Ego geometry: open-loop collision box (DESIGN §3), rear axle origin.
EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT = 4.084, 1.85, 1.6
EGO_CENTER_OFFSET = 0.5  # box centre ahead of the rear axle
WHEELBASE = 2.588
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

    def update_pose(self) -> None:
        if self.path is not None:
            x, y, h = self.path.pose(self.s)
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


class World:
    """The agents of one network, advanced in lock-step by :meth:`step`."""

    LOOKAHEAD_N = 25

    def __init__(self, net: Network, agents: list[Agent], t: float = 0.0, a_lat: float = 2.0):
        self.net = net
        self.agents = agents
        self.t = t
        self.a_lat = a_lat  # lateral acceleration budget on curves (comfort)
        self.ego = next(a for a in agents if a.is_ego)
        for a in agents:
            a.update_pose()
        self.ego_steer = 0.0  # road-wheel angle the ego applied over the last step
        self.ego_prev_row = self._ego_row()  # the ego row at the start of the last step

    # -- rules ------------------------------------------------------------------------
    def _green(self, arm: int) -> bool:
        j = self.net.junction
        return True if j is None or arm < 0 else j.arm_green(arm, self.t)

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
            vx, vy = b.v * math.cos(b.yaw), b.v * math.sin(b.yaw)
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

    def _idm_accels(self, obs: np.ndarray) -> dict[int, float]:
        """IDM accelerations of every moving vehicle, vectorised over vehicles."""
        movers = [i for i, a in enumerate(self.agents)
                  if a.alive and a.kind == "vehicle" and not a.external]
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
        obs = self._obstacles()
        accels = self._idm_accels(obs)
        for i, a in enumerate(self.agents):
            if not a.alive or a.external:
                continue
            if a.kind == "vehicle":
                if not a.reactive:
                    acc = 0.0
                else:
                    acc = accels.get(i, 0.0)
                v_new = max(0.0, a.v + acc * dt)
                a.s += 0.5 * (a.v + v_new) * dt
                a.accel = (v_new - a.v) / dt
                a.v = v_new
                a.update_pose()
            elif a.kind == "ped":
                if self.t >= a.t_start and a.s < a.path.length:
                    a.v = a.v0
                    a.s = min(a.path.length, a.s + a.v * dt)
                else:
                    a.v = 0.0
                a.update_pose()
        self.t += dt
        self._track_ego_steer(before)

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
            "vxy": np.array([(a.v * math.cos(a.yaw), a.v * math.sin(a.yaw)) for a in sel],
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


def build_world(seed: int, force_turn: str | None = None, hazards: bool = True) -> tuple[World, SceneSpec]:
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
    world = World(net, b.agents, t=-BURN_IN, a_lat=float(rng.uniform(1.6, 2.4)))
    spec = SceneSpec(seed=int(seed), layout=layout, ego_turn=turn, n_main=n_main, n_cross=n_cross,
                     ego_speed=ego_speed, density=density)
    return world, spec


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


def simulate_scene(seed: int, force_turn: str | None = None, hazards: bool = True) -> Scene:
    """Generate and simulate one scene (deterministic for ``seed``); ``hazards=False``: the
    traffic without the hazard manoeuvres (closed-loop base scenes)."""
    world, spec = build_world(seed, force_turn, hazards=hazards)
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
    ego_prev = np.array(world.ego_prev_row, np.float64)
    for step in range(RECORD_STEPS + 1):
        if step:
            world.step(SIM_DT)
        ego_rec[step] = (ego.x, ego.y, ego.yaw, ego.v, ego.accel)
        steer_rec[step] = world.ego_steer
        inter[step] = ego.interaction_decel
        lead[step] = getattr(ego, "_lead", -1)
        kap[step] = float(ego.path.curv(ego.s))
        if step % SAMPLE_EVERY == 0:
            k = step // SAMPLE_EVERY
            for i, a in enumerate(world.agents):
                cx, cy = a.center
                tracks[k, i] = (cx, cy, a.yaw, a.v, 1.0 if a.alive else 0.0)
            if world.net.junction is not None:
                signal[k] = [world.net.junction.arm_green(arm, world.t) for arm in range(4)]
    # did the ego pass the junction's turn within the scene window?
    turned = False
    if spec.ego_turn in ("left", "right"):
        # heading change over the scene (and the 3 s of future the last sample plans for)
        yaw = np.unwrap(ego_rec[: (SCENE_SAMPLES - 1 + EGO_FUTURE) * SAMPLE_EVERY + 1, 2])
        turned = bool(abs(yaw[-1] - yaw[0]) > math.radians(60))
    spec.extras["turned_in_scene"] = turned
    app_rng = np.random.default_rng(np.random.SeedSequence([int(seed), 2]))
    return Scene(seed=int(seed), spec=spec, net=world.net, agents=world.agents, ego=ego_rec,
                 tracks=tracks, ego_interaction=inter, signal=signal, ego_lead=lead, ego_kappa=kap,
                 timestamp0=1_600_000_000_000_000 + int(seed) * 100_000_000,
                 appearance=appearance_params(app_rng), ego_steer=steer_rec, ego_prev=ego_prev)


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


def load_split_scene(split: str, index: int) -> Scene:
    """Scene ``index`` of a split. The turning split holds whole scenes whose route turns
    left or right at a junction within the scene: candidate seeds are tried in order until
    one does (deterministic)."""
    if split != "turning":
        return simulate_scene(scene_seed(split, index))
    for attempt in range(20):
        seed = scene_seed(split, 0) + index * 100 + attempt
        turn = "left" if (index + attempt) % 2 == 0 else "right"
        scene = simulate_scene(seed, force_turn=turn)
        if scene.ego_turns:
            return scene
    return scene
