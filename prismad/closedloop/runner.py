"""The closed loop: scenario episodes, the planner-server policy, scoring and aggregation.

Protocol (NeuroNCAP's, in the synthetic world; docs/ARCHITECTURE.md §3):

- steps of 0.5 s; the first :data:`PRIMING_STEPS` replay the logged ego (the planner still
  sees those frames, so its temporal state is primed, but its answers are not used);
- then, every step: render the six cameras at the ego's pose, send them with calibration,
  ego2world, CAN bus, timestamp and the route command through ``/infer``, and track the
  answered trajectory at 10 Hz (:mod:`prismad.closedloop.controller`);
- collision checks at 10 sub-steps per step (every 0.05 s): NeuroNCAP's ego box 4.018 x
  1.85 m centred 0.5 m ahead of the rear axle against every *vehicle* (nuScenes' vehicle.*
  classes: car, truck, bus, construction vehicle, trailer, motorcycle, bicycle); the episode
  ends at the first collision or after the scenario length (8 s);
- score 5 without collision, else ``4 * max(0, 1 - v_i / v_r)`` with v_i the relative speed at
  first impact and v_r that of the no-reaction run of the same jittered scenario;
- averages over runs, then scenes, then categories (:func:`prismad.metrics.aggregate_neuroncap`).

The command follows docs/ARCHITECTURE.md §2 on the logged future: the point of the route as far ahead of
the ego's current position as the logged ego drove in the next 3 s, taken in the current
ego frame (lateral >= 2 m: left, <= -2 m: right, else straight).
"""

from __future__ import annotations

import math
import time
from functools import lru_cache

import numpy as np

import prismad.data.sim as _sim_module
from prismad.data.world import load_split_scene

from prismad.closedloop.controller import KinematicBicycle, TrajectoryTracker, VehicleState
from prismad.closedloop.scenarios import (MEET_TIME_S, PRIMING_STEPS, SPLIT, STEP_S, SUBSTEPS,
                                          BaseScene, Scenario, base_scenes, draw_scenario, nominal)
from prismad.config import CAMERA_NAMES
from prismad.data.sim import NEURONCAP_EGO, ClosedLoopSim
from prismad.data.world import EGO_CENTER_OFFSET
from prismad.metrics import aggregate_neuroncap, neuroncap_score

VEHICLE_CLASSES = frozenset({"car", "truck", "bus", "construction_vehicle", "trailer",
                             "motorcycle", "bicycle"})
SUB_DT = STEP_S / SUBSTEPS
CONTROL_EVERY = 2  # the controller runs at 10 Hz: every other 0.05 s sub-step
TIMESTAMP0_US = 1_700_000_000_000_000
MAX_REDRAWS = 30


@lru_cache(maxsize=64)
def _scene_record(split: str, index: int, hazards: bool = True):
    """The recorded scene (its 26 s simulation is most of a reset's cost): shared by the
    runs of a base scene; the simulator only reads it (and asks for it without hazards)."""
    return load_split_scene(split, index, hazards=hazards)


