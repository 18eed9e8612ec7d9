"""Open-loop evaluation: run a planner through a split in sequence order, then score plans.

``collect`` runs the model (temporal state carried along each scene) and keeps, per frame,
the plan, the routing and the ground truth needed by the metrics. ``score`` turns plans into
docs/ARCHITECTURE.md §3 figures on any subset of frames, so the model, the baselines and the ablations are
measured on exactly the same frames.
"""

from __future__ import annotations

import numpy as np
import torch

from prismad.config import EXPERT_NAMES
from prismad.metrics import OpenLoopMetrics, trajectory_collisions, valid_sample_mask
from prismad.sequences import run_sequences

PLAN_STEPS = 6


def _mask_from_names(names: list[str] | None) -> list[bool]:
    if not names:
        return [True, True, True]
    unknown = set(names) - set(EXPERT_NAMES)
    if unknown:
        raise ValueError(f"unknown expert(s) {sorted(unknown)}: choose from {list(EXPERT_NAMES)}")
    return [n in names for n in EXPERT_NAMES]


@torch.no_grad()
def collect(model, dataset, top_k: int = 3, experts: list[str] | None = None, lanes: int = 8,
            execution: str = "sparse", progress: bool = True, max_scenes: int | None = None,
            perception: bool = False, outputs: tuple[str, ...] = ()) -> dict:
    """Run ``model`` over ``dataset`` scene by scene; returns per-frame numpy arrays of the
    plan, the routing and any more model ``outputs`` asked for (and, with ``perception``,
    every detection and map instance per frame under ``"instances"``)."""
    mask = _mask_from_names(experts)
    model.eval()
    scenes = dataset.scene_frames[:max_scenes] if max_scenes else dataset.scene_frames
    keys = tuple(dict.fromkeys(("plan", "route_motion", "route_plan", "expert_active") + tuple(outputs)))
    rec: dict[str, list] = {k: [] for k in ("index",) + keys}
    rows_total = np.zeros(3, dtype=np.int64)
    instances: list[dict] = []
    for slots, _, _, out, aux in run_sequences(model, dataset, top_k, mask, lanes, execution, scenes, progress):
        rows_total += np.array(aux["expert_rows"])
        if perception:
            instances.extend(_instances(aux, len(slots)))
        rec["index"].append(np.array([s.index for s in slots]))
        for k in keys:
            rec[k].append(out[k].cpu().numpy())
    result = {k: np.concatenate(v) for k, v in rec.items()}
    order = np.argsort(result["index"], kind="stable")
    result = {k: v[order] for k, v in result.items()}
    result["expert_rows"] = rows_total
    if perception:
        result["instances"] = [instances[i] for i in order]
    return result


def _instances(aux: dict, b: int) -> list[dict]:
    """Every detection / map prediction of a batch: BEV centres, polylines, labels, scores.

    Decoded as SparseDrive's and MapTR's decoders do: each instance gives one prediction per
    class, scored by that class's sigmoid (so a query whose best class is "car" still offers
    its "truck" score), rather than its best class alone."""
    det, map_ = aux["det"], aux["map"]

    def per_class(xy, logits):
        q, k = logits.shape[1:]
        scores = logits.sigmoid().reshape(b, q * k)
        labels = torch.arange(k).repeat(q)
        return xy.repeat_interleave(k, dim=1), labels, scores

    d_xy, d_lab, d_conf = per_class(det["anchor"][..., :2].cpu(), det["logits"].float().cpu())
    d_vel = det["anchor"][..., 8:10].float().cpu().repeat_interleave(det["logits"].shape[-1], dim=1)
    # instances carried from the previous frame (their instance-bank slot) against new ones
    d_carried = (det["slot"] >= 0).cpu().repeat_interleave(det["logits"].shape[-1], dim=1) \
        if "slot" in det else None
    m_pts, m_lab, m_conf = per_class(map_["anchor"].view(b, map_["anchor"].shape[1], -1, 2).cpu(),
                                     map_["logits"].float().cpu())
    return [{"det_xy": d_xy[i].numpy(), "det_vel": d_vel[i].numpy(), "det_label": d_lab.numpy(),
             "det_score": d_conf[i].numpy(),
             "map_pts": m_pts[i].numpy(), "map_label": m_lab.numpy(), "map_score": m_conf[i].numpy(),
             **({} if d_carried is None else {"det_carried": d_carried[i].numpy()})}
            for i in range(b)]


