"""Per-frame ground truth of a simulated scene, in the ego frame of that frame (docs/ARCHITECTURE.md §2).

Ego frame: origin at the rear axle on the ground, x forward, y left, z up. Boxes use their
geometric centre (z = h / 2); velocities are the agents' own (world) velocities expressed
in the ego frame, as nuScenes annotates them. Map polylines are clipped to SparseDrive's
perception range (|x| <= 30 m, |y| <= 15 m) and resampled to 20 points each.
"""

from __future__ import annotations

import math

import numpy as np

from prismad.config import DET_CLASSES, MAP_CLASSES
from prismad.camera import default_rig
from prismad.data.world import (EGO_FUTURE, FUTURE_SAMPLES, RECORD_STEPS, SAMPLE_EVERY, SIM_DT,
                                CLASS_INDEX, Scene)
from prismad.geometry import se2_matrix

DET_RANGE = 55.0  # boxes kept within |x|, |y| <= 55 m (SparseDrive evaluates within 50 m)
MAP_RANGE_X = 30.0
MAP_RANGE_Y = 15.0
MAP_POINTS = 20
COMMAND_THRESHOLD = 2.0  # metres of lateral offset at 3 s (docs/ARCHITECTURE.md §2)


def command_from_future(ego_future_xy: np.ndarray, mask: np.ndarray | None = None) -> int:
    """docs/ARCHITECTURE.md §2: lateral offset of the GT future at 3 s >= 2 m -> LEFT (1), <= -2 m ->
    RIGHT (0), else STRAIGHT (2). Uses the last valid waypoint when the future is short."""
    fut = np.asarray(ego_future_xy, float)
    if mask is not None:
        valid = np.flatnonzero(np.asarray(mask) > 0)
        if len(valid) == 0:
            return 2
        y = fut[valid[-1], 1]
    else:
        y = fut[-1, 1]
    if y >= COMMAND_THRESHOLD:
        return 1
    if y <= -COMMAND_THRESHOLD:
        return 0
    return 2


def to_ego(xy: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    """World (…, 2) points into the ego frame of ``pose`` (x, y, yaw)."""
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    d = np.asarray(xy, float) - np.array([x, y])
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def clip_polyline(poly: np.ndarray, xmax: float, ymax: float) -> list[np.ndarray]:
    """Pieces of a polyline inside the box |x| <= xmax, |y| <= ymax (Liang-Barsky per
    segment, consecutive clipped segments stitched back together)."""
    poly = np.asarray(poly, float)
    if len(poly) < 2:
        return []
    a, b = poly[:-1], poly[1:]
    d = b - a
    t0 = np.zeros(len(a))
    t1 = np.ones(len(a))
    ok = np.ones(len(a), bool)
    for p, q in ((-d[:, 0], a[:, 0] + xmax), (d[:, 0], xmax - a[:, 0]),
                 (-d[:, 1], a[:, 1] + ymax), (d[:, 1], ymax - a[:, 1])):
        par = np.abs(p) < 1e-12
        ok &= ~(par & (q < 0))
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(par, 0.0, q / np.where(par, 1.0, p))
        t0 = np.where(~par & (p < 0), np.maximum(t0, r), t0)
        t1 = np.where(~par & (p > 0), np.minimum(t1, r), t1)
    ok &= t0 <= t1
    pieces, cur, prev = [], None, -2
    for i in np.flatnonzero(ok):
        p0 = a[i] + t0[i] * d[i]
        p1 = a[i] + t1[i] * d[i]
        if cur is None or i != prev + 1 or t0[i] > 1e-9:  # a new piece starts here
            if cur is not None:
                pieces.append(np.array(cur))
            cur = [p0]
        cur.append(p1)
        prev = i
        if t1[i] < 1 - 1e-9:  # the segment leaves the box
            pieces.append(np.array(cur))
            cur = None
    if cur is not None:
        pieces.append(np.array(cur))
    return [p for p in pieces if len(p) >= 2]


def resample(poly: np.ndarray, n: int = MAP_POINTS) -> np.ndarray:
    """``n`` points equally spaced by arc length along a polyline."""
    poly = np.asarray(poly, float)
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, poly[:, 0]), np.interp(t, s, poly[:, 1])], -1)


def _map_index(scene: Scene):
    """(class index, polyline, bbox min, bbox max) per map element, cached on the scene."""
    idx = getattr(scene, "_map_index", None)
    if idx is None:
        idx = [(ci, np.asarray(p, float), np.min(p, 0), np.max(p, 0))
               for ci, name in enumerate(MAP_CLASSES) for p in scene.net.map_lines.get(name, [])]
        scene._map_index = idx
    return idx


