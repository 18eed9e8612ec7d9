"""k-means motion and plan anchors from the training split (SparseDrive's kmeans_motion/plan).

Motion anchors are per detection class, in each agent's own frame (displacement from its
current position, rotated by -yaw), so a mode means "keep lane at speed v" whatever the
agent's heading. Plan anchors are per command, in the ego frame. Every expert shares them.
"""

from __future__ import annotations

import numpy as np
import torch


def kmeans(x: np.ndarray, k: int, iters: int = 50, seed: int = 0) -> np.ndarray:
    """Plain k-means with k-means++ seeding; ``x`` [N, D] -> centres [k, D].

    With fewer than k distinct samples the remaining centres repeat (jittered) samples, so
    the result always has k rows.
    """
    rng = np.random.default_rng(seed)
    x = np.asarray(x, np.float64)
    if len(x) == 0:
        raise ValueError("k-means needs at least one sample")
    centres = [x[rng.integers(len(x))]]
    for _ in range(1, k):
        d2 = np.min(((x[:, None] - np.array(centres)[None]) ** 2).sum(-1), axis=1)
        if d2.sum() <= 1e-12:
            centres.append(x[rng.integers(len(x))] + rng.normal(0, 1e-3, x.shape[1]))
            continue
        centres.append(x[rng.choice(len(x), p=d2 / d2.sum())])
    c = np.array(centres)
    for _ in range(iters):
        assign = ((x[:, None] - c[None]) ** 2).sum(-1).argmin(1)
        new = np.array([x[assign == j].mean(0) if np.any(assign == j) else c[j] for j in range(k)])
        if np.allclose(new, c):
            break
        c = new
    return c


def _sort_modes(c: np.ndarray, steps: int) -> np.ndarray:
    """Order modes by final longitudinal displacement, so anchor files read naturally."""
    c = c.reshape(len(c), steps, 2)
    return c[np.argsort(c[:, -1, 0])]


def motion_anchors(futures, masks, boxes, labels, num_classes, modes, steps, seed=0, fallback=None):
    """futures [N, S, 2] ego-frame positions, masks [N, S], boxes [N, 11] (x, y, ..., sin, cos),
    labels [N] -> anchors [classes, modes, steps, 2] in the agent frame.

    Only complete futures are used; a class with fewer than ``modes`` samples takes
    ``fallback[class]`` (the model's default anchors)."""
    futures, masks, boxes, labels = map(np.asarray, (futures, masks, boxes, labels))
    full = masks.all(-1)
    rel = futures - boxes[:, None, :2]
    s, c = boxes[:, 6], boxes[:, 7]
    norm = np.maximum(np.hypot(s, c), 1e-6)
    s, c = s / norm, c / norm
    local = np.stack([rel[..., 0] * c[:, None] + rel[..., 1] * s[:, None],
                      -rel[..., 0] * s[:, None] + rel[..., 1] * c[:, None]], -1)
    out = np.zeros((num_classes, modes, steps, 2))
    for cls in range(num_classes):
        sel = full & (labels == cls)
        if sel.sum() >= modes:
            out[cls] = _sort_modes(kmeans(local[sel].reshape(sel.sum(), -1), modes, seed=seed), steps)
        elif fallback is not None:
            out[cls] = np.asarray(fallback[cls])
        else:
            raise ValueError(f"class {cls}: {int(sel.sum())} complete futures, need {modes}")
    return torch.tensor(out, dtype=torch.float32)


def plan_anchors(ego_futures, masks, commands, num_commands, modes, steps, seed=0, fallback=None):
    """ego_futures [N, S, 2], masks [N, S], commands [N] -> [commands, modes, steps, 2]."""
    ego_futures, masks, commands = map(np.asarray, (ego_futures, masks, commands))
    full = masks.all(-1)
    out = np.zeros((num_commands, modes, steps, 2))
    for cmd in range(num_commands):
        sel = full & (commands == cmd)
        if sel.sum() >= modes:
            out[cmd] = _sort_modes(kmeans(ego_futures[sel].reshape(sel.sum(), -1), modes, seed=seed), steps)
        elif fallback is not None:
            out[cmd] = np.asarray(fallback[cmd])
        else:
            raise ValueError(f"command {cmd}: {int(sel.sum())} complete futures, need {modes}")
    return torch.tensor(out, dtype=torch.float32)


def detection_anchors(gt_boxes, num: int, seed: int = 0, max_samples: int = 20000) -> torch.Tensor:
    """[num, 11] initial detection anchors: k-means of GT box centres (SparseDrive's
    kmeans_det), each with its cluster's mean height, log size and heading, zero velocity."""
    boxes = np.asarray(gt_boxes, np.float64)
    rng = np.random.default_rng(seed)
    if len(boxes) > max_samples:
        boxes = boxes[rng.choice(len(boxes), max_samples, replace=False)]
    centres = kmeans(boxes[:, :2], num, iters=30, seed=seed)
    assign = ((boxes[:, None, :2] - centres[None]) ** 2).sum(-1).argmin(1)
    out = np.zeros((num, boxes.shape[1]))
    out[:, :2] = centres
    for j in range(num):
        members = boxes[assign == j] if np.any(assign == j) else boxes
        out[j, 2:6] = members[:, 2:6].mean(0)
        yaw = np.arctan2(members[:, 6].mean(), members[:, 7].mean())
        out[j, 6], out[j, 7] = np.sin(yaw), np.cos(yaw)
    return torch.tensor(out, dtype=torch.float32)


def map_anchors(gt_lines, num: int, seed: int = 0, max_samples: int = 20000) -> torch.Tensor:
    """[num, P * 2] initial map anchors: k-means of GT polylines (SparseDrive's kmeans_map)."""
    lines = np.asarray(gt_lines, np.float64).reshape(len(gt_lines), -1)
    rng = np.random.default_rng(seed)
    if len(lines) > max_samples:
        lines = lines[rng.choice(len(lines), max_samples, replace=False)]
    return torch.tensor(kmeans(lines, num, iters=30, seed=seed), dtype=torch.float32)