def perception_quality(instances: list[dict], dataset, indices, det_range: float) -> dict:
    """Detection mAP (centre distance) and map mAP (Chamfer) over the frames ``indices``; boxes
    (GT and predicted) count within ``det_range`` metres in x and y of the ego.

    ``detection`` counts every GT box in range; where the targets say which boxes were seen
    (``gt_visible_px``, the synthetic world), ``detection_observed`` counts only those, as the
    nuScenes benchmark keeps only boxes with a lidar or radar point (docs/ARCHITECTURE.md,
    "Observed boxes"). The predictions are the same in both."""
    from prismad.config import DET_CLASSES, MAP_CLASSES
    from prismad.eval.perception_metrics import detection_map, map_map, velocity_error

    det_frames, obs_frames, map_frames = [], [], []
    for inst, idx in zip(instances, indices):
        t = dataset.targets(int(idx))
        valid = np.asarray(t["gt_labels"]) >= 0
        gt_xy, gt_lab = np.asarray(t["gt_boxes"])[valid, :2], np.asarray(t["gt_labels"])[valid]
        gt_vel = np.asarray(t["gt_boxes"])[valid, 8:10]
        g_in = (np.abs(gt_xy) <= det_range).all(-1)
        p_in = (np.abs(inst["det_xy"]) <= det_range).all(-1)
        pred = {"pred": inst["det_xy"][p_in], "pred_label": inst["det_label"][p_in],
                "pred_score": inst["det_score"][p_in]}
        if "det_vel" in inst:
            pred["pred_vel"] = inst["det_vel"][p_in]
        if "det_carried" in inst:
            pred["pred_carried"] = inst["det_carried"][p_in]
        det_frames.append({**pred, "gt": gt_xy[g_in], "gt_label": gt_lab[g_in], "gt_vel": gt_vel[g_in]})
        if "gt_visible_px" in t:
            seen = g_in & (np.asarray(t["gt_visible_px"])[valid] > 0)
            obs_frames.append({**pred, "gt": gt_xy[seen], "gt_label": gt_lab[seen]})
        mvalid = np.asarray(t["gt_map_labels"]) >= 0
        map_frames.append({"pred": inst["map_pts"], "pred_label": inst["map_label"], "pred_score": inst["map_score"],
                           "gt": np.asarray(t["gt_map_polylines"])[mvalid],
                           "gt_label": np.asarray(t["gt_map_labels"])[mvalid]})
    out = {"detection": {**detection_map(det_frames, len(DET_CLASSES), DET_CLASSES), "range_m": det_range}}
    if obs_frames and len(obs_frames) == len(det_frames):
        out["detection_observed"] = {**detection_map(obs_frames, len(DET_CLASSES), DET_CLASSES),
                                     "range_m": det_range, "gt": "boxes with at least one visible pixel"}
    out["map"] = map_map(map_frames, len(MAP_CLASSES), MAP_CLASSES)
    if all("pred_vel" in f for f in det_frames):
        out["velocity"] = velocity_error(det_frames, len(DET_CLASSES), DET_CLASSES,
                                         skip=("barrier", "traffic_cone"))
    return out


def ground_truth(dataset, indices) -> dict:
    """The per-frame GT the open-loop metrics need, stacked for ``indices``."""
    keys = ("gt_ego_future", "gt_ego_future_mask", "gt_agent_future", "gt_agent_future_yaw",
            "gt_agent_future_mask", "gt_boxes", "gt_labels", "command", "ego_status")
    items = [dataset.targets(i) if hasattr(dataset, "targets") else dataset[i] for i in indices]
    out = {k: np.stack([np.asarray(it[k]) for it in items]) for k in keys}
    for flag in ("must_slow", "hazard", "turning"):
        out[flag] = np.array([bool(it.get(flag, False)) for it in items])
    return out