def _reset_sim(sim: ClosedLoopSim, split: str, scene: int, start_sample: int) -> None:
    original = _sim_module.load_split_scene
    _sim_module.load_split_scene = _scene_record  # the same scene, without re-simulating it
    try:
        sim.reset(split, scene, start_sample)
    finally:
        _sim_module.load_split_scene = original


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class Episode:
    """One scenario in the simulator: the ego state, the logged reference, collisions."""

    def __init__(self, scenario: Scenario, render_hw: tuple[int, int] | None = None):
        self.scenario = scenario
        self.render_hw = render_hw
        h, w = render_hw if render_hw is not None else (16, 32)  # no images needed: tiny renderer
        self.sim = ClosedLoopSim(h, w)

    # -- set-up ------------------------------------------------------------------------
    def reset(self) -> "Episode":
        sc, sim = self.scenario, self.sim
        _reset_sim(sim, sc.split, sc.scene, sc.start_sample)
        log = sim.logged_ego()
        self.log_dt = float(log["dt"])
        self.log_xyyaw = np.asarray(log["xy_yaw"], np.float64).copy()
        self.log_xyyaw[:, 2] = np.unwrap(self.log_xyyaw[:, 2])
        self.log_v = np.asarray(log["speed"], np.float64)
        self.log_s = np.concatenate([[0.0], np.cumsum(0.5 * (self.log_v[1:] + self.log_v[:-1]) * self.log_dt)])
        self.log_t = np.arange(len(self.log_v)) * self.log_dt
        e = sim.world.ego
        # A moving target is timed to reach the meeting point when the *logged* ego does
        # (the simulator times it by the ego's speed at insertion: lend it the mean speed).
        v_now = e.v
        if sc.category != "stationary" and self.log_s[-1] > sc.distance:
            e.v = sc.distance / max(float(np.interp(sc.distance, self.log_s, self.log_t)), 0.1)
        try:
            self.target_id = sim.insert_target(sc.category, distance=sc.distance, lateral=sc.lateral,
                                               longitudinal=sc.longitudinal, yaw=sc.yaw, speed=sc.speed,
                                               seed=sc.target_seed)
        finally:
            e.v = v_now
        self.state = VehicleState(e.x, e.y, e.yaw, e.v)
        self.t = 0.0
        self.prev = [(0.0, self.state.copy())]  # (time, state) history for rates
        self.collision: dict | None = None
        self.substeps = 0
        return self

    # -- the logged ego ----------------------------------------------------------------
    def logged_state(self, t: float) -> VehicleState:
        tt = self.log_t
        x = float(np.interp(t, tt, self.log_xyyaw[:, 0]))
        y = float(np.interp(t, tt, self.log_xyyaw[:, 1]))
        yaw = float(np.interp(t, tt, self.log_xyyaw[:, 2]))
        v = float(np.interp(t, tt, self.log_v))
        a = float(np.interp(t, tt[1:], np.diff(self.log_v) / self.log_dt)) if len(tt) > 1 else 0.0
        return VehicleState(x, y, yaw, v, a, 0.0)

    def logged_speed(self, t: float) -> float:
        return float(np.interp(t, self.log_t, self.log_v))

    def logged_advance(self, t: float, horizon: float = 3.0) -> float:
        return float(np.interp(t + horizon, self.log_t, self.log_s) - np.interp(t, self.log_t, self.log_s))

    def command(self) -> int:
        """docs/ARCHITECTURE.md §2 on the logged future, from the ego's current position on its route."""
        return int(self.sim.route_command(horizon_m=max(0.0, self.logged_advance(self.t))))

    # -- ego state ---------------------------------------------------------------------
    @property
    def pose(self) -> tuple[float, float, float]:
        return self.state.x, self.state.y, self.state.yaw

    def rates(self) -> tuple[float, float]:
        """(longitudinal acceleration, yaw rate) over the last 0.1 s."""
        t_now, s_now = self.t, self.state
        t_old, s_old = self.prev[0]
        for t_i, s_i in self.prev:
            if t_now - t_i >= 0.1 - 1e-6:
                t_old, s_old = t_i, s_i
        dt = t_now - t_old
        if dt <= 0:
            return 0.0, 0.0
        return (s_now.v - s_old.v) / dt, _wrap(s_now.yaw - s_old.yaw) / dt

    def canbus(self) -> list[float]:
        from prismad.closedloop.client import canbus_vector

        acc, yaw_rate = self.rates()
        return canbus_vector(self.state.x, self.state.y, self.state.yaw, self.state.v, acc, yaw_rate)

    # -- stepping ----------------------------------------------------------------------
    def advance(self, new: VehicleState, dt: float = SUB_DT) -> dict | None:
        """Move the world by ``dt`` and the ego to ``new``; returns the first collision."""
        sim = self.sim
        sim.step(dt)
        sim.set_ego_pose(new.x, new.y, new.yaw, new.v)
        self.state = new
        self.t += dt
        self.substeps += 1
        self.prev.append((self.t, new.copy()))
        self.prev = self.prev[-4:]
        if self.collision is None:
            hits = [i for i in sim.collisions(*NEURONCAP_EGO)
                    if sim.world.agents[i].cls in VEHICLE_CLASSES]
            if hits:
                # the actor the ego overlaps most deeply first: nearest centre
                ex = new.x + EGO_CENTER_OFFSET * math.cos(new.yaw)
                ey = new.y + EGO_CENTER_OFFSET * math.sin(new.yaw)
                hits.sort(key=lambda i: math.hypot(sim.world.agents[i].center[0] - ex,
                                                   sim.world.agents[i].center[1] - ey))
                i = hits[0]
                self.collision = {"id": int(i), "time": round(self.t, 3),
                                  "speed": float(sim.relative_speed(i)),
                                  "target": bool(i == self.target_id),
                                  "class": sim.world.agents[i].cls, "ego_speed": float(new.v)}
        return self.collision

    def snapshot(self) -> dict:
        """What a BEV picture needs: ego pose, every actor's box, the target id."""
        agents = [a for a in self.sim.world.agents if a.alive and not a.is_ego]
        return {
            "t": round(self.t, 3), "ego": [self.state.x, self.state.y, self.state.yaw, self.state.v],
            "boxes": [[a.center[0], a.center[1], a.length, a.width, a.yaw, int(a.id == self.target_id),
                       int(a.cls in VEHICLE_CLASSES)] for a in agents],
        }

    def result(self) -> dict:
        c = self.collision
        return {
            "collided": c is not None,
            "impact_speed": None if c is None else c["speed"],
            "impact_time": None if c is None else c["time"],
            "collided_with_target": bool(c is not None and c["target"]),
            "collided_class": None if c is None else c["class"],
            "ego_speed_at_impact": None if c is None else c["ego_speed"],
            "end_time": round(self.t, 3),
            "final_speed": float(self.state.v),
        }