def map_polylines(scene: Scene, pose, min_length: float = 1.0):
    """Clipped, resampled map polylines (M, 20, 2) and labels (M,) in the ego frame."""
    lines, labels = [], []
    centre = np.array(pose[:2])
    reach = math.hypot(MAP_RANGE_X, MAP_RANGE_Y) + 1.0
    for ci, poly, lo, hi in _map_index(scene):
        if (lo - centre > reach).any() or (centre - hi > reach).any():
            continue  # bounding box too far from the ego
        for piece in clip_polyline(to_ego(poly, pose), MAP_RANGE_X, MAP_RANGE_Y):
            if np.linalg.norm(np.diff(piece, axis=0), axis=1).sum() >= min_length:
                lines.append(resample(piece))
                labels.append(ci)
    if not lines:
        return np.zeros((0, MAP_POINTS, 2), np.float32), np.zeros(0, np.int64)
    return np.stack(lines).astype(np.float32), np.array(labels, np.int64)


def ego_status(scene: Scene, sample: int) -> np.ndarray:
    """(10,) accel (3), rotation rate (3), velocity (3), steering (1), ego frame; causal.

    Only what the car knows at the frame's step i (rows <= i of the recording, and the last
    burn-in step before step 0): yaw rate = backward difference (yaw[i] - yaw[i-1]) / 0.1 s;
    longitudinal acceleration = the speed change over the last 0.1 s step (the simulator's
    ``accel``, backward); lateral = v * yaw rate (centripetal, positive to the left);
    vertical 0. Steering: the road-wheel angle the ego applied at step i (``scene.ego_steer``,
    the backward curvature of its own driven track through a bicycle model with the 2.588 m
    wheelbase, radians, positive left; held while stopped). A recording truncated right after
    step i gives bit-identical values.
    """
    i = sample * SAMPLE_EVERY
    e = scene.ego
    prev = e[i - 1] if i > 0 else scene.ego_prev
    if prev is None:  # no history: no rotation
        prev = e[i]
    yaw_rate = float(wrap(e[i, 2] - prev[2]) / SIM_DT)
    v = float(e[i, 3])
    acc = float(e[i, 4])
    steer = float(scene.ego_steer[i]) if scene.ego_steer is not None else 0.0
    return np.array([acc, v * yaw_rate, 0.0, 0.0, 0.0, yaw_rate, v, 0.0, 0.0, steer], np.float32)


def ego_future(scene: Scene, sample: int, steps: int = EGO_FUTURE):
    """Ego rear-axle positions (steps, 2) and yaws (steps,) at 0.5 s .. in the current ego
    frame, with a validity mask (steps,)."""
    pose = scene.ego_pose(sample)
    xy = np.zeros((steps, 2))
    yaw = np.zeros(steps)
    mask = np.zeros(steps, bool)
    for k in range(1, steps + 1):
        j = (sample + k) * SAMPLE_EVERY
        if j <= RECORD_STEPS:
            xy[k - 1] = to_ego(scene.ego[j, :2], pose)
            yaw[k - 1] = wrap(scene.ego[j, 2] - pose[2])
            mask[k - 1] = True
    return xy.astype(np.float32), yaw.astype(np.float32), mask


SLOW_DECEL = 0.5  # m/s^2


def must_slow_for_agent(scene: Scene, sample: int) -> bool:
    """The evaluation subset "ego must slow for an agent": within the planning horizon (3 s)
    the ego brakes harder than 0.5 m/s^2 while an agent (not a rule: curve, red light) is what
    limits its IDM acceleration by at least 0.5 m/s^2."""
    i = sample * SAMPLE_EVERY
    j = i + EGO_FUTURE * SAMPLE_EVERY + 1
    bound = (scene.ego_interaction[i:j] > SLOW_DECEL) & (scene.ego_lead[i:j] >= 0)
    braking = scene.ego[i:j, 4] < -SLOW_DECEL
    return bool((bound & braking).any())


