"""Stepping API of the synthetic world for closed loop (NeuroNCAP-style scenarios).

    sim = ClosedLoopSim(height=96, width=256)
    obs = sim.reset(split="val", scene=0, start_sample=4)   # world warmed up, ego external
    tid = sim.insert_target("frontal", distance=35.0, lateral=0.3, yaw=0.05)
    for _ in range(...):
        images, ego2img = sim.render()
        ... plan, move the ego: sim.set_ego_pose(x, y, yaw, speed)
        sim.step(0.5)
        hits = sim.collisions()

The agents keep their IDM behaviour (they react to the ego wherever it is put); the
inserted target actor is not reactive: it keeps its course and speed, as NeuroNCAP's do.
``logged_ego`` gives the route and speed profile the ego had in the recorded scene, which is
what the no-reaction reference run follows.
"""

from __future__ import annotations

import math

import numpy as np

from prismad.data.groundtruth import command_from_future
from prismad.data.render import Renderer, StaticWorld
from prismad.data.roads import Path
from prismad.data.world import (BURN_IN, EGO_CENTER_OFFSET, SAMPLE_EVERY, SIM_DT, Agent,
                                _color, _size, appearance_params, build_world, load_split_scene,
                                scene_seed)
from prismad.geometry import box_corners_2d, boxes_intersect, se2_matrix

NEURONCAP_EGO = (4.018, 1.85)
TARGET_KINDS = ("stationary", "frontal", "side")