# ------------------------------------------------------------------------------------------
# policies


class Policy:
    """A closed-loop driver. ``replay``: follows the log throughout (no reaction)."""

    name = "policy"
    replay = False
    needs_images = False

    def begin(self, ep: Episode) -> None:  # noqa: D401 - hook
        pass

    def on_step(self, ep: Episode, k: int) -> None:
        """Called at the start of every 0.5 s step ``k`` (priming steps included)."""

    def drive(self, ep: Episode, substep: int) -> VehicleState:
        raise NotImplementedError

    def end(self, ep: Episode) -> None:
        pass


class NoReaction(Policy):
    """The ego keeps its logged path and speed profile, whatever happens (the reference run)."""

    name = "no_reaction"
    replay = True


class ServerPolicy(Policy):
    """A planner behind NeuroNCAP's HTTP API: render -> /infer -> track the trajectory."""

    needs_images = True

    def __init__(self, client, name: str = "planner", tracker: TrajectoryTracker | None = None,
                 bicycle: KinematicBicycle | None = None, record: bool = False):
        self.client, self.name = client, name
        self.tracker = tracker or TrajectoryTracker()
        self.bicycle = bicycle or KinematicBicycle()
        self.record = record
        self.frames: list[dict] = []
        self.infer_seconds = 0.0
        self.infer_calls = 0

    def begin(self, ep: Episode) -> None:
        self.client.reset()
        self.tracker.ref = None
        self.frames = []
        if self.record:  # the map once, for the BEV pictures
            self.map_lines = {k: [np.asarray(x).tolist() for x in v]
                              for k, v in ep.sim.world.net.map_lines.items()}
        k, t = ep.sim.k, ep.sim.cam2ego
        self.camera2image = {n: k[i] for i, n in enumerate(CAMERA_NAMES)}
        self.camera2ego = {n: t[i] for i, n in enumerate(CAMERA_NAMES)}

    def on_step(self, ep: Episode, k: int) -> None:
        from prismad.closedloop.client import infer_payload

        images, _ = ep.sim.render()
        command = ep.command()
        payload = infer_payload({n: images[i] for i, n in enumerate(CAMERA_NAMES)},
                                ep.sim.ego2world(), ep.canbus(),
                                TIMESTAMP0_US + int(round(ep.t * 1e6)), command,
                                self.camera2image, self.camera2ego)
        t0 = time.perf_counter()
        traj, aux = self.client.infer(payload)
        self.infer_seconds += time.perf_counter() - t0
        self.infer_calls += 1
        active = k >= PRIMING_STEPS
        if active:
            self.tracker.set_plan(traj, ep.pose, ep.t)
        if self.record:
            snap = ep.snapshot()
            snap.update(step=k, command=command, plan=np.asarray(traj).tolist(), active=active,
                        front=render_front(ep, FIGURE_HW), aux=aux)
            self.frames.append(snap)

    def drive(self, ep: Episode, substep: int) -> VehicleState:
        if substep % CONTROL_EVERY == 0 or not hasattr(self, "_u"):
            self._u = self.tracker.control(ep.state, ep.t)
        return self.bicycle.step(ep.state, *self._u, SUB_DT)