def score(plans: np.ndarray, gt: dict, subset: np.ndarray | None = None) -> dict:
    """docs/ARCHITECTURE.md §3 L2 and collision of ``plans`` [N, 6, 2] on the frames in ``subset``."""
    sel = np.ones(len(plans), bool) if subset is None else np.asarray(subset, bool)
    boxes = gt["gt_boxes"][sel]
    valid_agent = gt["gt_labels"][sel] >= 0
    fut_mask = gt["gt_agent_future_mask"][sel][:, :, :PLAN_STEPS] & valid_agent[..., None]
    sizes = np.exp(boxes[..., 3:5])  # length, width
    m = OpenLoopMetrics()
    m.update(plans[sel], gt["gt_ego_future"][sel], gt["gt_ego_future_mask"][sel],
             gt["gt_agent_future"][sel][:, :, :PLAN_STEPS], gt["gt_agent_future_yaw"][sel][:, :, :PLAN_STEPS],
             sizes, fut_mask)
    res = m.compute()
    keep = ("l2_1s", "l2_2s", "l2_3s", "l2_avg", "collision_1s", "collision_2s", "collision_3s",
            "collision_avg", "num_samples")
    out = {k: (round(float(res[k]), 4) if k != "num_samples" else int(res[k])) for k in keep}
    # counts, not only rates: frames whose plan collides at some step where the GT does not
    args = (gt["gt_agent_future"][sel][:, :, :PLAN_STEPS], gt["gt_agent_future_yaw"][sel][:, :, :PLAN_STEPS],
            sizes, fut_mask)
    counted = valid_sample_mask(gt["gt_ego_future_mask"][sel])
    hit = trajectory_collisions(plans[sel], *args) & ~trajectory_collisions(gt["gt_ego_future"][sel], *args)
    out["frames_with_collision"] = int((hit.any(1) & counted).sum())
    return out


def score_all_subsets(plans: np.ndarray, gt: dict) -> dict:
    return {
        "all": score(plans, gt),
        "must_slow": score(plans, gt, gt["must_slow"]) if gt["must_slow"].any() else None,
        "hazard": score(plans, gt, gt["hazard"]) if gt["hazard"].any() else None,
        "turning": score(plans, gt, gt["turning"]) if gt["turning"].any() else None,
    }


def constant_velocity_plans(gt: dict) -> np.ndarray:
    """Extrapolate the ego's current velocity (ego status [6:8], ego frame) for 3 s."""
    v = gt["ego_status"][:, 6:8]
    t = np.arange(1, PLAN_STEPS + 1) * 0.5
    return v[:, None, :] * t[None, :, None]


def routing_summary(records: dict, gt: dict) -> dict:
    """Mean motion/planning weight per expert, overall and per scenario type."""
    def mean_w(sel):
        if not sel.any():
            return None
        return {
            "motion": dict(zip(EXPERT_NAMES, np.round(records["route_motion"][sel].mean(0), 4).tolist())),
            "planning": dict(zip(EXPERT_NAMES, np.round(records["route_plan"][sel].mean(0), 4).tolist())),
            "executed_per_frame": round(float(records["expert_active"][sel].sum(1).mean()), 3),
        }

    n = len(records["plan"])
    cmd = gt["command"]
    return {
        "all": mean_w(np.ones(n, bool)),
        "must_slow": mean_w(gt["must_slow"]),
        "hazard": mean_w(gt["hazard"]),
        "turning": mean_w(gt["turning"]),
        "command_left": mean_w(cmd == 1),
        "command_right": mean_w(cmd == 0),
        "command_straight": mean_w(cmd == 2),
    }
