"""A tiny nuScenes dataset in the devkit's own table format, with numbers chosen so the tests can
check the transforms by hand.

Layout under ROOT: ``v1.0-mini/*.json`` (the 13 tables), ``samples/CAM_*/*.jpg`` (six 160x90
JPEGs, one flat colour per camera, shared by every sample), ``maps/semantic.png`` (the map
table's prior mask), ``maps/expansion/boston-seaport.json`` (a map expansion v1.3 with one lane
divider, one pedestrian crossing and one road segment), ``can_bus/scene-0916_*.json``.

Scenes (10 samples at 2 Hz each, one log in boston-seaport):
- ``scene-0061`` (mini train): starts at (400, 600) heading +x, right turn on a 10 m radius at 5 m/s;
  a static car at (410, 597), a divider along y = 598 and a road x 380..440 / y 585..606.
- ``scene-0103`` (mini val): starts at (600, 1000) heading +y (yaw 90 deg), straight at 5 m/s.
  Annotations: a static car at global (597, 1010, 1.0) with yaw 120 deg (ego: (10, 3, 1), yaw
  30 deg); a pedestrian at (605, 1000 + k, 0.9), heading +y, seen in samples 0..2 only; a car with
  no lidar/radar points (dropped); an animal (not a detection class, dropped).
  Map: lane divider x = 598 (ego y = +2), crossing x 595..605 / y 1015..1019 (ego x 15..19,
  y -5..5), road segment x 592..608 (ego |y| <= 8) along y 900..1100.
- ``scene-0916`` (mini val): starts at (1000, 400) heading +x, left turn on a 10 m radius at
  5 m/s (heading spans 129 deg: Turning-nuScenes); CAN bus pose / steering messages.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

CAMS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
CAM_YAW_DEG = (0.0, -55.0, 55.0, 180.0, 110.0, -110.0)
CAM_COLOURS = ((200, 30, 30), (30, 200, 30), (30, 30, 200), (200, 200, 30), (30, 200, 200), (200, 30, 200))
IMG_W, IMG_H = 160, 90
K = [[100.0, 0.0, 80.0], [0.0, 100.0, 45.0], [0.0, 0.0, 1.0]]
CAM_FRONT_POS = (1.5, 0.0, 1.5)
T0 = 1_533_000_000_000_000
N_SAMPLES = 10
SPEED = 5.0
RADIUS = 10.0
CAN_VEL = (5.0, 0.1, 0.0)
CAN_ACC = (0.3, 2.5, 9.8)
CAN_ROT = (0.0, 0.0, 0.5)
CAN_STEER = 1.2


def quat_wxyz(r: np.ndarray) -> list[float]:
    x, y, z, w = Rotation.from_matrix(r).as_quat()
    return [float(w), float(x), float(y), float(z)]


def yaw_quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def cam_rotation(yaw_deg: float) -> np.ndarray:
    """camera -> ego rotation: camera z forward at ego yaw ``yaw_deg``, x right, y down."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    return np.array([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])


def ego_track(scene: str, n_samples: int = N_SAMPLES) -> list[tuple[float, float, float]]:
    """(x, y, yaw) of the ego at each sample."""
    out = []
    for k in range(n_samples):
        t = 0.5 * k
        if scene == "scene-0103":
            out.append((600.0, 1000.0 + SPEED * t, math.pi / 2))
        else:
            w = SPEED / RADIUS
            sgn = 1.0 if scene == "scene-0916" else -1.0
            x0, y0 = (1000.0, 400.0) if scene == "scene-0916" else (400.0, 600.0)
            out.append((x0 + RADIUS * math.sin(w * t), y0 + sgn * RADIUS * (1 - math.cos(w * t)), sgn * w * t))
    return out


