"""Training-only supervision that makes the sparse perception converge at CPU scale.

Two aids from the field, neither used at inference nor exported (docs/ARCHITECTURE.md,
"Perception training"):

- **Query denoising** (DN-DETR; Sparse4Dv3 / SparseDrive's temporal instance denoising without
  the temporal part): noisy copies of the ground-truth boxes (and map polylines) are refined by
  the same decoder layers, in a pass of their own (:meth:`SparseHead.denoise`), and supervised
  against the box they came from, no matching needed. *Positive* copies carry small noise and
  learn class and box; *negative* copies are pushed further away and learn to score as
  background, which teaches the head to suppress duplicates. Hungarian matching on the learned
  anchors alone gives each decoder layer only a handful of matched queries per frame and
  converges slowly; the copies give every layer dense, stable targets from the first step.
- **Dense image supervision** (in the manner of SparseDrive's depth branch, which it trains
  from lidar; our ground truth gives it exactly): a small convolutional head on the finest
  feature level predicts, per camera and cell, a class heatmap of the projected box centres
  (CenterNet's penalty-reduced focal loss) and the log depth of the centre that falls in the
  cell. It teaches the image features where objects are and how far, which the sparse
  queries then sample.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from prismad.config import ModelConfig
from prismad.train.losses import BOX_WEIGHTS, _oriented_gt, sigmoid_focal_loss

DN_BOXES = 32  # ground-truth boxes per frame that get denoising copies (nearest first)
DN_LINES = 16  # map polylines per frame that get denoising copies


# -- query denoising ---------------------------------------------------------------------------
def box_denoising_queries(gt_boxes, gt_labels, range_xy: float, generator: torch.Generator | None = None,
                          max_gt: int = DN_BOXES, lag: float = 0.0, dt=None):
    """Positive and negative noisy copies of each frame's first ``max_gt`` valid GT boxes.

    gt_boxes [B, G, 11] in the anchor encoding, gt_labels [B, G] (-1 pad). Returns
    ``anchor`` [B, 2K, 11], ``gt_index`` [B, 2K] (-1: no query), ``positive`` [B, 2K] bool.
    Positives move by up to 0.5 m + a quarter of the box's length/width, their log-sizes by
    +-0.2 and their yaw by +-0.3 rad; negatives move 2-4 m (+ half the box size) in a random
    direction, so they never lie within the 2 m matching distance of their box. Velocities
    start at zero, as the learned anchors' do.

    ``lag`` > 0: that share of the positives are *lagged* copies instead, shaped like an
    instance carried from the previous frame whose velocity was wrong
    (:func:`lagged_copies`); ``dt`` [B] the frame interval in seconds (rows with 0, a scene's
    first frame, use :data:`LAG_DT`). With ``lag`` 0 the draws, and so the copies, are the
    same as without the argument.
    """
    b, g, _ = gt_boxes.shape
    dev = gt_boxes.device
    valid = (gt_labels >= 0) & (gt_boxes[..., :2].abs() <= range_xy).all(-1)
    # the first max_gt valid boxes of each row (rows are sorted nearest first)
    order, idx, k = _first_valid(valid, max_gt)
    base = torch.gather(gt_boxes, 1, order[..., None].expand(b, k, gt_boxes.shape[-1]))

    def rand(*shape):
        return torch.rand(*shape, generator=generator, device=dev) if generator is not None \
            else torch.rand(*shape, device=dev)

    size = base[..., 3:5].exp()
    pos = base.clone()
    pos[..., 0:2] = pos[..., 0:2] + (rand(b, k, 2) * 2 - 1) * (0.5 + 0.25 * size)
    pos[..., 2] = pos[..., 2] + (rand(b, k) * 2 - 1) * 0.3
    pos[..., 3:6] = pos[..., 3:6] + (rand(b, k, 3) * 2 - 1) * 0.2
    dyaw = (rand(b, k) * 2 - 1) * 0.3
    pos[..., 6:8] = _rotate_sincos(base[..., 6:8], dyaw)
    neg = pos.clone()
    phi = rand(b, k) * 2 * math.pi
    dist = 2.0 + 2.0 * rand(b, k) + 0.5 * size.amax(-1)
    neg[..., 0] = base[..., 0] + dist * torch.cos(phi)
    neg[..., 1] = base[..., 1] + dist * torch.sin(phi)
    anchor = torch.cat([pos, neg], 1)
    anchor[..., 8:11] = 0.0
    if lag > 0:
        lagged = lagged_copies(base, dt, rand)
        pick = rand(b, k) < lag
        anchor[:, :k] = torch.where(pick[..., None], lagged, anchor[:, :k])
    gt_index = torch.cat([idx, idx], 1)
    positive = torch.cat([idx >= 0, torch.zeros_like(idx, dtype=torch.bool)], 1)
    return anchor.detach(), gt_index, positive


# the frame interval a lagged copy assumes where a row has none (the synthetic world's 2 Hz)
LAG_DT = 0.5
# lagged copies: the carried velocity is the true one times U(LAG_SCALE), plus N(0, LAG_VEL_SIGMA)
# per axis; the centre then misses the box by what that wrong velocity did over dt, plus a
# small localisation error of up to LAG_POS_NOISE m per axis
LAG_SCALE = (0.1, 1.2)
LAG_VEL_SIGMA = 0.5
LAG_POS_NOISE = 0.3


def lagged_copies(base, dt, rand):
    """Denoising copies shaped like carried instances (the temporal part of Sparse4Dv3's
    temporal instance denoising, without carrying queries between frames): a box tracked into
    this frame moves by its *estimated* velocity ``v_a`` (:func:`~prismad.model.perception.warp_boxes`),
    so when ``v_a`` is wrong its centre lags the box by ``(v - v_a) * dt``. Each copy gets
    ``v_a = s * v + noise`` (s ~ U(:data:`LAG_SCALE`), noise ~ N(0, :data:`LAG_VEL_SIGMA`)
    per axis), its centre at ``centre - (v - v_a) * dt`` plus up to :data:`LAG_POS_NOISE` m
    per axis, size and yaw as the box's. Supervised against the box, it teaches the head what
    the learned anchors (velocity 0, anywhere) cannot: that a carried instance's offset from
    its box is its velocity error. base [B, K, 11] GT boxes; dt [B] seconds or None."""
    b, k, _ = base.shape
    dev = base.device
    if dt is None:
        step = torch.full((b,), LAG_DT, device=dev)
    else:
        step = torch.where(dt > 0, dt.to(base.dtype), torch.full_like(dt, LAG_DT, dtype=base.dtype))
    v = base[..., 8:10]
    lo, hi = LAG_SCALE
    s = lo + (hi - lo) * rand(b, k, 1)
    # Gaussian noise by Box-Muller from ``rand``, so every draw comes from the one seeded stream
    u1, u2 = rand(b, k, 2).clamp(min=1e-7), rand(b, k, 2)
    noise = torch.sqrt(-2.0 * torch.log(u1)) * torch.cos(2 * math.pi * u2) * LAG_VEL_SIGMA
    va = s * v + noise
    out = base.clone()
    out[..., 0:2] = base[..., 0:2] - (v - va) * step[:, None, None] \
        + (rand(b, k, 2) * 2 - 1) * LAG_POS_NOISE
    out[..., 8:10] = va
    out[..., 10] = 0.0
    return out


def line_denoising_queries(gt_lines, gt_labels, generator: torch.Generator | None = None,
                           max_gt: int = DN_LINES):
    """Noisy copies of each frame's first ``max_gt`` map polylines (gt_lines [B, G, P, 2]).

    Positives: the whole polyline shifted by up to 1 m and every point by up to 0.3 m more;
    negatives: shifted 3-5 m in a random direction. Returns ``anchor`` [B, 2K, P*2],
    ``gt_index`` [B, 2K] (-1: none), ``positive`` [B, 2K]."""
    b, g, p, _ = gt_lines.shape
    dev = gt_lines.device
    valid = gt_labels >= 0
    order, idx, k = _first_valid(valid, max_gt)
    base = torch.gather(gt_lines, 1, order[..., None, None].expand(b, k, p, 2))

    def rand(*shape):
        return torch.rand(*shape, generator=generator, device=dev) if generator is not None \
            else torch.rand(*shape, device=dev)

    pos = base + (rand(b, k, 1, 2) * 2 - 1) * 1.0 + (rand(b, k, p, 2) * 2 - 1) * 0.3
    phi = rand(b, k, 1) * 2 * math.pi
    dist = 3.0 + 2.0 * rand(b, k, 1)
    neg = base + torch.stack([dist * torch.cos(phi), dist * torch.sin(phi)], -1)
    anchor = torch.cat([pos, neg], 1).reshape(b, 2 * k, p * 2)
    gt_index = torch.cat([idx, idx], 1)
    positive = torch.cat([idx >= 0, torch.zeros_like(idx, dtype=torch.bool)], 1)
    return anchor.detach(), gt_index, positive


def _first_valid(valid, max_gt: int):
    """Per row, the indices of the first ``K`` valid entries (K = the most any row has, at
    most ``max_gt``, at least 1), -1 where a row has fewer: queries are only made for what
    exists. Returns (gather index, GT index or -1, K)."""
    k = int(min(max(int(valid.sum(1).max()) if valid.numel() else 0, 1), max_gt, valid.shape[1]))
    order = torch.argsort((~valid).to(torch.int8), dim=1, stable=True)[:, :k]
    idx = torch.where(torch.gather(valid, 1, order), order, torch.full_like(order, -1))
    return order, idx, k


def _rotate_sincos(sincos, dyaw):
    s, c = sincos[..., 0], sincos[..., 1]
    ds, dc = torch.sin(dyaw), torch.cos(dyaw)
    return torch.stack([s * dc + c * ds, c * dc - s * ds], -1)


def box_denoising_loss(layers, gt_index, positive, gt_boxes, gt_labels, weights=None) -> dict:
    """Focal classification (positives -> their class, negatives -> background), box L1 and
    quality on positives, every decoder layer; normalised by the number of positives.
    ``weights``: the box L1's per-dimension weights (default ``BOX_WEIGHTS``)."""
    w = (BOX_WEIGHTS if weights is None else weights).to(gt_boxes.device)
    real = gt_index >= 0
    n_pos = max(int(positive.sum()), 1)
    safe = gt_index.clamp(min=0)
    tgt_box = torch.gather(gt_boxes, 1, safe[..., None].expand(*safe.shape, gt_boxes.shape[-1]))
    tgt_lab = torch.gather(gt_labels, 1, safe)
    out = {"dn_cls": 0.0, "dn_box": 0.0, "dn_quality": 0.0}
    for logits, anchor, quality in layers:
        targets = torch.zeros_like(logits)
        targets[positive] = F.one_hot(tgt_lab[positive].clamp(min=0), logits.shape[-1]).to(logits.dtype)
        cls = sigmoid_focal_loss(logits[real], targets[real])
        diff = ((anchor - tgt_box).abs() * w).sum(-1)
        box = (diff * positive).sum()
        q = logits.new_zeros(())
        if quality is not None and bool(positive.any()):
            a, t = anchor[positive], tgt_box[positive]
            centre = torch.exp(-(a[:, :3] - t[:, :3]).norm(dim=-1))
            yaw_ok = ((a[:, 6:8] * t[:, 6:8]).sum(-1) > 0).float()
            q = F.binary_cross_entropy_with_logits(quality[positive], torch.stack([centre.detach(), yaw_ok], -1),
                                                   reduction="sum")
        out["dn_cls"] = out["dn_cls"] + cls / n_pos
        out["dn_box"] = out["dn_box"] + box / n_pos
        out["dn_quality"] = out["dn_quality"] + q / n_pos
    return out


