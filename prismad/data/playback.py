"""A synthetic scene as a client would send it, frame by frame, with the ground truth to draw.

The viewer (``GET /viewer`` on ``prismad serve``, through ``POST /v1/demo/frames``) and
``prismad demo --video`` play the same frames: six camera images at the cameras' native 16:9
aspect (not the model's input size: the server's preprocessing crops and resizes them, as it
does for a real car's frames), the :class:`serving.schemas.FrameMeta` fields a client would
send with them (route command, timestamp, pose, causal ego status, calibration of the images
as sent) and the ground truth of the frame as plain JSON values (ego future, boxes, map).
Only numpy and OpenCV: the server imports it without PyTorch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from prismad.config import CAMERA_NAMES, DET_CLASSES, MAP_CLASSES

DISPLAY_WIDTH = 480  # default image width (height from the native 16:9 aspect)


def display_height(width: int) -> int:
    """The native 1600x900 aspect at ``width``, rounded to an even number of rows."""
    return max(2, int(round(width * 9 / 16 / 2)) * 2)


def _r(a, digits: int = 4) -> list:
    return np.round(np.asarray(a, np.float64), digits).tolist()


@dataclass
class PlaybackFrame:
    index: int  # sample within the scene (0..39)
    images: np.ndarray  # uint8 [6, H, W, 3], camera order (docs/ARCHITECTURE.md §2) (CAMERA_NAMES)
    meta: dict  # FrameMeta fields, JSON-ready (command, timestamp_us, ego2world, ...)
    ground_truth: dict  # JSON-ready: ego_future, boxes, map, must_slow, hazard, turning


class SceneFrames:
    """Scene ``scene`` of ``split`` rendered at ``width`` pixels: ``frame(i)`` for i < len."""

    def __init__(self, split: str, scene: int, width: int = DISPLAY_WIDTH):
        from prismad.data.render import SceneCamera
        from prismad.data.world import load_split_scene

        self.split, self.scene_index, self.width = split, int(scene), int(width)
        self.height = display_height(width)
        self.scene = load_split_scene(split, int(scene))
        self.camera = SceneCamera(self.scene, self.height, self.width)
        self.intrinsics = self.camera.k  # [6, 3, 3] for the images as rendered
        self.cam2ego = self.camera.cam2ego  # [6, 4, 4]

    def __len__(self) -> int:
        return self.scene.num_samples

    @property
    def seed(self) -> int:
        return int(self.scene.seed)

    def calibration(self) -> dict:
        return {name: {"intrinsics": _r(k, 3), "camera2ego": _r(t, 5)}
                for name, k, t in zip(CAMERA_NAMES, self.intrinsics, self.cam2ego)}

    def frame(self, index: int) -> PlaybackFrame:
        from prismad.data.groundtruth import frame_ground_truth

        if not 0 <= index < len(self):
            raise IndexError(f"frame {index} is not in 0..{len(self) - 1}")
        gt = frame_ground_truth(self.scene, index)
        images = self.camera.render(index)
        meta = {
            "command": int(gt["command"]),
            "timestamp_us": int(self.scene.timestamp(index)),
            "ego2world": _r(gt["ego2world"], 4),
            "ego_status": _r(gt["ego_status"], 4),
            "calibration": self.calibration(),
        }
        return PlaybackFrame(index, images, meta, ground_truth_json(gt))


def ground_truth_json(gt: dict) -> dict:
    """The drawable part of :func:`prismad.data.groundtruth.frame_ground_truth` as JSON values
    (ego frame: x forward, y left, metres)."""
    mask = np.asarray(gt["ego_future_mask"], bool)
    boxes = [{"x": round(float(b[0]), 3), "y": round(float(b[1]), 3),
              "length": round(float(b[3]), 3), "width": round(float(b[4]), 3),
              "yaw": round(float(b[6]), 4), "class_name": DET_CLASSES[int(lab)]}
             for b, lab in zip(gt["boxes"], gt["labels"])]
    maps = [{"points": _r(p, 3), "class_name": MAP_CLASSES[int(lab)]}
            for p, lab in zip(gt["map_polylines"], gt["map_labels"]) if int(lab) >= 0]
    return {"ego_future": _r(np.asarray(gt["ego_future"])[mask], 3), "boxes": boxes, "map": maps,
            "must_slow": bool(gt["must_slow"]), "hazard": bool(gt["hazard"]),
            "turning": bool(gt["turning"]),
            "speed": round(float(math.hypot(*np.asarray(gt["ego_status"])[6:8])), 3)}