def build(root, n_samples: int = N_SAMPLES) -> Path:
    """The fixture; ``n_samples`` < 10 records every scene only up to that many samples (a
    recording truncated after sample ``n_samples - 1``: later sweeps, annotations and CAN
    messages are dropped)."""
    root = Path(root)
    N_SAMPLES = n_samples  # noqa: N806 (the module constant, shadowed for a truncated recording)
    tab = root / "v1.0-mini"
    tab.mkdir(parents=True, exist_ok=True)
    t: dict[str, list] = {k: [] for k in ("category", "attribute", "visibility", "instance", "sensor",
                                          "calibrated_sensor", "ego_pose", "log", "scene", "sample",
                                          "sample_data", "sample_annotation", "map")}
    # images: one flat colour per camera
    for cam, col in zip(CAMS, CAM_COLOURS):
        d = root / "samples" / cam
        d.mkdir(parents=True, exist_ok=True)
        img = np.zeros((IMG_H, IMG_W, 3), np.uint8)
        img[:] = col[::-1]  # cv2 writes BGR
        cv2.imwrite(str(d / "frame.jpg"), img)
    (root / "maps").mkdir(exist_ok=True)
    cv2.imwrite(str(root / "maps" / "semantic.png"), np.zeros((8, 8), np.uint8))

    t["log"].append({"token": "log0", "logfile": "n008-fixture", "vehicle": "n008",
                     "date_captured": "2018-08-01", "location": "boston-seaport"})
    t["map"].append({"token": "map0", "log_tokens": ["log0"], "category": "semantic_prior",
                     "filename": "maps/semantic.png"})
    cats = {"vehicle.car": "cat_car", "human.pedestrian.adult": "cat_ped", "animal": "cat_animal"}
    for name, tok in cats.items():
        t["category"].append({"token": tok, "name": name, "description": name})
    t["attribute"].append({"token": "attr0", "name": "vehicle.parked", "description": ""})
    t["visibility"].append({"token": "4", "level": "v80-100", "description": ""})

    # sensors and calibration
    t["sensor"].append({"token": "sen_lidar", "channel": "LIDAR_TOP", "modality": "lidar"})
    t["calibrated_sensor"].append({"token": "cs_lidar", "sensor_token": "sen_lidar",
                                   "translation": [0.9, 0.0, 1.8], "rotation": [1.0, 0.0, 0.0, 0.0],
                                   "camera_intrinsic": []})
    for cam, yaw in zip(CAMS, CAM_YAW_DEG):
        c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
        pos = list(CAM_FRONT_POS) if cam == "CAM_FRONT" else [1.0 + c, s, 1.5]
        t["sensor"].append({"token": f"sen_{cam}", "channel": cam, "modality": "camera"})
        t["calibrated_sensor"].append({"token": f"cs_{cam}", "sensor_token": f"sen_{cam}",
                                       "translation": pos, "rotation": quat_wxyz(cam_rotation(yaw)),
                                       "camera_intrinsic": K})

    anns: dict[str, list] = {}  # instance -> list of annotation dicts (in order)
    for si, scene in enumerate(("scene-0061", "scene-0103", "scene-0916")):
        stoks = [f"{scene}_s{k}" for k in range(N_SAMPLES)]
        t["scene"].append({"token": scene, "log_token": "log0", "nbr_samples": N_SAMPLES,
                           "first_sample_token": stoks[0], "last_sample_token": stoks[-1],
                           "name": scene, "description": "fixture"})
        for k, (x, y, yaw) in enumerate(ego_track(scene, N_SAMPLES)):
            ts = T0 + si * 100_000_000 + k * 500_000
            t["sample"].append({"token": stoks[k], "timestamp": ts, "scene_token": scene,
                                "prev": stoks[k - 1] if k else "", "next": stoks[k + 1] if k + 1 < N_SAMPLES else ""})
            ep = f"{stoks[k]}_ep"
            t["ego_pose"].append({"token": ep, "timestamp": ts, "translation": [x, y, 0.0],
                                  "rotation": yaw_quat(yaw)})
            for ch in ("LIDAR_TOP",) + CAMS:
                sd = f"{stoks[k]}_{ch}"
                is_cam = ch != "LIDAR_TOP"
                t["sample_data"].append({
                    "token": sd, "sample_token": stoks[k], "ego_pose_token": ep,
                    "calibrated_sensor_token": f"cs_{ch}" if is_cam else "cs_lidar", "timestamp": ts,
                    "fileformat": "jpg" if is_cam else "pcd", "is_key_frame": True,
                    "height": IMG_H if is_cam else 0, "width": IMG_W if is_cam else 0,
                    "filename": f"samples/{ch}/frame.jpg" if is_cam else f"samples/LIDAR_TOP/{sd}.pcd.bin",
                    "prev": f"{stoks[k - 1]}_{ch}" if k else "",
                    "next": f"{stoks[k + 1]}_{ch}" if k + 1 < N_SAMPLES else ""})
        if scene == "scene-0061":  # something to learn from (the anchors' k-means needs boxes)
            for k in range(N_SAMPLES):
                anns.setdefault("inst_train_car", []).append(dict(
                    sample_token=stoks[k], translation=[410.0, 597.0, 1.0], size=[1.9, 4.5, 1.6],
                    rotation=yaw_quat(0.0), num_lidar_pts=10, num_radar_pts=0, cat="cat_car"))
        if scene == "scene-0103":
            for k in range(N_SAMPLES):
                anns.setdefault("inst_car", []).append(dict(
                    sample_token=stoks[k], translation=[597.0, 1010.0, 1.0], size=[1.9, 4.5, 1.6],
                    rotation=yaw_quat(math.radians(120)), num_lidar_pts=20, num_radar_pts=1, cat="cat_car"))
                anns.setdefault("inst_hidden", []).append(dict(
                    sample_token=stoks[k], translation=[600.0, 1020.0, 1.0], size=[1.9, 4.5, 1.6],
                    rotation=yaw_quat(math.radians(90)), num_lidar_pts=0, num_radar_pts=0, cat="cat_car"))
                anns.setdefault("inst_animal", []).append(dict(
                    sample_token=stoks[k], translation=[603.0, 1005.0, 0.3], size=[0.3, 0.6, 0.5],
                    rotation=yaw_quat(0.0), num_lidar_pts=5, num_radar_pts=0, cat="cat_animal"))
            for k in range(min(3, N_SAMPLES)):
                anns.setdefault("inst_ped", []).append(dict(
                    sample_token=stoks[k], translation=[605.0, 1000.0 + k, 0.9], size=[0.6, 0.8, 1.8],
                    rotation=yaw_quat(math.pi / 2), num_lidar_pts=8, num_radar_pts=0, cat="cat_ped"))
    for inst, lst in anns.items():
        toks = [f"{inst}_a{k}" for k in range(len(lst))]
        t["instance"].append({"token": inst, "category_token": lst[0]["cat"], "nbr_annotations": len(lst),
                              "first_annotation_token": toks[0], "last_annotation_token": toks[-1]})
        for k, a in enumerate(lst):
            t["sample_annotation"].append({
                "token": toks[k], "sample_token": a["sample_token"], "instance_token": inst,
                "visibility_token": "4", "attribute_tokens": [], "translation": a["translation"],
                "size": a["size"], "rotation": a["rotation"], "prev": toks[k - 1] if k else "",
                "next": toks[k + 1] if k + 1 < len(lst) else "", "num_lidar_pts": a["num_lidar_pts"],
                "num_radar_pts": a["num_radar_pts"]})
    for name, rows in t.items():
        (tab / f"{name}.json").write_text(json.dumps(rows))

    _write_map(root)
    _write_can(root, T0 + 2 * 100_000_000 + (N_SAMPLES - 1) * 500_000)
    return root


