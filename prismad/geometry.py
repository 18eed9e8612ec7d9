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


def boxes_intersect(a: np.ndarray, b: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    """Separating-axis test for oriented rectangles; ``a``, ``b`` are (..., 4, 2) corner arrays.

    Corners must be ordered around the rectangle (as :func:`box_corners_2d` gives them), so
    the first two edges of each box span both of its edge directions. The candidate
    separating axes are the (unit) normals of both boxes' first two edges; the boxes are
    disjoint iff their projections onto one of these four axes are separated by more than
    ``eps`` metres. Touching edges or corners (gap <= ``eps``) therefore count as overlap,
    as with shapely's ``intersects`` that SparseDrive uses; ``eps`` absorbs rounding from
    the rotations. Degenerate boxes (a zero-length edge) contribute no axis of their own.

    Returns a boolean array of the broadcast leading shape.
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.shape[-2:] != (4, 2) or b.shape[-2:] != (4, 2):
        raise ValueError(f"corner arrays must end in (4, 2), got {a.shape} and {b.shape}")
    a, b = np.broadcast_arrays(a, b)
    result = np.ones(a.shape[:-2], dtype=bool)
    for poly in (a, b):
        edges = poly[..., 1:3, :] - poly[..., 0:2, :]  # the two independent edge directions
        axes = np.stack([-edges[..., 1], edges[..., 0]], -1)  # (..., 2, 2) normals
        norm = np.linalg.norm(axes, axis=-1, keepdims=True)
        usable = norm[..., 0] > 0.0
        axes = axes / np.where(norm > 0.0, norm, 1.0)
        pa = np.einsum("...kd,...ad->...ak", a, axes)  # (..., 2 axes, 4 corners)
        pb = np.einsum("...kd,...ad->...ak", b, axes)
        gap = np.maximum(pb.min(-1) - pa.max(-1), pa.min(-1) - pb.max(-1))
        separated = (gap > eps) & usable
        result &= ~separated.any(-1)
    return result


def yaw_from_trajectory(traj: np.ndarray, min_displacement: float = 0.5) -> np.ndarray:
    """Heading per waypoint from central differences of (..., T, 2) waypoints (SparseDrive).

    The origin (0, 0), the ego's current rear axle, is prepended as waypoint -1, so waypoint
    i's heading is ``atan2`` of ``p[i+1] - p[i-1]`` (the origin standing in for ``p[i-1]`` at
    i = 0) and the last one's is the backward difference ``p[T-1] - p[T-2]``. Trajectories whose first-to-last waypoint
    displacement ``|p[T-1] - p[0]|`` is below ``min_displacement`` get yaw 0 at every step
    (straight ahead in the ego frame; SparseDrive's pi/2 in its lidar frame is the same
    direction). Returns (..., T) radians.
    """
    traj = np.asarray(traj, np.float64)[..., :2]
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
