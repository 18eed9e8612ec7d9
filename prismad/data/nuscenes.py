"""nuScenes (and Turning-nuScenes) through nuscenes-devkit, in the synthetic world's sample format.

Install the optional extra (``pip install '.[nuscenes]'``; ``make test-nuscenes`` builds a separate
``.venv-nuscenes`` for it). ``--data nuscenes:ROOT[@VERSION]`` selects it for ``train``, ``eval``
and ``bench``; VERSION is ``v1.0-mini`` or ``v1.0-trainval`` (default: ``$PRISMAD_NUSCENES_VERSION``,
else ``v1.0-trainval`` when ``ROOT/v1.0-trainval`` exists, else ``v1.0-mini``).

Conversion (one time, ``prismad data convert-nuscenes`` or on first use): every frame of a split
becomes exactly what :class:`prismad.data.dataset.CachedWorldDataset` reads (``images.npy``
memmap [S, F, 6, H, W, 3] already resized/cropped by :func:`preprocess_frame`, ``targets.npz``,
``meta.json``), so training and evaluation code work unchanged. Images are resized into the memmap
at conversion rather than decoded at read time: decoding six 1600x900 JPEGs costs ~0.1 s per frame
on a CPU, which would dominate a tiny model's training step; the memmap costs disk (about 0.4 MB per
frame at 256x96, 2.6 MB at 704x256) and one cache per input size.

Conventions (docs/ARCHITECTURE.md §2):

- Ego frame = nuScenes' ego frame at the LIDAR_TOP key-frame sample_data of the sample (its
  ``ego_pose``). Boxes: global -> ego with that pose (centre, yaw from the rotated box axes,
  velocity from ``NuScenes.box_velocity`` rotated into the ego frame; NaN -> 0). Kept: the ten
  detection classes (mmdet3d's name mapping), at least one lidar or radar point, |x|, |y| <= 55 m.
- Cameras: ``cam2ego`` includes the motion compensation between the camera's and the lidar's
  ego poses (ego_lidar <- global <- ego_cam <- camera), then :func:`preprocess_frame`.
- Agent futures: 12 steps at 2 Hz along the instance's ``next`` annotations, positions and yaws in
  the current ego frame; a step is valid only if the annotation is in the k-th next sample of the
  scene (once missing, every later step is masked, like the synthetic world).
- Ego future: rear-axle positions of the next 6 samples' ego poses in the current ego frame
  (masked past the scene end); command by :func:`command_from_future`.
- Ego status (10: accel 3, rotation rate 3, velocity 3, steering 1): from the CAN bus expansion
  when ``ROOT/can_bus`` has the scene (the last ``pose`` message at or before the sample: accel,
  rotation_rate, vel; steering = last ``steeranglefeedback`` value, the steering-wheel angle in
  radians, as SparseDrive does). Otherwise from the LIDAR_TOP ego poses by backward finite
  differences over the current and the two previous sample_data (sweeps in the real data; causal:
  no later sweep is read): rotation rate = rotation vector of R_prev^T R_cur over the last step,
  velocity = the last step's chord over its duration in the body frame at the step's midpoint,
  acceleration = difference of the last two steps' mean velocities (centred at the previous
  sweep, in its body frame; 0 without two previous sweeps), steering = bicycle-model road-wheel
  angle atan(2.588 m * yaw rate / v) (0 below 1 m/s); all zeros on a scene's first sweep.
- Map ground truth from the map expansion (NuScenesMap): ``divider`` = road_divider + lane_divider
  lines, ``ped_crossing`` = ped_crossing polygon outlines, ``boundary`` = outline (exterior and
  holes) of the union of road_segment and lane polygons; in the ego frame (yaw only), clipped to
  |x| <= 30 m, |y| <= 15 m, pieces >= 1 m resampled to 20 points.
- Sequences: the samples of each scene in order. A split's cache stores F = the shortest scene's
  sample count frames per scene (the dataset classes need one length; nuScenes scenes have 39-41
  samples, so the dropped last frames all have incomplete 3 s futures and count in no metric);
  futures are computed from the full scene.
- Turning-nuScenes (``--split turning``): MomAD's exact 17-scene list is not public here, so the
  rule is: whole validation scenes whose LIDAR_TOP ego heading (unwrapped over the scene's samples)
  spans at least 60 degrees (max - min). The ``turning`` flag of every frame of such a scene is set
  (on all splits), and :func:`turning_scenes` / ``convert-nuscenes`` print the counts.
- ``must_slow`` (an evaluation subset): the GT ego future decelerates by more than 0.5 m/s^2 on
  average over 3 s while a GT vehicle, pedestrian or cyclist is ahead (0 < x < 30 m, |y| < 2.5 m).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path

import numpy as np

from prismad.config import CAMERA_NAMES, DET_CLASSES, MAP_CLASSES, steering_from_yaw_rate
from prismad.data.dataset import CACHE_VERSION, MMAX, NMAX, frame_inputs, frame_targets
from prismad.data.groundtruth import (DET_RANGE, MAP_POINTS, MAP_RANGE_X, MAP_RANGE_Y, clip_polyline,
                                      command_from_future, resample, wrap)
from prismad.preprocess import preprocess_frame

VERSIONS = ("v1.0-mini", "v1.0-trainval")
SPLITS = ("train", "val", "turning")
TURN_SPAN_DEG = 60.0
EGO_STEPS = 6
AGENT_STEPS = 12
SLOW_DECEL = 0.5
LIDAR = "LIDAR_TOP"

# nuScenes categories -> the ten detection classes (mmdet3d's NuScenesDataset.NameMapping)
NAME_MAPPING = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}
_SLOW_FOR = {DET_CLASSES.index(c) for c in ("car", "truck", "construction_vehicle", "bus", "trailer",
                                             "motorcycle", "bicycle", "pedestrian")}


def _require_devkit():
    try:
        import nuscenes  # noqa: F401
    except ModuleNotFoundError as exc:  # pragma: no cover - depends on the install
        raise ValueError("nuScenes needs the optional extra: pip install '.[nuscenes]' "
                         "(or use make test-nuscenes's .venv-nuscenes)") from exc


# ------------------------------------------------------------------------------------
# geometry

def quat_to_matrix(q) -> np.ndarray:
    """nuScenes quaternion (w, x, y, z) -> 3x3 rotation matrix."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def pose_matrix(translation, rotation) -> np.ndarray:
    """4x4 transform from a nuScenes record's ``translation`` and ``rotation``."""
    m = np.eye(4)
    m[:3, :3] = quat_to_matrix(rotation)
    m[:3, 3] = np.asarray(translation, float)
    return m


