"""Training losses (SparseDrive's recipe at our scale).

- detection: Hungarian matching per decoder layer (focal class cost + weighted box L1), focal
  classification over all anchors, L1 on matched boxes, BCE on box quality (centerness, yawness);
- map: the same with polyline L1 (either direction of a polyline is accepted);
- motion: winner-takes-all over modes on matched agents (displacements relative to the agent)
  + mode classification towards the winner;
- planning: the command's modes, winner-takes-all + classification; optionally (``plan_col``,
  off by default) a hinge on the clearance between the planned ego box and every GT agent box
  (VAD's ego-agent constraint, with the open-loop metric's boxes);
- ego status: L1 auxiliary regression.

Every term is returned separately so training can log it.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

from prismad.metrics import EGO_CENTER_OFFSET, EGO_LENGTH, EGO_WIDTH

# Box-L1 weights over the 11 anchor dims: position counts twice, vz not at all (SparseDrive).
BOX_WEIGHTS = torch.tensor([2.0, 2.0, 2.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0])


def box_weights(velocity_weight: float = 1.0) -> torch.Tensor:
    """:data:`BOX_WEIGHTS` with the BEV velocity (vx, vy) weighted ``velocity_weight``
    (``prismad train --velocity-weight``)."""
    w = BOX_WEIGHTS.clone()
    w[8:10] = float(velocity_weight)
    return w

# SparseDrive's weights, except that box, polyline and motion regression (summed metres per
# instance, the largest terms by far at our scale) are scaled down and planning up: in a first
# tiny run with SparseDrive's ratios the plan-mode classifier did not learn (val L2 2.2 m).
WEIGHTS = {
    "det_cls": 2.0, "det_box": 0.1, "det_quality": 0.5,
    "map_cls": 1.0, "map_line": 0.25,
    "motion_reg": 0.1, "motion_cls": 0.2,
    "plan_reg": 2.0, "plan_cls": 1.0, "ego_status": 0.2,
    # training-only perception supervision (prismad/train/perception_aux.py)
    "dn_cls": 2.0, "dn_box": 0.1, "dn_quality": 0.5, "dn_map_cls": 1.0, "dn_map_line": 0.25,
    "aux_heatmap": 1.0, "aux_depth": 1.0,
}


def sigmoid_focal_loss(logits, targets, alpha: float = 0.25, gamma: float = 2.0):
    """Summed focal loss; ``targets`` is a one-hot (or all-zero) float tensor like ``logits``."""
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    a_t = alpha * targets + (1 - alpha) * (1 - targets)
    return (a_t * (1 - p_t) ** gamma * ce).sum()


def _focal_class_cost(logits, labels, alpha=0.25, gamma=2.0):
    """[N, G] matching cost of predicting class ``labels[g]`` with anchor n (DETR-style)."""
    p = logits.sigmoid()[:, labels]
    neg = (1 - alpha) * p**gamma * -(1 - p + 1e-8).log()
    pos = alpha * (1 - p) ** gamma * -(p + 1e-8).log()
    return pos - neg


def hungarian(cost: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = linear_sum_assignment(cost.detach().cpu().numpy())
    return rows, cols


def _line_l1(pred, gt):
    """[N, G] mean per-point L1 between polylines, the better of gt's two directions."""
    fwd = (pred[:, None] - gt[None]).abs().mean((-1, -2))
    rev = (pred[:, None] - gt.flip(-2)[None]).abs().mean((-1, -2))
    return torch.minimum(fwd, rev)


def _oriented_gt(pred, gt):
    """gt polylines [K, P, 2] flipped where the reverse direction fits ``pred`` better."""
    fwd = (pred - gt).abs().mean((-1, -2))
    rev = (pred - gt.flip(-2)).abs().mean((-1, -2))
    return torch.where((rev < fwd)[:, None, None], gt.flip(-2), gt)


def labels_in_range(gt_boxes, gt_labels, range_xy: float, visible_px=None):
    """GT labels with boxes outside the detection range (|x| or |y| > range_xy) set to -1:
    they are not the head's to find, nor evaluated (docs/ARCHITECTURE.md). With
    ``visible_px`` (the pixels of each box seen in the six views), unobserved boxes (none) are
    set to -1 as well, as nuScenes trains and evaluates only boxes with a lidar or radar point
    (docs/ARCHITECTURE.md, "Observed boxes")."""
    keep = (gt_boxes[..., :2].abs() <= range_xy).all(-1)
    if visible_px is not None:
        keep = keep & (visible_px > 0)
    return torch.where(keep, gt_labels, torch.full_like(gt_labels, -1))


