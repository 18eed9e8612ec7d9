"""Detection and online-mapping quality in brief: average precision by distance thresholds.

- detection: nuScenes-style matching by BEV centre distance, per class, thresholds 0.5 / 1 / 2 /
  4 m; mAP = mean over classes (with GT in the split) and thresholds;
- map: MapTR-style matching by symmetric Chamfer distance between polylines (both resampled to
  the same points), per class, thresholds 0.5 / 1.0 / 1.5 m;
- velocity: nuScenes' average velocity error (AVE, m/s) in brief: the mean BEV velocity error
  of the detections matched at the 2 m threshold with a score of at least 0.3, per class with
  a velocity (barriers and traffic cones have none, as in nuScenes), mAVE their mean; beside
  it the mean predicted and GT speed of the matches whose GT moves (>= 0.5 m/s), which a
  collapsed velocity head shows at once.

Predictions are matched greedily in order of decreasing score to the nearest unmatched GT of
the same class within the threshold (one GT per prediction, one prediction per GT). AP is the
area under the precision-recall curve with precision made monotone (all points, VOC 2010+).
"""

from __future__ import annotations

import numpy as np

DET_THRESHOLDS = (0.5, 1.0, 2.0, 4.0)
MAP_THRESHOLDS = (0.5, 1.0, 1.5)


def average_precision(scores: np.ndarray, matched: np.ndarray, num_gt: int) -> float:
    """AP of predictions with ``scores`` of which ``matched`` are true positives, ``num_gt`` GT."""
    if num_gt == 0:
        return float("nan")
    if len(scores) == 0:
        return 0.0
    order = np.argsort(-np.asarray(scores), kind="stable")
    tp = np.asarray(matched, bool)[order].astype(np.float64)
    ctp, cfp = np.cumsum(tp), np.cumsum(1.0 - tp)
    recall = ctp / num_gt
    precision = ctp / np.maximum(ctp + cfp, 1e-12)
    # monotone envelope, then the area over the recall steps
    mrec = np.concatenate([[0.0], recall])
    mpre = np.concatenate([[0.0], precision])
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    return float(np.sum((mrec[1:] - mrec[:-1]) * mpre[1:]))


def _greedy_pairs(dist: np.ndarray, scores: np.ndarray, threshold: float) -> np.ndarray:
    """dist [P, G] -> the GT matched to each prediction (-1: none; in the original order)."""
    match = np.full(dist.shape[0], -1, np.int64)
    if dist.shape[1] == 0:
        return match
    taken = np.zeros(dist.shape[1], bool)
    for p in np.argsort(-scores, kind="stable"):
        d = np.where(taken, np.inf, dist[p])
        g = int(np.argmin(d))
        if d[g] <= threshold:
            taken[g] = True
            match[p] = g
    return match


def _greedy_match(dist: np.ndarray, scores: np.ndarray, threshold: float) -> np.ndarray:
    """dist [P, G] -> true-positive flag per prediction (in the original order)."""
    return _greedy_pairs(dist, scores, threshold) >= 0


def _mean_ap(frames: list[dict], num_classes: int, thresholds, distance) -> dict:
    """frames: dicts with pred (geometry), pred_label, pred_score, gt, gt_label."""
    per_class = {}
    for c in range(num_classes):
        num_gt = int(sum((f["gt_label"] == c).sum() for f in frames))
        if num_gt == 0:
            continue
        # per frame with predictions of the class: their scores and distances to its GT
        # (computed once, shared by every threshold)
        pairs = []
        for f in frames:
            p, g = f["pred_label"] == c, f["gt_label"] == c
            if p.any():
                pairs.append((f["pred_score"][p], distance(f["pred"][p], f["gt"][g])))
        scores = np.concatenate([s for s, _ in pairs]) if pairs else np.zeros(0)
        aps = []
        for t in thresholds:
            tps = np.concatenate([_greedy_match(d, s, t) for s, d in pairs]) if pairs else np.zeros(0, bool)
            aps.append(average_precision(scores, tps, num_gt))
        per_class[c] = {"ap": float(np.mean(aps)), "ap_by_threshold": [round(a, 4) for a in aps], "num_gt": num_gt}
    m = float(np.mean([v["ap"] for v in per_class.values()])) if per_class else float("nan")
    return {"map": round(m, 4), "thresholds_m": list(thresholds), "per_class": per_class}