def hazard_for_agent(scene: Scene, sample: int) -> bool:
    """The evaluation subset "hazard": the ego must react within 3 s to an agent whose
    behaviour its own state at the frame does not predict.

    Precisely: at some 10 Hz step j of the planning horizon (the frame's step i .. i + 30, as
    :func:`must_slow_for_agent`) the ego brakes harder than 0.5 m/s^2, its IDM acceleration is
    limited by at least 0.5 m/s^2 by an agent (not a rule), and that binding agent (the ego's
    IDM lead at j) is in a hazard manoeuvre at j: a vehicle braking to a stop / standing
    stopped or broken down in its lane, a pedestrian stepping out onto the road away from a
    crossing, a vehicle cutting in or changing lanes, an oncoming vehicle drifting over the
    centre line, each from the manoeuvre's start until 2 s after it ended
    (``Scene.hazard``). The manoeuvre may start after the frame (within the 3 s): the ego's
    state at t cannot foresee it, the cameras can show it (or its setting)."""
    if scene.hazard is None:
        return False
    i = sample * SAMPLE_EVERY
    j = min(i + EGO_FUTURE * SAMPLE_EVERY + 1, len(scene.ego))
    lead = scene.ego_lead[i:j]
    bound = (scene.ego_interaction[i:j] > SLOW_DECEL) & (lead >= 0) & (scene.ego[i:j, 4] < -SLOW_DECEL)
    in_hazard = scene.hazard[np.arange(i, j), np.maximum(lead, 0)] > 0
    return bool((bound & in_hazard).any())


def frame_ground_truth(scene: Scene, sample: int) -> dict:
    """Everything known about one frame (numpy arrays; see the module docstring)."""
    pose = scene.ego_pose(sample)
    tr = scene.tracks[sample]
    alive = tr[:, 4] > 0
    ids = np.arange(len(scene.agents))
    not_ego = np.array([not a.is_ego for a in scene.agents])
    local = to_ego(tr[:, :2], pose)
    inside = (np.abs(local[:, 0]) <= DET_RANGE) & (np.abs(local[:, 1]) <= DET_RANGE)
    sel = ids[alive & not_ego & inside]
    agents = [scene.agents[i] for i in sel]
    lwh = np.array([(a.length, a.width, a.height) for a in agents], float).reshape(-1, 3)
    yaw = wrap(tr[sel, 2] - pose[2])
    speed = tr[sel, 3]
    c, s = np.cos(yaw), np.sin(yaw)
    boxes = np.zeros((len(sel), 9), np.float32)  # x, y, z, l, w, h, yaw, vx, vy
    boxes[:, 0:2] = local[sel]
    boxes[:, 2] = lwh[:, 2] / 2
    boxes[:, 3:6] = lwh
    boxes[:, 6] = yaw
    boxes[:, 7] = speed * c
    boxes[:, 8] = speed * s
    labels = np.array([CLASS_INDEX[a.cls] for a in agents], np.int64)
    # agent futures (12 steps at 2 Hz) in the current ego frame
    fut = np.zeros((len(sel), FUTURE_SAMPLES, 2), np.float32)
    fut_yaw = np.zeros((len(sel), FUTURE_SAMPLES), np.float32)
    fut_mask = np.zeros((len(sel), FUTURE_SAMPLES), bool)
    for k in range(1, FUTURE_SAMPLES + 1):
        j = sample + k
        if j >= len(scene.tracks):
            break
        t = scene.tracks[j, sel]
        fut[:, k - 1] = to_ego(t[:, :2], pose)
        fut_yaw[:, k - 1] = wrap(t[:, 2] - pose[2])
        fut_mask[:, k - 1] = t[:, 4] > 0
    fut_mask = np.cumprod(fut_mask, axis=1).astype(bool)  # once gone, gone
    ef_xy, ef_yaw, ef_mask = ego_future(scene, sample)
    polys, plabels = map_polylines(scene, pose)
    k, t = default_rig()
    return {
        "scene_seed": scene.seed,
        "sample": sample,
        "must_slow": must_slow_for_agent(scene, sample),
        "hazard": hazard_for_agent(scene, sample),
        "turning": bool(scene.ego_turns),
        "timestamp": np.int64(scene.timestamp(sample)),
        "ego2world": scene.ego2world(sample).astype(np.float32),
        "boxes": boxes,
        "labels": labels,
        "instance_ids": sel.astype(np.int64),
        "agent_future": fut,
        "agent_future_yaw": fut_yaw,
        "agent_future_mask": fut_mask,
        "map_polylines": polys,
        "map_labels": plabels,
        "ego_future": ef_xy,
        "ego_future_yaw": ef_yaw,
        "ego_future_mask": ef_mask,
        "ego_status": ego_status(scene, sample),
        "command": np.int64(command_from_future(ef_xy, ef_mask)),
        "intrinsics": k.astype(np.float32),
        "cam2ego": t.astype(np.float32),
    }


__all__ = ["frame_ground_truth", "command_from_future", "must_slow_for_agent", "hazard_for_agent", "map_polylines", "ego_status",
           "ego_future", "clip_polyline", "resample", "DET_CLASSES"]