def line_denoising_loss(layers, gt_index, positive, gt_lines, gt_labels) -> dict:
    real = gt_index >= 0
    n_pos = max(int(positive.sum()), 1)
    safe = gt_index.clamp(min=0)
    b, q = safe.shape
    p = gt_lines.shape[2]
    tgt = torch.gather(gt_lines, 1, safe[..., None, None].expand(b, q, p, 2))
    tgt_lab = torch.gather(gt_labels, 1, safe)
    out = {"dn_map_cls": 0.0, "dn_map_line": 0.0}
    for logits, anchor, _ in layers:
        targets = torch.zeros_like(logits)
        targets[positive] = F.one_hot(tgt_lab[positive].clamp(min=0), logits.shape[-1]).to(logits.dtype)
        cls = sigmoid_focal_loss(logits[real], targets[real])
        line = logits.new_zeros(())
        if bool(positive.any()):
            pts = anchor.view(b, q, p, 2)[positive]
            gt = _oriented_gt(pts.detach(), tgt[positive])
            line = (pts - gt).abs().mean((-1, -2)).sum()
        out["dn_map_cls"] = out["dn_map_cls"] + cls / n_pos
        out["dn_map_line"] = out["dn_map_line"] + line / n_pos
    return out


# -- dense image supervision ---------------------------------------------------------------------
class DenseAuxHead(nn.Module):
    """Per camera and cell of the finest feature level: class heatmap logits of projected box
    centres, and the log depth of a centre in the cell."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c = cfg.neck.out_channels
        self.num_classes = cfg.num_det_classes
        self.body = nn.Sequential(nn.Conv2d(c, c, 3, padding=1), nn.ReLU(inplace=True))
        self.heatmap = nn.Conv2d(c, self.num_classes, 1)
        self.depth = nn.Conv2d(c, 1, 1)
        nn.init.constant_(self.heatmap.bias, -2.19)  # CenterNet's prior of 0.1

    def forward(self, fmap):
        """fmap [B, Ncam, C, h, w] -> heatmap logits [B, Ncam, K, h, w], log depth [B, Ncam, h, w]."""
        b, n, c, h, w = fmap.shape
        x = self.body(fmap.reshape(b * n, c, h, w))
        return (self.heatmap(x).view(b, n, self.num_classes, h, w), self.depth(x).view(b, n, h, w))


def dense_aux_targets(gt_boxes, gt_labels, ego2img, fmap_hw, image_wh, num_classes: int,
                      max_depth: float = 60.0, sigma: float = 1.0):
    """Heatmap [B, Ncam, K, h, w] (Gaussian bumps at the projected box centres, max over
    boxes), log-depth target [B, Ncam, h, w] and its mask (the cell holding a centre; the
    nearest centre wins)."""
    keep, _, _ = _first_valid(gt_labels >= 0, gt_labels.shape[1])  # drop padding columns
    gt_boxes = torch.gather(gt_boxes, 1, keep[..., None].expand(*keep.shape, gt_boxes.shape[-1]))
    gt_labels = torch.gather(gt_labels, 1, keep)
    b, g, _ = gt_boxes.shape
    ncam = ego2img.shape[1]
    h, w = fmap_hw
    w_img, h_img = image_wh
    valid = gt_labels >= 0
    pts = torch.cat([gt_boxes[..., 0:3], torch.ones_like(gt_boxes[..., :1])], -1)  # [B, G, 4]
    cam = torch.einsum("bcij,bgj->bcgi", ego2img, pts)
    depth = cam[..., 2]
    uv = cam[..., :2] / depth.clamp(min=1e-3)[..., None]
    cx = uv[..., 0] / w_img * w  # in cells
    cy = uv[..., 1] / h_img * h
    inside = valid[:, None] & (depth > 0.5) & (depth < max_depth) & (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
    gx = torch.arange(w, device=gt_boxes.device, dtype=gt_boxes.dtype) + 0.5
    gy = torch.arange(h, device=gt_boxes.device, dtype=gt_boxes.dtype) + 0.5
    d2 = (gx[None, None, None, None, :] - cx[..., None, None]) ** 2 + \
         (gy[None, None, None, :, None] - cy[..., None, None]) ** 2  # [B, C, G, h, w]
    bump = torch.exp(-d2 / (2 * sigma**2)) * inside[..., None, None]
    onehot = F.one_hot(gt_labels.clamp(min=0), num_classes).to(bump.dtype) * valid[..., None]  # [B, G, K]
    heat = torch.einsum("bcghw,bgk->bcgkhw", bump, onehot).amax(2) if g else bump.new_zeros(b, ncam, num_classes, h, w)
    # exact centre cells: 1 at the peak so the focal loss has positives
    ix, iy = cx.floor().long().clamp(0, w - 1), cy.floor().long().clamp(0, h - 1)
    cell = iy * w + ix  # [B, C, G]
    big = torch.full_like(depth, float("inf"))
    dsel = torch.where(inside, depth, big)
    depth_t = torch.full((b, ncam, h * w), float("inf"), dtype=depth.dtype, device=depth.device)
    depth_t = depth_t.scatter_reduce(2, cell, dsel, reduce="amin")
    mask = torch.isfinite(depth_t)
    log_depth = torch.where(mask, depth_t.clamp(min=0.5).log(), torch.zeros_like(depth_t))
    peak = torch.zeros(b, ncam, num_classes, h * w, dtype=heat.dtype, device=heat.device)
    lab = gt_labels.clamp(min=0)[:, None].expand(b, ncam, g)
    flat = lab * (h * w) + cell
    peak.view(b, ncam, -1).scatter_reduce_(2, flat, inside.to(peak.dtype), reduce="amax")
    heat = torch.maximum(heat, peak.view(b, ncam, num_classes, h, w))
    return heat, log_depth.view(b, ncam, h, w), mask.view(b, ncam, h, w)


def dense_aux_loss(heat_logits, depth_pred, heat_t, depth_t, depth_mask) -> dict:
    """CenterNet focal loss on the heatmap (alpha 2, beta 4), L1 on log depth at centre cells."""
    p = heat_logits.sigmoid().clamp(1e-4, 1 - 1e-4)
    pos = heat_t >= 1.0 - 1e-6
    n_pos = max(int(pos.sum()), 1)
    pos_l = (torch.log(p) * (1 - p) ** 2)[pos].sum()
    neg_l = (torch.log(1 - p) * p**2 * (1 - heat_t) ** 4)[~pos].sum()
    heat = -(pos_l + neg_l) / n_pos
    m = depth_mask
    depth = ((depth_pred - depth_t).abs() * m).sum() / m.sum().clamp(min=1)
    return {"aux_heatmap": heat, "aux_depth": depth}
