"""Collision-aware plan check (``planner.collision_check``; inference only).

SparseDrive does not output its planner's best-scored plan blindly: a collision-aware rescoring
drops the plan modes whose path meets an agent's predicted motion. The tiny planner regresses
one mode per command, so there is no other mode to choose; the check here keeps the plan's path
and changes its timing instead. With the model's own outputs only (no ground truth):

1. Agents: the selected agents with a detection score >= ``planner.collision_check_score``, each
   at its most likely fused motion mode's positions at the plan's times (0.5 ... 3.0 s), with its
   box size and current heading.
2. Conflict: the ego box (the open-loop metric's 4.084 x 1.85 m, its centre 0.5 m ahead of the
   rear axle, the heading of the plan's segment into the waypoint) at waypoint k overlaps an
   agent box at the same time on the ego box's own axes, with ``MARGIN`` m to spare, and the
   agent is now ahead of the rear axle (braking does not help against a car from behind).
3. A plan with a conflict at first waypoint k* is retimed along its own path: constant
   deceleration from its initial speed (its first segment over 0.5 s) to a stop ``BUFFER`` m
   before waypoint k*-1's arc length (the rear axle's origin for k* = 1), no harder than
   ``MAX_DECEL``, and never ahead of the original plan at the same time. A plan without a
   conflict is returned unchanged, to the bit.

Every operation is elementwise or a fixed-size reduction, so the ONNX export traces it (the
check runs inside the graph when the config has it on).
"""

from __future__ import annotations

import torch

from prismad.metrics import EGO_CENTER_OFFSET, EGO_LENGTH, EGO_WIDTH

MARGIN = 0.25  # m of clearance the check asks for on both ego axes
BUFFER = 1.0  # m short of the last conflict-free waypoint where the retimed plan stops
MAX_DECEL = 8.0  # m/s^2, NeuroNCAP's vehicle limit
STEP_S = 0.5  # s between waypoints (docs/ARCHITECTURE.md §2)


def _directions(plan: torch.Tensor) -> torch.Tensor:
    """Unit heading [B, S, 2] of each waypoint's incoming segment (straight ahead when shorter
    than 1 mm)."""
    prev = torch.cat([torch.zeros_like(plan[:, :1]), plan[:, :-1]], 1)
    d = plan - prev
    n = d.norm(dim=-1, keepdim=True)
    ahead = torch.cat([torch.ones_like(d[..., :1]), torch.zeros_like(d[..., 1:])], -1)
    return torch.where(n > 1e-3, d / n.clamp(min=1e-3), ahead)


def plan_conflicts(plan, boxes, scores, motion, motion_scores, min_score: float,
                   steps: int | None = None) -> torch.Tensor:
    """[B, S] bool: waypoint k of ``plan`` [B, S, 2] meets a confident agent (module docstring).

    ``boxes`` [B, A, 10] (x, y, z, l, w, h, sin, cos, vx, vy), ``scores`` [B, A], ``motion``
    [B, A, M, T, 2] (ego frame, T >= S steps 0.5 s apart), ``motion_scores`` [B, A, M].
    ``steps``: only the first that many waypoints are checked (default: all)."""
    s = plan.shape[1]
    best = motion_scores.argmax(-1)  # [B, A]
    idx = best[:, :, None, None, None].expand(-1, -1, 1, motion.shape[3], 2)
    traj = motion.gather(2, idx)[:, :, 0, :s]  # [B, A, S, 2]
    e_dir = _directions(plan)  # [B, S, 2]
    e_perp = torch.stack([-e_dir[..., 1], e_dir[..., 0]], -1)
    centre = plan + EGO_CENTER_OFFSET * e_dir
    rel = traj - centre[:, None]  # [B, A, S, 2]
    dx = (rel * e_dir[:, None]).sum(-1)
    dy = (rel * e_perp[:, None]).sum(-1)
    a_dir = torch.stack([boxes[..., 7], boxes[..., 6]], -1)  # (cos, sin) [B, A, 2]
    a_dir = a_dir / a_dir.norm(dim=-1, keepdim=True).clamp(min=1e-6)
    cos_d = (a_dir[:, :, None] * e_dir[:, None]).sum(-1).abs()  # [B, A, S]
    sin_d = (a_dir[:, :, None] * e_perp[:, None]).sum(-1).abs()
    length, width = boxes[..., 3:4], boxes[..., 4:5]  # [B, A, 1]
    ex = 0.5 * (cos_d * length + sin_d * width)
    ey = 0.5 * (sin_d * length + cos_d * width)
    hit = (dx.abs() < 0.5 * EGO_LENGTH + ex + MARGIN) & (dy.abs() < 0.5 * EGO_WIDTH + ey + MARGIN)
    counted = (boxes[..., 0] > 0) & (scores >= min_score)  # ahead of the rear axle now
    hit = hit & counted[:, :, None]
    if steps is not None and steps < s:
        hit = hit & (torch.arange(s, device=plan.device) < steps)
    return hit.any(1)


