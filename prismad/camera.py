"""The six-camera rig: nuScenes-like mounting, pinhole intrinsics at the native 1600x900.

Positions follow the nuScenes rig (ego frame: x forward, y left, z up, origin at the rear axle
on the ground); yaws are the nominal ones (0, -55, +55, 180, +110, -110 degrees) and every
camera is level (no pitch, no roll), so the horizon of a flat world is the row ``cy``. The
horizontal fields of view are 70 degrees, CAM_BACK 110 degrees (nuScenes' specification).

Camera frame: x right, y down, z forward (OpenCV).

Runtime code (torch-free): the server's default calibration, and the rig the synthetic world
renders and the export's example inputs use.
"""

from __future__ import annotations

import math

import numpy as np

from prismad.config import CAMERA_NAMES

NATIVE_WIDTH = 1600
NATIVE_HEIGHT = 900

# name -> (x, y, z, yaw in degrees, horizontal FOV in degrees)
RIG = {
    "CAM_FRONT": (1.70, 0.016, 1.51, 0.0, 70.0),
    "CAM_FRONT_RIGHT": (1.55, -0.493, 1.50, -55.0, 70.0),
    "CAM_FRONT_LEFT": (1.52, 0.495, 1.51, 55.0, 70.0),
    "CAM_BACK": (0.03, 0.003, 1.58, 180.0, 110.0),
    "CAM_BACK_LEFT": (1.04, 0.485, 1.59, 110.0, 70.0),
    "CAM_BACK_RIGHT": (1.01, -0.481, 1.56, -110.0, 70.0),
}


def intrinsics_for_fov(hfov_deg: float, width: int = NATIVE_WIDTH,
                       height: int = NATIVE_HEIGHT) -> np.ndarray:
    """Pinhole K with square pixels and the principal point at the image centre."""
    f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def cam2ego_matrix(x: float, y: float, z: float, yaw_rad: float) -> np.ndarray:
    """4x4 camera->ego transform of a level camera looking along ``yaw`` (ego frame).

    The columns of the rotation are the camera axes in the ego frame: x (right) =
    (sin yaw, -cos yaw, 0), y (down) = (0, 0, -1), z (forward) = (cos yaw, sin yaw, 0).
    """
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    m = np.eye(4)
    m[:3, 0] = (s, -c, 0.0)
    m[:3, 1] = (0.0, 0.0, -1.0)
    m[:3, 2] = (c, s, 0.0)
    m[:3, 3] = (x, y, z)
    return m


def default_rig() -> tuple[np.ndarray, np.ndarray]:
    """``(intrinsics [6,3,3], cam2ego [6,4,4])`` float64 at 1600x900, docs/ARCHITECTURE.md §2 order.

    The server uses this as its default calibration.
    """
    ks, ts = [], []
    for name in CAMERA_NAMES:
        x, y, z, yaw, fov = RIG[name]
        ks.append(intrinsics_for_fov(fov))
        ts.append(cam2ego_matrix(x, y, z, math.radians(yaw)))
    return np.stack(ks), np.stack(ts)


def native_hw() -> tuple[int, int]:
    return NATIVE_HEIGHT, NATIVE_WIDTH