def _assign(cost: torch.Tensor, forced: torch.Tensor | None) -> tuple[np.ndarray, np.ndarray]:
    """Hungarian matching of the rows (queries) to the columns (GT) of ``cost`` [N, G], with
    ``forced`` [N] (column or -1) rows matched to their column first (each column once, the
    first row that claims it); the rest are matched among themselves."""
    if forced is None or not bool((forced >= 0).any()):
        return hungarian(cost)
    f = forced.cpu().numpy()
    rows_f, cols_f = [], []
    for q in np.flatnonzero(f >= 0):
        if f[q] not in cols_f:
            rows_f.append(int(q))
            cols_f.append(int(f[q]))
    free_r = np.setdiff1d(np.arange(cost.shape[0]), rows_f)
    free_c = np.setdiff1d(np.arange(cost.shape[1]), cols_f)
    sub = cost[torch.as_tensor(free_r, device=cost.device)][:, torch.as_tensor(free_c, device=cost.device)]
    r, c = hungarian(sub) if free_c.size else (np.zeros(0, int), np.zeros(0, int))
    rows = np.concatenate([np.asarray(rows_f, int), free_r[r]])
    cols = np.concatenate([np.asarray(cols_f, int), free_c[c]])
    return rows, cols


def track_targets(prev_ids: torch.Tensor, slot: torch.Tensor, gt_ids: torch.Tensor,
                  gt_labels: torch.Tensor) -> torch.Tensor:
    """The forced assignment of track-consistent matching (MOTR's rule for track queries):
    a query carried from bank slot ``s`` (``slot`` [B, N], -1 for new queries) whose instance
    was matched last frame to GT instance ``prev_ids[b, s]`` ([B, Nt], -1: none) is matched
    again to that instance when it is among this frame's targets (``gt_ids`` [B, G] with
    ``gt_labels`` [B, G] >= 0). Returns [B, N]: the GT row, or -1 (Hungarian decides)."""
    ids = torch.gather(prev_ids, 1, slot.clamp(min=0))
    ids = torch.where(slot >= 0, ids, torch.full_like(ids, -1))
    hit = (ids[:, :, None] == gt_ids[:, None, :]) & (ids[:, :, None] >= 0) & (gt_labels[:, None, :] >= 0)
    return torch.where(hit.any(-1), hit.float().argmax(-1), torch.full_like(ids, -1))


