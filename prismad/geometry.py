"""Small geometry helpers shared by the world, the metrics and closed loop (numpy)."""

from __future__ import annotations

import numpy as np


def box_corners_2d(cx, cy, length, width, yaw) -> np.ndarray:
    """Corners (..., 4, 2) of oriented boxes in counter-clockwise order."""
    cx, cy, length, width, yaw = np.broadcast_arrays(
        *(np.asarray(v, dtype=np.float64) for v in (cx, cy, length, width, yaw))
    )
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = length / 2.0, width / 2.0
    local = np.stack(
        [np.stack([hl, hw], -1), np.stack([-hl, hw], -1),
         np.stack([-hl, -hw], -1), np.stack([hl, -hw], -1)], -2
    )  # (..., 4, 2)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (..., 2, 2)
    pts = np.einsum("...ij,...kj->...ki", rot, local)
    return pts + np.stack([cx, cy], -1)[..., None, :]


def boxes_intersect(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test for convex quads; ``a``, ``b`` are (..., 4, 2) corner arrays.

    Returns a boolean array of the broadcast leading shape. Touching edges count as overlap.
    """
    a, b = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(b, np.float64))
    result = np.ones(a.shape[:-2], dtype=bool)
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=-2) - poly
        axes = np.stack([-edges[..., 1], edges[..., 0]], -1)[..., :2, :]  # rectangles: 2 axes
        pa = np.einsum("...kd,...ad->...ak", a, axes)
        pb = np.einsum("...kd,...ad->...ak", b, axes)
        separated = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
        result &= ~separated.any(-1)
    return result


def yaw_from_trajectory(traj: np.ndarray, min_displacement: float = 0.5) -> np.ndarray:
    """Heading per waypoint from central differences of (..., T, 2) waypoints.

    The origin (0, 0) is prepended as the ego's current position, so the first waypoint's
    heading uses it. Trajectories whose first-to-last displacement is below
    ``min_displacement`` get yaw 0 (straight ahead in the ego frame).
    """
    traj = np.asarray(traj, np.float64)
    full = np.concatenate([np.zeros_like(traj[..., :1, :]), traj], axis=-2)
    nxt = np.concatenate([full[..., 2:, :], full[..., -1:, :]], axis=-2)
    delta = nxt - full[..., :-1, :]
    # the last waypoint has no successor: use its backward difference
    delta[..., -1, :] = full[..., -1, :] - full[..., -2, :]
    yaw = np.arctan2(delta[..., 1], delta[..., 0])
    disp = np.linalg.norm(traj[..., -1, :] - traj[..., 0, :], axis=-1)
    return np.where((disp < min_displacement)[..., None], 0.0, yaw)


def se2_matrix(x: float, y: float, yaw: float) -> np.ndarray:
    """A 4x4 homogeneous pose for a planar motion."""
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[0, 3], m[1, 3] = x, y
    return m