def yaw_of(r: np.ndarray) -> float:
    return math.atan2(r[1, 0], r[0, 0])


def parse_data_arg(arg: str) -> tuple[Path, str]:
    """``ROOT[@VERSION]`` -> (root, version); see the module docstring for the default."""
    root, sep, version = arg.rpartition("@") if "@v1.0" in arg else (arg, "", "")
    if not root:
        raise ValueError("--data nuscenes:ROOT needs the dataset root, e.g. nuscenes:/data/nuscenes@v1.0-mini")
    root_p = Path(root).expanduser()
    if not version:
        version = os.environ.get("PRISMAD_NUSCENES_VERSION", "")
    if not version:
        version = "v1.0-trainval" if (root_p / "v1.0-trainval").is_dir() else "v1.0-mini"
    if version not in VERSIONS:
        raise ValueError(f"unknown nuScenes version {version!r}: use one of {VERSIONS}")
    return root_p, version


# ------------------------------------------------------------------------------------
# map expansion

class _MapIndex:
    """The map expansion's divider / crossing / road geometry as numpy arrays with bounding boxes,
    built once per map (``NuScenesMap.get_records_in_patch`` rebuilds shapely objects on every
    call, too slow for 34k samples)."""

    def __init__(self, root: Path, map_name: str):
        from nuscenes.map_expansion.map_api import NuScenesMap

        self.api = NuScenesMap(dataroot=str(root), map_name=map_name)
        self.lines: list[tuple[int, np.ndarray]] = []  # (class, (P, 2) polyline)
        self.areas: list[np.ndarray] = []  # road polygons, rings as [exterior, holes...]
        for layer in ("road_divider", "lane_divider"):
            for rec in getattr(self.api, layer):
                xy = np.asarray(self.api.extract_line(rec["line_token"]).coords, float)
                if len(xy) >= 2:
                    self.lines.append((MAP_CLASSES.index("divider"), xy[:, :2]))
        for rec in self.api.ped_crossing:
            poly = self.api.extract_polygon(rec["polygon_token"])
            if not poly.is_empty:
                ring = np.asarray(poly.exterior.coords, float)[:, :2]
                self.lines.append((MAP_CLASSES.index("ped_crossing"), ring))
        self.polygons = []
        for layer in ("road_segment", "lane"):
            for rec in getattr(self.api, layer):
                poly = self.api.extract_polygon(rec["polygon_token"])
                if not poly.is_empty:
                    self.polygons.append(poly)
        self.line_lo = np.array([p.min(0) for _, p in self.lines]).reshape(-1, 2)
        self.line_hi = np.array([p.max(0) for _, p in self.lines]).reshape(-1, 2)
        self.poly_lo = np.array([p.bounds[:2] for p in self.polygons]).reshape(-1, 2)
        self.poly_hi = np.array([p.bounds[2:] for p in self.polygons]).reshape(-1, 2)

    def polylines(self, x: float, y: float, yaw: float, min_length: float = 1.0):
        """(M, 20, 2) polylines and (M,) labels in the ego frame of the 2D pose (x, y, yaw)."""
        from shapely import affinity
        from shapely.geometry import box
        from shapely.ops import unary_union

        reach = math.hypot(MAP_RANGE_X, MAP_RANGE_Y) + 1.0
        c, s = math.cos(yaw), math.sin(yaw)
        centre = np.array([x, y])

        def to_ego(xy):
            d = np.asarray(xy, float) - centre
            return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)

        out, labels = [], []

        def add(ci, poly_xy):
            for piece in clip_polyline(poly_xy, MAP_RANGE_X, MAP_RANGE_Y):
                if np.linalg.norm(np.diff(piece, axis=0), axis=1).sum() >= min_length:
                    out.append(resample(piece, MAP_POINTS))
                    labels.append(ci)

        near = ~((self.line_lo - centre > reach).any(1) | (centre - self.line_hi > reach).any(1))
        for i in np.flatnonzero(near):
            ci, xy = self.lines[i]
            add(ci, to_ego(xy))
        near = ~((self.poly_lo - centre > reach).any(1) | (centre - self.poly_hi > reach).any(1))
        if near.any():
            # ego frame: translate by -(x, y), rotate by -yaw; cut a margin box around the range
            # (its artificial edges lie outside |x| <= 30, |y| <= 15 and are clipped away)
            margin = box(-MAP_RANGE_X - 1, -MAP_RANGE_Y - 1, MAP_RANGE_X + 1, MAP_RANGE_Y + 1)
            parts = []
            for i in np.flatnonzero(near):
                p = affinity.translate(self.polygons[i], -x, -y)
                p = affinity.rotate(p, -yaw, origin=(0, 0), use_radians=True)
                p = p.buffer(0).intersection(margin)
                if not p.is_empty:
                    parts.append(p)
            union = unary_union(parts) if parts else None
            geoms = [] if union is None or union.is_empty else getattr(union, "geoms", [union])
            for g in geoms:
                if g.geom_type != "Polygon":
                    continue
                for ring in [g.exterior, *g.interiors]:
                    add(MAP_CLASSES.index("boundary"), np.asarray(ring.coords, float)[:, :2])
        if not out:
            return np.zeros((0, MAP_POINTS, 2), np.float32), np.zeros(0, np.int64)
        return np.stack(out).astype(np.float32), np.array(labels, np.int64)