FIGURE_HW = (270, 480)  # the front camera of recorded runs, for pictures only


def render_front(ep: Episode, hw: tuple[int, int]) -> np.ndarray:
    """CAM_FRONT at ``hw`` from the ego's current pose (same world as the sent frames)."""
    from prismad.camera import default_rig, native_hw
    from prismad.preprocess import adjust_intrinsics
    from prismad.data.render import Renderer

    sim = ep.sim
    key = (id(sim.renderer), hw)
    if getattr(ep, "_front_key", None) != key:
        ks, ts = default_rig()
        k = adjust_intrinsics(ks[0], native_hw(), hw)
        ep._front = Renderer(sim.renderer.static, k[None], ts[:1], hw[0], hw[1])
        ep._front_key = key
    w = sim.world
    agents = [a for a in w.agents if a.alive and not a.is_ego]
    boxes = {"xy": np.array([a.center for a in agents], float).reshape(-1, 2),
             "lwh": np.array([(a.length, a.width, a.height) for a in agents], float).reshape(-1, 3),
             "yaw": np.array([a.yaw for a in agents], float), "color": [a.color for a in agents]}
    j = w.net.junction
    signal = None if j is None else (lambda arm, turn: j.movement_green(arm, turn, w.t))
    return ep._front.render(sim.ego2world(), boxes, signal, frame_seed=sim.seed * 1000 + sim.frame)[0]


def run_episode(ep: Episode, policy: Policy) -> dict:
    """Run one episode to its first collision or its end; the result of :meth:`Episode.result`."""
    ep.reset()
    policy.begin(ep)
    n_steps = int(round(ep.scenario.duration / STEP_S))
    for k in range(n_steps):
        policy.on_step(ep, k)
        for j in range(SUBSTEPS):
            if k < PRIMING_STEPS or policy.replay:
                new = ep.logged_state(ep.t + SUB_DT)
            else:
                new = policy.drive(ep, j)
            if ep.advance(new):
                break
        if ep.collision is not None:
            break
    policy.end(ep)
    return ep.result()


# ------------------------------------------------------------------------------------------
# the benchmark: seeded runs, reference speeds, scores


def prepare_runs(categories, runs: int, seed: int, per_category: int | None = None,
                 progress=None) -> list[dict]:
    """The seeded jittered scenarios with their no-reaction reference (re-drawn until the
    no-reaction run hits the target first). One entry per run: ``scenario`` and ``reference``."""
    out = []
    for base in base_scenes(categories, per_category):
        for r in range(runs):
            for attempt in range(MAX_REDRAWS):
                sc = draw_scenario(base, seed, r, attempt)
                ref = run_episode(Episode(sc), NoReaction())
                if ref["collided"] and ref["collided_with_target"] and ref["impact_speed"] > 0.5:
                    break
            else:
                raise RuntimeError(f"{base.category}/{base.name}: no jitter out of {MAX_REDRAWS} "
                                   "makes the no-reaction run hit the target")
            out.append({"scenario": sc.to_dict(), "reference": ref, "redraws": attempt})
            if progress:
                progress(f"{sc.category}/{sc.scene_name} run {r}: v_r {ref['impact_speed']:.2f} m/s "
                         f"at {ref['impact_time']:.2f} s ({attempt} re-draws)")
    return out


def score_run(result: dict, reference: dict) -> float:
    return neuroncap_score(result["collided"], result["impact_speed"], reference["impact_speed"])


