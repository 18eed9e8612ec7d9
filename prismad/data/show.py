"""A picture of one frame: six camera views (nuScenes viewer layout) and a BEV panel."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from prismad.config import CAMERA_NAMES, COMMANDS, DET_CLASSES, MAP_CLASSES
from prismad.data.groundtruth import frame_ground_truth
from prismad.data.render import SceneCamera
from prismad.data.world import load_split_scene

# grid layout: front row FRONT_LEFT, FRONT, FRONT_RIGHT; back row BACK_LEFT, BACK, BACK_RIGHT
GRID = (("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"), ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"))
MAP_COLORS = {"divider": (255, 170, 0), "ped_crossing": (0, 200, 255), "boundary": (255, 60, 60)}


def six_view_grid(images: np.ndarray, label: bool = True) -> np.ndarray:
    rows = []
    for row in GRID:
        tiles = []
        for name in row:
            img = images[CAMERA_NAMES.index(name)].copy()
            if label:
                cv2.putText(img, name, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                            cv2.LINE_AA)
            tiles.append(img)
        rows.append(np.concatenate(tiles, 1))
    return np.concatenate(rows, 0)


def bev_panel(gt: dict, size: int, half_range: float = 35.0) -> np.ndarray:
    """Top view, x (forward) up, y (left) to the left; map, boxes, ego future."""
    img = np.full((size, size, 3), 30, np.uint8)
    scale = size / (2 * half_range)

    def px(xy):
        xy = np.asarray(xy, float)
        return np.stack([size / 2 - xy[..., 1] * scale, size / 2 - xy[..., 0] * scale], -1)

    for poly, lab in zip(gt["map_polylines"], gt["map_labels"]):
        color = MAP_COLORS[MAP_CLASSES[int(lab)]]
        cv2.polylines(img, [np.round(px(poly)).astype(np.int32)], False, color, 1, cv2.LINE_AA)
    from prismad.geometry import box_corners_2d

    for b, lab in zip(gt["boxes"], gt["labels"]):
        c = box_corners_2d(b[0], b[1], b[3], b[4], b[6])
        color = (80, 255, 80) if DET_CLASSES[int(lab)] == "pedestrian" else (255, 255, 255)
        cv2.polylines(img, [np.round(px(c)).astype(np.int32)], True, color, 1, cv2.LINE_AA)
    ego = box_corners_2d(0.5, 0.0, 4.084, 1.85, 0.0)
    cv2.fillPoly(img, [np.round(px(ego)).astype(np.int32)], (255, 80, 200))
    for p in gt["ego_future"][gt["ego_future_mask"]]:
        q = np.round(px(p)).astype(int)
        cv2.circle(img, (int(q[0]), int(q[1])), 3, (255, 0, 255), -1, cv2.LINE_AA)
    cmd = COMMANDS[int(gt["command"])]
    cv2.putText(img, f"BEV  command: {cmd}  v={gt['ego_status'][6]:.1f} m/s", (6, 16),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def render_overview(split: str, scene_index: int, frame: int, out_png, width: int = 400) -> dict:
    """Write the six views + BEV of one frame to ``out_png`` and return a summary."""
    scene = load_split_scene(split, scene_index)
    height = int(round(900 * width / 1600))  # native aspect: nothing cropped for viewing
    cam = SceneCamera(scene, height, width)
    images = cam.render(frame)
    gt = frame_ground_truth(scene, frame)
    grid = six_view_grid(images)
    bev = bev_panel(gt, grid.shape[0])
    pic = np.concatenate([grid, bev], 1)
    Path(out_png).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out_png), pic[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return {
        "split": split, "scene": scene_index, "frame": frame, "seed": scene.seed,
        "layout": scene.spec.layout, "ego_turn": scene.spec.ego_turn,
        "command": COMMANDS[int(gt["command"])], "num_boxes": int(len(gt["boxes"])),
        "num_map_polylines": int(len(gt["map_polylines"])), "out": str(out_png),
        "ego_speed": float(gt["ego_status"][6]),
    }