def _write_map(root: Path) -> None:
    nodes, lines, polygons = [], [], []

    def node(x, y):
        tok = f"n{len(nodes)}"
        nodes.append({"token": tok, "x": x, "y": y})
        return tok

    def polygon(tok, xs, ys):
        ext = [node(x, y) for x, y in ((xs[0], ys[0]), (xs[1], ys[0]), (xs[1], ys[1]), (xs[0], ys[1]))]
        polygons.append({"token": tok, "exterior_node_tokens": ext, "holes": []})

    lines.append({"token": "line_div", "node_tokens": [node(598.0, 990.0), node(598.0, 1040.0)]})
    polygon("poly_cross", (595.0, 605.0), (1015.0, 1019.0))
    polygon("poly_road", (592.0, 608.0), (900.0, 1100.0))
    lines.append({"token": "line_div_train", "node_tokens": [node(380.0, 598.0), node(440.0, 598.0)]})
    polygon("poly_road_train", (380.0, 440.0), (585.0, 606.0))
    m = {
        "version": "1.3", "canvas_edge": [3000.0, 3000.0],
        "node": nodes, "line": lines, "polygon": polygons,
        "drivable_area": [], "road_block": [], "lane": [], "walkway": [], "stop_line": [],
        "carpark_area": [], "road_divider": [], "traffic_light": [], "lane_connector": [],
        "arcline_path_3": {}, "connectivity": {},
        "road_segment": [{"token": "rs0", "polygon_token": "poly_road", "is_intersection": False,
                          "drivable_area_token": ""},
                         {"token": "rs1", "polygon_token": "poly_road_train", "is_intersection": False,
                          "drivable_area_token": ""}],
        "ped_crossing": [{"token": "pc0", "polygon_token": "poly_cross", "road_segment_token": "rs0"}],
        "lane_divider": [{"token": "ld0", "line_token": "line_div", "lane_divider_segments": []},
                         {"token": "ld1", "line_token": "line_div_train", "lane_divider_segments": []}],
    }
    d = root / "maps" / "expansion"
    d.mkdir(parents=True, exist_ok=True)
    (d / "boston-seaport.json").write_text(json.dumps(m))


def _write_can(root: Path, until: int) -> None:
    d = root / "can_bus"
    d.mkdir(exist_ok=True)
    base = T0 + 2 * 100_000_000
    pose = [{"utime": base + i * 20_000 - 10_000, "pos": [0.0, 0.0, 0.0], "orientation": [1.0, 0.0, 0.0, 0.0],
             "accel": list(CAN_ACC), "rotation_rate": list(CAN_ROT), "vel": list(CAN_VEL)}
            for i in range(300) if base + i * 20_000 - 10_000 <= until]
    steer = [{"utime": base + i * 10_000 - 5_000, "value": CAN_STEER} for i in range(600)
             if base + i * 10_000 - 5_000 <= until]
    (d / "scene-0916_pose.json").write_text(json.dumps(pose))
    (d / "scene-0916_steeranglefeedback.json").write_text(json.dumps(steer))