def evaluate_policy(prepared: list[dict], make_policy, render_hw=None, progress=None,
                    record_first: str | None = None) -> dict:
    """Run ``make_policy()`` on every prepared scenario; runs with scores and the aggregate.

    ``record_first``: a category whose first run records its frames (for pictures).
    """
    rows, recorded = [], None
    t0 = time.perf_counter()
    for item in prepared:
        sc = Scenario.from_dict(item["scenario"])
        policy = make_policy()
        if record_first and recorded is None and sc.category == record_first and hasattr(policy, "record"):
            policy.record = True
        ep = Episode(sc, render_hw if policy.needs_images else None)
        res = run_episode(ep, policy)
        res["score"] = score_run(res, item["reference"])
        res.update(category=sc.category, scene=sc.scene_name, run=sc.run,
                   reference_impact_speed=item["reference"]["impact_speed"])
        rows.append(res)
        if getattr(policy, "record", False) and recorded is None:
            recorded = {"scenario": item["scenario"], "result": res, "frames": policy.frames,
                        "policy": policy.name, "map_lines": getattr(policy, "map_lines", {})}
        if progress:
            progress(f"{policy.name}: {sc.category}/{sc.scene_name} run {sc.run}: score {res['score']:.2f}"
                     + (f" (hit {res['collided_class']} at {res['impact_speed']:.2f} m/s, "
                        f"t={res['impact_time']:.2f} s)" if res["collided"] else ""))
    agg = aggregate_neuroncap(rows)
    agg["seconds"] = round(time.perf_counter() - t0, 1)
    return {"aggregate": agg, "runs": rows, "recorded": recorded}


# ------------------------------------------------------------------------------------------
# screening (how scenarios.BASE_SCENES was made; it runs the no-reaction policy, hence here)


def _meeting_distance(speed: float) -> float:
    return float(np.clip(MEET_TIME_S * speed, 25.0, 55.0))


def _junction_distance(sim) -> float | None:
    """Arc length from the ego to the route's point nearest the junction centre, for a route
    that crosses the junction straight (None otherwise)."""
    j = sim.world.net.junction
    if j is None or sim.spec.ego_turn != "straight":
        return None
    s_c, lat = sim.route.project(j.center)
    if abs(lat) > 12.0:  # the route's lane may be a few lanes off the centre, not outside
        return None
    return s_c - sim.world.ego.s


def screen_base_scenes(category: str, n: int, first: int = 0, max_scenes: int = 400,
                       start_sample: int = 2, exclude=(), verbose: bool = False) -> list[BaseScene]:
    """The first ``n`` scenes of the split (from index ``first``, skipping ``exclude``) that
    pass the rule of :mod:`prismad.closedloop.scenarios` (its docstring) for ``category``."""
    found = []
    sim = ClosedLoopSim(16, 32)
    for idx in range(first, first + max_scenes):
        sim.reset(SPLIT, idx, start_sample)
        v0 = float(sim.world.ego.v)
        if v0 < 6.0:
            continue
        if idx in exclude:
            continue
        if category == "side":
            d = _junction_distance(sim)
            if d is None or not 15.0 <= d <= 60.0:
                continue
        else:
            d = _meeting_distance(v0)
        base = BaseScene(category, idx, start_sample, round(float(d), 1))
        res = run_episode(Episode(nominal(base)), NoReaction())
        ok = (res["collided"] and res["collided_with_target"] and res["ego_speed_at_impact"] >= 4.0
              and 2.5 <= res["impact_time"] <= 6.0)
        if verbose:
            print(category, idx, f"v0={v0:.1f} d={d:.1f}", ok, {k: res[k] for k in (
                "collided", "collided_with_target", "impact_speed", "ego_speed_at_impact",
                "impact_time")})
        if ok:
            found.append(base)
            if len(found) == n:
                break
    return found


__all__ = ["Episode", "Policy", "NoReaction", "ServerPolicy", "run_episode", "prepare_runs",
           "evaluate_policy", "score_run", "screen_base_scenes", "VEHICLE_CLASSES"]