# ------------------------------------------------------------------------------------
# conversion

class NuScenesConverter:
    """Per-frame ground truth and camera data of one nuScenes version (see the module docstring)."""

    def __init__(self, root, version: str = "v1.0-mini", verbose: bool = False):
        _require_devkit()
        from nuscenes.nuscenes import NuScenes

        self.root = Path(root)
        self.version = version
        self.nusc = NuScenes(version=version, dataroot=str(self.root), verbose=verbose)
        self.can = None
        if (self.root / "can_bus").is_dir():
            from nuscenes.can_bus.can_bus_api import NuScenesCanBus

            self.can = NuScenesCanBus(dataroot=str(self.root))
        self._maps: dict[str, _MapIndex] = {}
        self._instance_index = {rec["token"]: i for i, rec in enumerate(self.nusc.instance)}
        self._can_cache: dict[str, tuple | None] = {}

    # -- scenes ------------------------------------------------------------------------

    def split_scene_names(self, split: str) -> list[str]:
        """Scene names of a split in scene order (the official split lists, intersected with
        the scenes of this version); ``turning``: the turning subset of ``val``."""
        from nuscenes.utils.splits import create_splits_scenes

        if split not in SPLITS:
            raise ValueError(f"unknown nuScenes split {split!r}: use one of {SPLITS}")
        key = {"v1.0-mini": {"train": "mini_train", "val": "mini_val"},
               "v1.0-trainval": {"train": "train", "val": "val"}}[self.version]
        base = "val" if split == "turning" else split
        wanted = set(create_splits_scenes()[key[base]])
        names = sorted(s["name"] for s in self.nusc.scene if s["name"] in wanted)
        if split == "turning":
            names = [n for n in names if self.scene_turns(n)]
        return names

    def scene_by_name(self, name: str) -> dict:
        for s in self.nusc.scene:
            if s["name"] == name:
                return s
        raise KeyError(name)

    def scene_samples(self, name: str) -> list[dict]:
        scene = self.scene_by_name(name)
        out, tok = [], scene["first_sample_token"]
        while tok:
            rec = self.nusc.get("sample", tok)
            out.append(rec)
            tok = rec["next"]
        return out

    def lidar_pose(self, sample: dict) -> np.ndarray:
        sd = self.nusc.get("sample_data", sample["data"][LIDAR])
        ep = self.nusc.get("ego_pose", sd["ego_pose_token"])
        return pose_matrix(ep["translation"], ep["rotation"])

    def heading_span_deg(self, name: str) -> float:
        yaws = np.unwrap([yaw_of(self.lidar_pose(s)[:3, :3]) for s in self.scene_samples(name)])
        return float(np.degrees(yaws.max() - yaws.min())) if len(yaws) else 0.0

    def scene_turns(self, name: str) -> bool:
        return self.heading_span_deg(name) >= TURN_SPAN_DEG

    def map_index(self, scene: dict) -> _MapIndex | None:
        log = self.nusc.get("log", scene["log_token"])
        loc = log["location"]
        if loc not in self._maps:
            path = self.root / "maps" / "expansion" / f"{loc}.json"
            self._maps[loc] = _MapIndex(self.root, loc) if path.is_file() else None
        return self._maps[loc]

    # -- ego status --------------------------------------------------------------------

    def _can_messages(self, scene_name: str):
        if scene_name not in self._can_cache:
            msgs = None
            if self.can is not None and (self.root / "can_bus" / f"{scene_name}_pose.json").is_file():
                try:
                    pose = self.can.get_messages(scene_name, "pose", print_warnings=False)
                    steer_path = self.root / "can_bus" / f"{scene_name}_steeranglefeedback.json"
                    steer = (self.can.get_messages(scene_name, "steeranglefeedback", print_warnings=False)
                             if steer_path.is_file() else [])
                    msgs = (pose, steer) if pose else None
                except Exception:  # blacklisted scene (no CAN data): fall back to poses
                    msgs = None
            self._can_cache[scene_name] = msgs
        return self._can_cache[scene_name]

    @staticmethod
    def _last_before(msgs: list[dict], utime: int) -> dict | None:
        """The last message at or before ``utime`` (None when every message is later)."""
        times = np.array([m["utime"] for m in msgs])
        i = int(np.searchsorted(times, utime, side="right")) - 1
        return msgs[i] if i >= 0 else None

    def ego_status(self, scene_name: str, sample: dict) -> tuple[np.ndarray, str]:
        """(10,) ego status and its source ('can_bus' or 'poses')."""
        can = self._can_messages(scene_name)
        if can is not None:
            pose_msgs, steer_msgs = can
            m = self._last_before(pose_msgs, sample["timestamp"])
            sm = self._last_before(steer_msgs, sample["timestamp"]) if steer_msgs else None
            steer = float(sm["value"]) if sm is not None else 0.0
            if m is None:  # the bus starts after this sample: nothing known yet (never a later message)
                return np.array([0.0] * 9 + [steer], np.float32), "can_bus"
            return np.array([*m["accel"], *m["rotation_rate"], *m["vel"], steer], np.float32), "can_bus"
        return self.ego_status_from_poses(sample), "poses"

    def ego_status_from_poses(self, sample: dict) -> np.ndarray:
        from scipy.spatial.transform import Rotation

        sd = self.nusc.get("sample_data", sample["data"][LIDAR])

        def pose_t(rec):
            ep = self.nusc.get("ego_pose", rec["ego_pose_token"])
            return pose_matrix(ep["translation"], ep["rotation"]), int(rec["timestamp"])

        # causal: the current and the two previous sweeps only (never ``next``)
        cur, t0 = pose_t(sd)
        prev_sd = self.nusc.get("sample_data", sd["prev"]) if sd["prev"] else None
        prev = pose_t(prev_sd) if prev_sd else None
        pprev = pose_t(self.nusc.get("sample_data", prev_sd["prev"])) if prev_sd and prev_sd["prev"] else None
        if prev is None or t0 <= prev[1]:
            return np.zeros(10, np.float32)
        dt1 = (t0 - prev[1]) / 1e6
        rel = Rotation.from_matrix(prev[0][:3, :3].T @ cur[:3, :3]).as_rotvec()
        rot = rel / dt1
        # the chord of the last step, in the body frame at the step's midpoint
        r_mid = prev[0][:3, :3] @ Rotation.from_rotvec(0.5 * rel).as_matrix()
        vel = r_mid.T @ (cur[:3, 3] - prev[0][:3, 3]) / dt1
        acc = np.zeros(3)
        if pprev is not None and prev[1] > pprev[1]:
            dt0 = (prev[1] - pprev[1]) / 1e6
            v1 = (cur[:3, 3] - prev[0][:3, 3]) / dt1  # world-frame mean velocities of the two steps
            v0 = (prev[0][:3, 3] - pprev[0][:3, 3]) / dt0
            acc = prev[0][:3, :3].T @ (v1 - v0) / ((dt0 + dt1) / 2)  # centred at the previous sweep
        speed = float(vel[0])
        return np.array([*acc, *rot, *vel, steering_from_yaw_rate(rot[2], speed)], np.float32)

    # -- one frame ---------------------------------------------------------------------

    def frame(self, scene_name: str, index: int, samples: list[dict] | None = None,
              turning: bool | None = None) -> dict:
        """Everything known about sample ``index`` of a scene (the keys of
        :func:`prismad.data.groundtruth.frame_ground_truth` plus camera files and calibration)."""
        nusc = self.nusc
        samples = samples if samples is not None else self.scene_samples(scene_name)
        sample = samples[index]
        scene = self.scene_by_name(scene_name)
        ego2world = self.lidar_pose(sample)
        world2ego = np.linalg.inv(ego2world)
        r_ego = ego2world[:3, :3]
        yaw0 = yaw_of(r_ego)

        # boxes
        rows, labels, ids, anns = [], [], [], []
        for tok in sample["anns"]:
            ann = nusc.get("sample_annotation", tok)
            cls = NAME_MAPPING.get(ann["category_name"])
            if cls is None or ann["num_lidar_pts"] + ann["num_radar_pts"] <= 0:
                continue
            centre = world2ego[:3, :3] @ np.asarray(ann["translation"], float) + world2ego[:3, 3]
            if abs(centre[0]) > DET_RANGE or abs(centre[1]) > DET_RANGE:
                continue
            yaw = yaw_of(r_ego.T @ quat_to_matrix(ann["rotation"]))
            vel = np.asarray(nusc.box_velocity(tok), float)
            vel = np.where(np.isfinite(vel), vel, 0.0)
            vel = r_ego.T @ vel
            w, l, h = ann["size"]
            rows.append([centre[0], centre[1], centre[2], l, w, h, yaw, vel[0], vel[1]])
            labels.append(DET_CLASSES.index(cls))
            ids.append(self._instance_index[ann["instance_token"]])
            anns.append(ann)
        boxes = np.array(rows, np.float32).reshape(-1, 9)

        # agent futures along the instance tracks
        n = len(anns)
        fut = np.zeros((n, AGENT_STEPS, 2), np.float32)
        fut_yaw = np.zeros((n, AGENT_STEPS), np.float32)
        fut_mask = np.zeros((n, AGENT_STEPS), bool)
        for a, ann in enumerate(anns):
            cur = ann
            for k in range(1, AGENT_STEPS + 1):
                if not cur["next"] or index + k >= len(samples):
                    break
                cur = nusc.get("sample_annotation", cur["next"])
                if cur["sample_token"] != samples[index + k]["token"]:
                    break  # a gap in the track: masked from here on
                p = world2ego[:3, :3] @ np.asarray(cur["translation"], float) + world2ego[:3, 3]
                fut[a, k - 1] = p[:2]
                fut_yaw[a, k - 1] = wrap(yaw_of(r_ego.T @ quat_to_matrix(cur["rotation"])))
                fut_mask[a, k - 1] = True

        # ego future
        ef = np.zeros((EGO_STEPS, 2), np.float32)
        ef_yaw = np.zeros(EGO_STEPS, np.float32)
        ef_mask = np.zeros(EGO_STEPS, bool)
        for k in range(1, EGO_STEPS + 1):
            if index + k >= len(samples):
                break
            pk = world2ego @ self.lidar_pose(samples[index + k])
            ef[k - 1] = pk[:2, 3]
            ef_yaw[k - 1] = yaw_of(pk[:3, :3])
            ef_mask[k - 1] = True

        status, status_source = self.ego_status(scene_name, sample)

        # map
        mi = self.map_index(scene)
        if mi is not None:
            polys, plabels = mi.polylines(float(ego2world[0, 3]), float(ego2world[1, 3]), yaw0)
        else:
            polys, plabels = np.zeros((0, MAP_POINTS, 2), np.float32), np.zeros(0, np.int64)

        # cameras (with ego-motion compensation between camera and lidar timestamps)
        files, ks, cam2ego = [], [], []
        for cam in CAMERA_NAMES:
            sd = nusc.get("sample_data", sample["data"][cam])
            cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            ep = nusc.get("ego_pose", sd["ego_pose_token"])
            c2e = world2ego @ pose_matrix(ep["translation"], ep["rotation"]) @ pose_matrix(
                cs["translation"], cs["rotation"])
            files.append(str(self.root / sd["filename"]))
            ks.append(np.asarray(cs["camera_intrinsic"], float))
            cam2ego.append(c2e)

        if turning is None:
            turning = self.scene_turns(scene_name)
        command = command_from_future(ef, ef_mask)
        return {
            "scene_name": scene_name,
            "sample": index,
            "sample_token": sample["token"],
            "timestamp": np.int64(sample["timestamp"]),
            "ego2world": ego2world.astype(np.float32),
            "boxes": boxes,
            "labels": np.array(labels, np.int64),
            "instance_ids": np.array(ids, np.int64),
            "agent_future": fut,
            "agent_future_yaw": fut_yaw,
            "agent_future_mask": fut_mask,
            "map_polylines": polys,
            "map_labels": plabels,
            "ego_future": ef,
            "ego_future_yaw": ef_yaw,
            "ego_future_mask": ef_mask,
            "ego_status": status,
            "ego_status_source": status_source,
            "command": np.int64(command),
            "must_slow": must_slow(boxes, np.array(labels, np.int64), ef, ef_mask, float(status[6])),
            "turning": bool(turning),
            "camera_files": files,
            "intrinsics": np.stack(ks),
            "cam2ego": np.stack(cam2ego),
        }

    def frame_images(self, gt: dict, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
        """The six camera images resized/cropped by :func:`preprocess_frame` and their ego2img."""
        import cv2

        imgs = []
        for f in gt["camera_files"]:
            bgr = cv2.imread(f, cv2.IMREAD_COLOR)
            if bgr is None:
                raise FileNotFoundError(f)
            imgs.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        return preprocess_frame(imgs, gt["intrinsics"], gt["cam2ego"], height, width)

    def sample_item(self, scene_name: str, index: int, height: int, width: int, scene_index: int = 0,
                    samples: list[dict] | None = None, turning: bool | None = None) -> dict:
        """One dataset item (numpy): the model inputs plus padded targets, as the synthetic world."""
        samples = samples if samples is not None else self.scene_samples(scene_name)
        gt = self.frame(scene_name, index, samples, turning)
        images, ego2img = self.frame_images(gt, height, width)
        prev = samples[index - 1]["timestamp"] if index > 0 else None
        out = frame_inputs(gt, images, ego2img, scene_index, index, prev)
        out.update(frame_targets(gt))
        return out


def must_slow(boxes, labels, ego_future, mask, speed: float) -> bool:
    """The module docstring's must-slow rule on one frame."""
    if not np.asarray(mask).all() or not len(boxes):
        return False
    seg = np.linalg.norm(np.diff(np.asarray(ego_future, float)[-2:], axis=0)) / 0.5
    decel = (speed - seg) / 3.0
    ahead = (boxes[:, 0] > 0) & (boxes[:, 0] < 30) & (np.abs(boxes[:, 1]) < 2.5)
    ahead &= np.isin(labels, list(_SLOW_FOR))
    return bool(decel > SLOW_DECEL and ahead.any())


def turning_scenes(conv: NuScenesConverter) -> dict:
    """Counts of the Turning-nuScenes rule on this version's validation scenes."""
    val = conv.split_scene_names("val")
    spans = {n: conv.heading_span_deg(n) for n in val}
    turning = [n for n in val if spans[n] >= TURN_SPAN_DEG]
    return {"rule": f"val scenes whose ego heading spans >= {TURN_SPAN_DEG:g} deg",
            "val_scenes": len(val), "turning_scenes": len(turning),
            "turning_samples": int(sum(len(conv.scene_samples(n)) for n in turning)),
            "scenes": turning}


# ------------------------------------------------------------------------------------
# cache

def default_cache_dir(root, version: str, split: str, height: int, width: int,
                      num_scenes: int | None = None) -> Path:
    base = Path(os.environ.get("PRISMAD_NUSCENES_CACHE", Path("cache") / "nuscenes"))
    digest = hashlib.sha1(str(Path(root).resolve()).encode()).hexdigest()[:8]
    name = split if not num_scenes else f"{split}-{num_scenes}"
    return base / f"{version}-{digest}" / f"{width}x{height}" / name


def convert_split(root, version: str, split: str, out_dir, height: int, width: int,
                  num_scenes: int | None = None, progress: bool = True,
                  converter: NuScenesConverter | None = None) -> dict:
    """Convert a split into ``out_dir`` in :class:`CachedWorldDataset`'s format; returns the meta."""
    conv = converter or NuScenesConverter(root, version)
    names = conv.split_scene_names(split)
    if num_scenes:
        names = names[:num_scenes]
    if not names:
        raise ValueError(f"nuScenes {version} has no scenes in split {split!r}")
    scenes = [conv.scene_samples(n) for n in names]
    lengths = [len(s) for s in scenes]
    frames = min(lengths)
    turns = [conv.scene_turns(n) for n in names]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    images = np.lib.format.open_memmap(out / "images.npy.tmp", mode="w+", dtype=np.uint8,
                                       shape=(len(names), frames, 6, height, width, 3))
    arrays: dict[str, list] = {}
    sources = {"can_bus": 0, "poses": 0}
    it = [(s, f) for s in range(len(names)) for f in range(frames)]
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"convert nuScenes {version} {split}", unit="frame")
    for s, f in it:
        gt = conv.frame(names[s], f, scenes[s], turns[s])
        sources[gt["ego_status_source"]] += 1
        imgs, ego2img = conv.frame_images(gt, height, width)
        images[s, f] = imgs
        prev = scenes[s][f - 1]["timestamp"] if f > 0 else None
        item = frame_inputs(gt, imgs, ego2img, s, f, prev)
        item.pop("images")
        item.update(frame_targets(gt))
        for k, v in item.items():
            arrays.setdefault(k, []).append(np.asarray(v))
    images.flush()
    del images
    os.replace(out / "images.npy.tmp", out / "images.npy")
    with open(out / "targets.npz", "wb") as fh:
        np.savez(fh, **{k: np.stack(v) for k, v in arrays.items()})
    meta = {
        "version": CACHE_VERSION,
        "dataset": "nuscenes",
        "nuscenes_version": version,
        "root": str(Path(root).resolve()),
        "split": split,
        "num_scenes": len(names),
        "frames_per_scene": frames,
        "height": height,
        "width": width,
        "nmax": NMAX,
        "mmax": MMAX,
        "scene_names": names,
        "scene_samples": lengths,
        "turning_rule": f"ego heading span >= {TURN_SPAN_DEG:g} deg over the scene",
        "turning_scenes": int(sum(turns)),
        "ego_status_sources": sources,
        "images_bytes": int((out / "images.npy").stat().st_size),
        "targets_bytes": int((out / "targets.npz").stat().st_size),
    }
    meta["bytes_per_scene"] = int((meta["images_bytes"] + meta["targets_bytes"]) / len(names))
    (out / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    return meta


def open_nuscenes(arg: str, split: str, height: int, width: int, num_scenes: int | None = None,
                  progress: bool = True):
    """``--data nuscenes:ARG`` -> a CachedWorldDataset of the split (converted on first use)."""
    from prismad.data.dataset import CachedWorldDataset

    root, version = parse_data_arg(arg)
    if split not in SPLITS:
        raise ValueError(f"unknown nuScenes split {split!r}: use one of {SPLITS}")
    d = default_cache_dir(root, version, split, height, width, num_scenes)
    meta_path = d / "meta.json"
    import torch.distributed as dist

    distributed = dist.is_available() and dist.is_initialized()
    if not distributed or dist.get_rank() == 0:
        ok = False
        if meta_path.is_file():
            meta = json.loads(meta_path.read_text())
            ok = meta.get("version") == CACHE_VERSION and meta.get("nuscenes_version") == version
        if not ok:
            convert_split(root, version, split, d, height, width, num_scenes, progress)
    if distributed:
        dist.barrier()  # the other ranks wait for rank 0's conversion
    return CachedWorldDataset(d)


__all__ = ["NuScenesConverter", "convert_split", "open_nuscenes", "parse_data_arg", "turning_scenes",
           "quat_to_matrix", "pose_matrix", "NAME_MAPPING", "TURN_SPAN_DEG"]