def centre_distance(pred_xy: np.ndarray, gt_xy: np.ndarray) -> np.ndarray:
    return np.linalg.norm(pred_xy[:, None, :2] - gt_xy[None, :, :2], axis=-1)


def chamfer_distance(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """[P, N, 2] x [G, N', 2] -> [P, G] symmetric mean Chamfer distance (metres)."""
    if len(pred) == 0 or len(gt) == 0:
        return np.zeros((len(pred), len(gt)))
    d = np.linalg.norm(pred[:, None, :, None] - gt[None, :, None], axis=-1)  # [P, G, N, N']
    return 0.5 * (d.min(-1).mean(-1) + d.min(-2).mean(-1))


def detection_map(frames: list[dict], num_classes: int, class_names=None) -> dict:
    res = _mean_ap(frames, num_classes, DET_THRESHOLDS, centre_distance)
    return _named(res, class_names)


def map_map(frames: list[dict], num_classes: int, class_names=None) -> dict:
    res = _mean_ap(frames, num_classes, MAP_THRESHOLDS, chamfer_distance)
    return _named(res, class_names)


VELOCITY_THRESHOLD_M = 2.0
VELOCITY_MIN_SCORE = 0.3
MOVING_MPS = 0.5


def velocity_error(frames: list[dict], num_classes: int, class_names=None, skip=()) -> dict:
    """AVE per class and mAVE (module docstring). ``frames`` as for :func:`detection_map`, with
    ``pred_vel`` [P, 2] and ``gt_vel`` [G, 2] (m/s, BEV); classes named in ``skip`` (no velocity)
    are left out. Where every frame also has ``pred_carried`` [P] (the prediction is an
    instance carried from the previous frame), the moving matches are also split into
    ``carried`` and ``new`` (matches, mean predicted and GT speed)."""
    split = bool(frames) and all("pred_carried" in f for f in frames)
    per_class, moving_pred, moving_gt, moving_carried = {}, [], [], []
    for c in range(num_classes):
        name = class_names[c] if class_names is not None else c
        if name in skip:
            continue
        errs = []
        for f in frames:
            p, g = f["pred_label"] == c, f["gt_label"] == c
            if not p.any() or not g.any():
                continue
            match = _greedy_pairs(centre_distance(f["pred"][p], f["gt"][g]), f["pred_score"][p],
                                  VELOCITY_THRESHOLD_M)
            keep = (match >= 0) & (f["pred_score"][p] >= VELOCITY_MIN_SCORE)
            if not keep.any():
                continue
            vp, vg = f["pred_vel"][p][keep], f["gt_vel"][g][match[keep]]
            errs.append(np.linalg.norm(vp - vg, axis=-1))
            moving = np.linalg.norm(vg, axis=-1) >= MOVING_MPS
            moving_pred.append(np.linalg.norm(vp[moving], axis=-1))
            moving_gt.append(np.linalg.norm(vg[moving], axis=-1))
            if split:
                moving_carried.append(np.asarray(f["pred_carried"][p][keep][moving], bool))
        if errs:
            e = np.concatenate(errs)
            per_class[name] = {"ave": round(float(e.mean()), 4), "matches": int(len(e))}
    mp = np.concatenate(moving_pred) if moving_pred else np.zeros(0)
    mg = np.concatenate(moving_gt) if moving_gt else np.zeros(0)
    m = float(np.mean([v["ave"] for v in per_class.values()])) if per_class else float("nan")
    out = {"mave": round(m, 4), "threshold_m": VELOCITY_THRESHOLD_M, "min_score": VELOCITY_MIN_SCORE,
           "per_class": per_class, **_moving(mp, mg)}
    if split:
        mc = np.concatenate(moving_carried) if moving_carried else np.zeros(0, bool)
        out["carried"], out["new"] = _moving(mp[mc], mg[mc]), _moving(mp[~mc], mg[~mc])
    return out


def _moving(pred_speed: np.ndarray, gt_speed: np.ndarray) -> dict:
    return {"moving_matches": int(len(gt_speed)),
            "moving_pred_speed": round(float(pred_speed.mean()), 3) if len(pred_speed) else None,
            "moving_gt_speed": round(float(gt_speed.mean()), 3) if len(gt_speed) else None}


def _named(res: dict, names) -> dict:
    if names is not None:
        res["per_class"] = {names[c]: {k: (round(v, 4) if isinstance(v, float) else v) for k, v in d.items()}
                            for c, d in res["per_class"].items()}
    return res