def bank_track_ids(assign: torch.Tensor, gt_ids: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """The GT instance id of each instance the bank keeps (``keep`` [B, Nt] query indices),
    from the final layer's ``assign`` [B, N] (GT row or -1): [B, Nt], -1 for unmatched."""
    ids = torch.gather(gt_ids, 1, assign.clamp(min=0))
    ids = torch.where(assign >= 0, ids, torch.full_like(ids, -1))
    return torch.gather(ids, 1, keep)


def detection_loss(layers, gt_boxes, gt_labels, weights: torch.Tensor | None = None,
                   forced: torch.Tensor | None = None, gate: float | None = None) -> tuple[dict, torch.Tensor]:
    """layers: [(logits [B,N,C], anchor [B,N,11], quality [B,N,2] or None)] per decoder layer;
    ``weights``: the box L1's per-dimension weights (default :data:`BOX_WEIGHTS`), in the
    matching cost as in the loss; ``forced`` [B, N] (GT row or -1, :func:`track_targets`):
    queries matched to those GT before the Hungarian matching of the rest, in every layer but
    the first (whose queries are the learned anchors alone, before the carried instances join);
    with ``gate`` (m), only where the layer's box centre is within that BEV distance of the GT
    box (a track further away counts as lost: Hungarian decides).

    Returns the loss terms and the final layer's assignment [B, N] (gt index or -1).
    """
    b, n = layers[-1][0].shape[:2]
    w = (BOX_WEIGHTS if weights is None else weights).to(gt_boxes.device)
    total = {"det_cls": 0.0, "det_box": 0.0, "det_quality": 0.0}
    num_gt = max(int((gt_labels >= 0).sum()), 1)
    assign = torch.full((b, n), -1, dtype=torch.long, device=gt_boxes.device)
    for li, (logits, anchor, quality) in enumerate(layers):
        targets = torch.zeros_like(logits)
        box_l, q_l = logits.new_zeros(()), logits.new_zeros(())
        for i in range(b):
            valid = gt_labels[i] >= 0
            g_box, g_lab = gt_boxes[i][valid], gt_labels[i][valid]
            if g_lab.numel() == 0:
                continue
            with torch.no_grad():
                cost = 2.0 * _focal_class_cost(logits[i], g_lab) + \
                    0.25 * ((anchor[i][:, None] - g_box[None]).abs() * w).sum(-1)
            f_i = None
            if forced is not None and li > 0:  # GT row -> its column among the valid ones
                col = torch.cumsum(valid.long(), 0) - 1
                f = forced[i]
                ok = (f >= 0) & valid[f.clamp(min=0)]
                if gate is not None:
                    near = (anchor[i, :, :2] - gt_boxes[i, f.clamp(min=0), :2]).norm(dim=-1) <= gate
                    ok = ok & near
                f_i = torch.where(ok, col[f.clamp(min=0)], torch.full_like(f, -1))
            r, c = _assign(cost, f_i)
            r_t, c_t = torch.as_tensor(r, device=logits.device), torch.as_tensor(c, device=logits.device)
            targets[i, r_t, g_lab[c_t]] = 1.0
            diff = (anchor[i, r_t] - g_box[c_t]).abs() * w
            box_l = box_l + diff.sum()
            if quality is not None:
                centre = torch.exp(-(anchor[i, r_t, :3] - g_box[c_t, :3]).norm(dim=-1))
                yaw_ok = ((anchor[i, r_t, 6:8] * g_box[c_t, 6:8]).sum(-1) > 0).float()
                q_l = q_l + F.binary_cross_entropy_with_logits(
                    quality[i, r_t], torch.stack([centre.detach(), yaw_ok], -1), reduction="sum")
            if li == len(layers) - 1:
                assign[i, r_t] = torch.nonzero(valid).squeeze(1)[c_t]
        total["det_cls"] = total["det_cls"] + sigmoid_focal_loss(logits, targets) / num_gt
        total["det_box"] = total["det_box"] + box_l / num_gt
        total["det_quality"] = total["det_quality"] + q_l / num_gt
    return total, assign


def map_loss(layers, gt_lines, gt_labels) -> dict:
    """layers: [(logits [B,M,3], anchor [B,M,P*2], None)]; gt_lines [B,G,P,2], labels -1 pad."""
    b, m = layers[-1][0].shape[:2]
    total = {"map_cls": 0.0, "map_line": 0.0}
    num_gt = max(int((gt_labels >= 0).sum()), 1)
    for logits, anchor, _ in layers:
        pts = anchor.view(b, m, -1, 2)
        targets = torch.zeros_like(logits)
        line_l = logits.new_zeros(())
        for i in range(b):
            valid = gt_labels[i] >= 0
            g_line, g_lab = gt_lines[i][valid], gt_labels[i][valid]
            if g_lab.numel() == 0:
                continue
            with torch.no_grad():
                cost = _focal_class_cost(logits[i], g_lab) + 0.5 * _line_l1(pts[i], g_line)
            r, c = hungarian(cost)
            r_t, c_t = torch.as_tensor(r, device=logits.device), torch.as_tensor(c, device=logits.device)
            targets[i, r_t, g_lab[c_t]] = 1.0
            gt = _oriented_gt(pts[i, r_t].detach(), g_line[c_t])
            line_l = line_l + (pts[i, r_t] - gt).abs().mean((-1, -2)).sum()
        total["map_cls"] = total["map_cls"] + sigmoid_focal_loss(logits, targets) / num_gt
        total["map_line"] = total["map_line"] + line_l / num_gt
    return total


def winner_takes_all(pred, gt, mask):
    """pred [..., M, S, 2], gt [..., S, 2], mask [..., S] -> (best mode [...], L1 of it [...]).

    The winner minimises the masked mean L2 distance over steps.
    """
    m = mask.float()
    dist = (pred - gt[..., None, :, :]).norm(dim=-1)  # [..., M, S]
    denom = m.sum(-1).clamp(min=1.0)[..., None]
    ade = (dist * m[..., None, :]).sum(-1) / denom
    best = ade.argmin(-1)
    chosen = torch.gather(pred, -3, best[..., None, None, None].expand(*best.shape, 1, *pred.shape[-2:])).squeeze(-3)
    l1 = ((chosen - gt).abs().sum(-1) * m).sum(-1) / m.sum(-1).clamp(min=1.0)
    return best, l1


def _mode_cls(scores, best, probs: bool):
    if probs:  # fused outputs are probabilities already
        return F.nll_loss(scores.clamp(min=1e-9).log().flatten(0, -2), best.flatten(), reduction="none")
    return F.cross_entropy(scores.flatten(0, -2), best.flatten(), reduction="none")


def motion_loss(motion, motion_score, agent_index, agent_center, det_assign, gt_future, gt_future_mask,
                gt_boxes, probs: bool = False) -> dict:
    """motion [B,A,M,S,2] (ego frame), agent_index [B,A] into the detection instances,
    det_assign [B,N] (gt index or -1), gt_future [B,G,S,2] ego-frame positions."""
    gidx = torch.gather(det_assign, 1, agent_index)  # [B, A]
    matched = gidx >= 0
    if not bool(matched.any()):
        zero = motion.sum() * 0.0
        return {"motion_reg": zero, "motion_cls": zero}
    safe = gidx.clamp(min=0)
    fut = torch.gather(gt_future, 1, safe[..., None, None].expand(*safe.shape, *gt_future.shape[-2:]))
    fmask = torch.gather(gt_future_mask, 1, safe[..., None].expand(*safe.shape, gt_future_mask.shape[-1]))
    gt_centre = torch.gather(gt_boxes[..., :2], 1, safe[..., None].expand(*safe.shape, 2))
    rel_pred = motion - agent_center[:, :, None, None]
    rel_gt = fut - gt_centre[:, :, None]
    fmask = fmask.bool() & matched[..., None]
    has = fmask.any(-1)
    best, l1 = winner_takes_all(rel_pred, rel_gt, fmask)
    cls = _mode_cls(motion_score, best, probs).view_as(best)
    n = has.float().sum().clamp(min=1.0)
    return {"motion_reg": (l1 * has).sum() / n, "motion_cls": (cls * has).sum() / n}


def plan_loss(plan, plan_score, command, gt_future, gt_mask, probs: bool = False) -> dict:
    """plan [B,C,M,S,2] for every command, scores [B,C,M]; only the given command's modes learn."""
    rows = torch.arange(plan.shape[0], device=plan.device)
    modes, scores = plan[rows, command], plan_score[rows, command]
    mask = gt_mask.bool()
    has = mask.any(-1)
    best, l1 = winner_takes_all(modes, gt_future, mask)
    cls = _mode_cls(scores, best, probs)
    n = has.float().sum().clamp(min=1.0)
    return {"plan_reg": (l1 * has).sum() / n, "plan_cls": (cls * has).sum() / n}


def _headings(traj: torch.Tensor) -> torch.Tensor:
    """Unit heading vectors (..., T, 2) of waypoints (..., T, 2), as
    :func:`prismad.geometry.yaw_from_trajectory` defines the heading (central differences with
    the origin prepended, the last step's backward difference, straight ahead for a trajectory
    that moves less than 0.5 m), without gradient."""
    traj = traj.detach()
    full = torch.cat([torch.zeros_like(traj[..., :1, :]), traj], -2)
    nxt = torch.cat([full[..., 2:, :], full[..., -1:, :]], -2)
    delta = nxt - full[..., :-1, :]
    delta[..., -1, :] = full[..., -1, :] - full[..., -2, :]
    norm = delta.norm(dim=-1, keepdim=True)
    ahead = torch.zeros_like(delta)
    ahead[..., 0] = 1.0
    still = (traj[..., -1, :] - traj[..., 0, :]).norm(dim=-1) < 0.5
    unit = torch.where(norm > 1e-6, delta / norm.clamp(min=1e-6), ahead)
    return torch.where(still[..., None, None], ahead, unit)


def box_clearance(ego_xy: torch.Tensor, ego_dir: torch.Tensor, agent_xy: torch.Tensor,
                  agent_dir: torch.Tensor, agent_size: torch.Tensor) -> torch.Tensor:
    """Signed clearance (metres) between the ego box at rear-axle waypoints ``ego_xy`` (..., 2)
    heading ``ego_dir`` (unit, ..., 2) and agent boxes centred at ``agent_xy`` heading
    ``agent_dir`` with (length, width) ``agent_size``, all broadcastable: the largest gap
    between the boxes' projections over the four separating axes (> 0: apart, <= 0: they
    overlap, by that much along the axis that separates them soonest). The separating-axis
    test of :func:`prismad.geometry.boxes_intersect`, as a distance."""
    centre = ego_xy + EGO_CENTER_OFFSET * ego_dir
    e_u, a_u = ego_dir, agent_dir
    e_v = torch.stack([-e_u[..., 1], e_u[..., 0]], -1)
    a_v = torch.stack([-a_u[..., 1], a_u[..., 0]], -1)
    offset = agent_xy - centre

    def dot(a, b):
        return (a * b).sum(-1)

    gaps = []
    for axis in (e_u, e_v, a_u, a_v):
        r_ego = 0.5 * EGO_LENGTH * dot(e_u, axis).abs() + 0.5 * EGO_WIDTH * dot(e_v, axis).abs()
        r_agent = (0.5 * agent_size[..., 0] * dot(a_u, axis).abs()
                   + 0.5 * agent_size[..., 1] * dot(a_v, axis).abs())
        gaps.append(dot(offset, axis).abs() - r_ego - r_agent)
    return torch.stack(gaps, -1).amax(-1)


def plan_collision_loss(plan, command, gt_future, gt_mask, agent_future, agent_future_mask,
                        gt_boxes, gt_labels, margin: float = 0.5, agent_future_yaw=None) -> dict:
    """VAD-style ego-agent constraint on the command's plan modes ``plan`` [B,C,M,S,2]: for every
    GT agent valid at step t, ``relu(min(margin, c_gt) - c_plan)`` with ``c`` the box clearance
    (:func:`box_clearance`) of the plan and of the GT trajectory, so a plan need not be clearer
    than the driver was; pairs the GT trajectory itself collides with are left out, as the
    metric leaves them out. Summed over agents and steps, averaged over modes and over the
    frames whose GT future is complete. Agent headings: ``agent_future_yaw`` [B,A,>=S] when
    given, else each box's current yaw."""
    rows = torch.arange(plan.shape[0], device=plan.device)
    modes = plan[rows, command]  # [B, M, S, 2]
    steps = modes.shape[-2]
    counted = gt_mask.bool().all(-1)  # [B]
    valid = agent_future_mask[:, :, :steps].bool() & (gt_labels >= 0)[..., None]  # [B, A, S]
    a_xy = agent_future[:, :, :steps]  # [B, A, S, 2]
    if agent_future_yaw is not None:
        yaw = agent_future_yaw[:, :, :steps]
        a_dir = torch.stack([yaw.cos(), yaw.sin()], -1)
    else:
        a_dir = F.normalize(gt_boxes[..., [7, 6]], dim=-1)[:, :, None].expand_as(a_xy)
    a_size = gt_boxes[..., 3:5].exp()[:, :, None].expand_as(a_xy)
    with torch.no_grad():
        gt_xy = gt_future[:, None]  # [B, 1, S, 2]
        c_gt = box_clearance(gt_xy, _headings(gt_future)[:, None], a_xy, a_dir, a_size)  # [B, A, S]
        keep = valid & (c_gt > 0) & counted[:, None, None]
        target = c_gt.clamp(max=margin)
    m_xy = modes[:, :, None]  # [B, M, 1, S, 2]
    c_plan = box_clearance(m_xy, _headings(modes)[:, :, None], a_xy[:, None], a_dir[:, None],
                           a_size[:, None])  # [B, M, A, S]
    hinge = F.relu(target[:, None] - c_plan) * keep[:, None]
    n = counted.float().sum().clamp(min=1.0)
    return {"plan_col": hinge.sum((-1, -2)).mean(-1).sum() / n}


def status_loss(pred, gt) -> dict:
    return {"ego_status": (pred - gt).abs().mean()}


def weighted_total(terms: dict) -> torch.Tensor:
    return sum(WEIGHTS.get(k.split("/")[-1], 1.0) * v for k, v in terms.items())