def retime_to_stop(plan: torch.Tensor, stop_at: torch.Tensor) -> torch.Tensor:
    """``plan`` [B, S, 2] on its own path, braking at constant deceleration from its initial
    speed to a stop at arc length ``stop_at`` [B] (at most ``MAX_DECEL``), never ahead of the
    original timing."""
    s = plan.shape[1]
    pts = torch.cat([torch.zeros_like(plan[:, :1]), plan], 1)  # [B, S+1, 2] from the rear axle
    seg = pts[:, 1:] - pts[:, :-1]
    seg_len = seg.norm(dim=-1)  # [B, S]
    arc = torch.cumsum(seg_len, 1)  # arc length at each waypoint
    start = arc - seg_len  # at each segment's start
    v0 = seg_len[:, 0] / STEP_S
    decel = (v0 * v0 / (2.0 * stop_at.clamp(min=1e-3))).clamp(max=MAX_DECEL)
    t = STEP_S * torch.arange(1, s + 1, dtype=plan.dtype, device=plan.device)[None]  # [1, S]
    t_stop = v0 / decel.clamp(min=1e-6)
    tc = torch.minimum(t, t_stop[:, None])
    braked = v0[:, None] * tc - 0.5 * decel[:, None] * tc * tc  # [B, S]
    target = torch.minimum(braked, arc)
    # the point at arc length `target` on the polyline: every segment's covered fraction
    frac = ((target[:, :, None] - start[:, None]) / seg_len[:, None].clamp(min=1e-6)).clamp(0.0, 1.0)
    return (frac[..., None] * seg[:, None]).sum(2)  # [B, S, 2]


def collision_checked_plan(plan, boxes, scores, motion, motion_scores, min_score: float,
                           steps: int | None = None) -> torch.Tensor:
    """``plan`` [B, S, 2], retimed to stop short of its first conflict where it has one."""
    hit = plan_conflicts(plan, boxes, scores, motion, motion_scores, min_score, steps)  # [B, S]
    any_hit = hit.any(1)
    first = hit.to(torch.int64).argmax(1)  # the first conflicting waypoint (0 where none)
    seg_len = (plan - torch.cat([torch.zeros_like(plan[:, :1]), plan[:, :-1]], 1)).norm(dim=-1)
    arc_before = torch.cumsum(seg_len, 1) - seg_len  # arc length of waypoint k-1 (0 for k = 0)
    stop_at = (arc_before.gather(1, first[:, None])[:, 0] - BUFFER).clamp(min=0.0)
    return torch.where(any_hit[:, None, None], retime_to_stop(plan, stop_at), plan)


__all__ = ["plan_conflicts", "retime_to_stop", "collision_checked_plan", "MARGIN", "BUFFER", "MAX_DECEL"]