class ClosedLoopSim:
    """One scenario at a time: reset, move the ego, step, render, query collisions."""

    def __init__(self, height: int, width: int, intrinsics=None, cam2ego=None, src_hw=None):
        from prismad.camera import default_rig, native_hw
        from prismad.preprocess import adjust_intrinsics, ego2img_matrix

        if intrinsics is None or cam2ego is None:
            intrinsics, cam2ego = default_rig()
            src_hw = native_hw()
        src_hw = src_hw or native_hw()
        self.height, self.width = int(height), int(width)
        self.k = np.stack([adjust_intrinsics(k, src_hw, (height, width)) for k in intrinsics])
        self.cam2ego = np.asarray(cam2ego, float)
        self.ego2img = ego2img_matrix(self.k, self.cam2ego).astype(np.float32)
        self.world = None

    # -- scenario ---------------------------------------------------------------------
    def reset(self, split: str = "val", scene: int = 0, start_sample: int = 0,
              seed: int | None = None) -> dict:
        """Load a scene (by split/index, or an explicit world ``seed``), run its burn-in and
        ``start_sample`` samples with the ego on autopilot, then hand the ego over."""
        if seed is None:
            rec = load_split_scene(split, scene, hazards=False)  # closed loop: the base traffic
            seed = rec.seed
            force = rec.spec.ego_turn if split == "turning" else None
        else:
            rec, force = None, None
        world, spec = build_world(seed, force, hazards=False)
        for _ in range(int(round(BURN_IN / SIM_DT)) + start_sample * SAMPLE_EVERY):
            world.step(SIM_DT)
        self.world, self.spec, self.seed = world, spec, int(seed)
        self.record = rec
        self.start_sample = int(start_sample)
        ego = world.ego
        ego.external = True
        self.route = ego.path
        self._logged_s0 = ego.s
        self._prev = (ego.x, ego.y, ego.yaw, ego.v)
        self.ego_speed = ego.v
        app = appearance_params(np.random.default_rng(np.random.SeedSequence([int(seed), 2])))
        static = StaticWorld(world.net, app, np.random.default_rng(np.random.SeedSequence([int(seed), 3])))
        self.renderer = Renderer(static, self.k, self.cam2ego, self.height, self.width)
        self.frame = 0
        return self.observation()

    @property
    def time(self) -> float:
        return self.world.t

    def ego_pose(self) -> tuple[float, float, float]:
        e = self.world.ego
        return e.x, e.y, e.yaw

    def ego2world(self) -> np.ndarray:
        return se2_matrix(*self.ego_pose())

    def set_ego_pose(self, x: float, y: float, yaw: float, speed: float | None = None) -> None:
        """Put the ego's rear axle at (x, y) with heading ``yaw`` (world frame)."""
        e = self.world.ego
        self._prev = (e.x, e.y, e.yaw, e.v)
        e.x, e.y, e.yaw = float(x), float(y), float(yaw)
        if speed is not None:
            e.v = float(speed)
        s, _ = self.route.project((e.x, e.y))
        e.s = s  # keeps the ego's route position for the agents' junction logic

    def step(self, dt: float = 0.5) -> None:
        """Advance every other actor by ``dt`` seconds (in 0.1 s substeps)."""
        n = max(1, int(round(dt / SIM_DT)))
        for _ in range(n):
            self.world.step(dt / n)
        self.frame += 1

    # -- sensing ----------------------------------------------------------------------
    def render(self) -> tuple[np.ndarray, np.ndarray]:
        """Six views [6, H, W, 3] uint8 from the ego's current pose, and ego2img [6, 4, 4]."""
        w = self.world
        agents = [a for a in w.agents if a.alive and not a.is_ego]
        boxes = {
            "xy": np.array([a.center for a in agents], float).reshape(-1, 2),
            "lwh": np.array([(a.length, a.width, a.height) for a in agents], float).reshape(-1, 3),
            "yaw": np.array([a.yaw for a in agents], float),
            "color": [a.color for a in agents],
        }
        j = w.net.junction
        t = w.t
        signal = None if j is None else (lambda arm, turn: j.movement_green(arm, turn, t))
        imgs = self.renderer.render(self.ego2world(), boxes, signal, frame_seed=self.seed * 1000 + self.frame)
        return imgs, self.ego2img

    def observation(self) -> dict:
        """ego2world, a 10-d ego status from the last pose change, and the route command."""
        e = self.world.ego
        px, py, pyaw, pv = self._prev
        dyaw = (e.yaw - pyaw + math.pi) % (2 * math.pi) - math.pi
        status = np.zeros(10, np.float32)
        status[6] = e.v
        status[5] = dyaw / 0.5
        status[0] = (e.v - pv) / 0.5
        status[1] = e.v * status[5]
        return {"ego2world": self.ego2world().astype(np.float32), "ego_status": status,
                "command": np.int64(self.route_command())}

    def route_command(self, horizon_m: float | None = None) -> int:
        """Command of docs/ARCHITECTURE.md §2 from the route 3 s ahead at the current speed (>= 10 m)."""
        e = self.world.ego
        ahead = horizon_m if horizon_m is not None else max(10.0, 3.0 * e.v)
        x, y, _ = self.route.pose(e.s + ahead)
        c, s = math.cos(e.yaw), math.sin(e.yaw)
        dx, dy = float(x) - e.x, float(y) - e.y
        return command_from_future(np.array([[c * dx + s * dy, -s * dx + c * dy]]))

    def logged_ego(self) -> dict:
        """The recorded scene's ego from the hand-over on: route and speeds at 10 Hz
        (the no-reaction reference follows this path with this speed profile)."""
        rec = self.record if self.record is not None else None
        if rec is None:
            from prismad.data.world import simulate_scene

            rec = simulate_scene(self.seed, hazards=False)
        i0 = self.start_sample * SAMPLE_EVERY
        return {"route": self.route, "xy_yaw": rec.ego[i0:, :3].copy(), "speed": rec.ego[i0:, 3].copy(),
                "dt": SIM_DT}

    # -- collisions -------------------------------------------------------------------
    def collisions(self, length: float = NEURONCAP_EGO[0], width: float = NEURONCAP_EGO[1]) -> list[int]:
        """Ids of actors whose box overlaps the ego box (centred 0.5 m ahead of the axle)."""
        x, y, yaw = self.ego_pose()
        cx, cy = x + EGO_CENTER_OFFSET * math.cos(yaw), y + EGO_CENTER_OFFSET * math.sin(yaw)
        ego = box_corners_2d(cx, cy, length, width, yaw)
        others = [a for a in self.world.agents if a.alive and not a.is_ego]
        if not others:
            return []
        c = np.array([a.center for a in others])
        corners = box_corners_2d(c[:, 0], c[:, 1], [a.length for a in others],
                                 [a.width for a in others], [a.yaw for a in others])
        hit = boxes_intersect(ego[None], corners)
        return [others[i].id for i in np.flatnonzero(hit)]

    def relative_speed(self, agent_id: int) -> float:
        """|v_ego - v_agent| (vectors), m/s: the impact speed of a collision with it."""
        e = self.world.ego
        a = self.world.agents[agent_id]
        ve = np.array([math.cos(e.yaw), math.sin(e.yaw)]) * e.v
        va = np.array([math.cos(a.yaw), math.sin(a.yaw)]) * a.v
        return float(np.linalg.norm(ve - va))

    # -- target actors ----------------------------------------------------------------
    def insert_target(self, kind: str, distance: float = 30.0, lateral: float = 0.0,
                      longitudinal: float = 0.0, yaw: float = 0.0, speed: float | None = None,
                      cls: str = "car", clear_radius: float = 8.0, seed: int = 0) -> int:
        """Insert a non-reactive actor on a collision course with the ego's route.

        ``stationary``: standing in the ego lane ``distance`` m ahead along the route.
        ``frontal``: driving towards the ego in its lane, meeting it ``distance`` m ahead.
        ``side``: crossing the route from the right at ``distance`` m ahead (timed to meet
        the ego at its current speed). ``lateral`` / ``longitudinal`` / ``yaw`` jitter the
        meeting point (metres, radians). Actors within ``clear_radius`` of the target's
        course are removed so the scenario is about the target. Returns the target's id.
        """
        if kind not in TARGET_KINDS:
            raise ValueError(f"unknown target kind {kind!r}: use one of {TARGET_KINDS}")
        w = self.world
        e = w.ego
        rng = np.random.default_rng(seed)
        s_meet = e.s + distance + longitudinal
        mx, my, mh = (float(v) for v in self.route.pose(s_meet))
        nrm = np.array([-math.sin(mh), math.cos(mh)])
        meet = np.array([mx, my]) + lateral * nrm
        l, wd, h = _size(rng, cls)
        ego_v = max(e.v, 1.0)
        t_meet = distance / ego_v
        if kind == "stationary":
            path = None
            v = 0.0
            pose = (meet[0], meet[1], mh + yaw)
        else:
            v = float(speed if speed is not None else (8.0 if kind == "frontal" else 7.0))
            if kind == "frontal":
                head = mh + math.pi + yaw
            else:  # from the right side, crossing right to left
                head = mh + math.pi / 2 + yaw
            d = np.array([math.cos(head), math.sin(head)])
            start = meet - d * v * t_meet
            path = Path(np.stack([start + d * u for u in np.linspace(0.0, v * t_meet + 80.0, 200)]))
            pose = (start[0], start[1], head)
        target = Agent(id=len(w.agents), cls=cls, kind="vehicle" if path is not None else "static",
                       length=l, width=wd, height=h, path=path, s=0.0, v=v, v0=v, reactive=False,
                       x=pose[0], y=pose[1], yaw=pose[2], color=_color(rng, cls))
        # clear other actors from the target's course (and from the meeting area)
        course = path.xy if path is not None else meet[None]
        for a in w.agents:
            if a.is_ego or not a.alive:
                continue
            d = np.min(np.linalg.norm(course - np.array(a.center), axis=1))
            if d < clear_radius or np.linalg.norm(np.array(a.center) - meet) < 2 * clear_radius:
                a.alive = False
        w.agents.append(target)
        target.update_pose()
        return target.id


__all__ = ["ClosedLoopSim", "TARGET_KINDS", "NEURONCAP_EGO", "scene_seed"]
