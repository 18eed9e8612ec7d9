"""Pictures people would rather look at than read: BEV plans with expert weights."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from prismad.config import EXPERT_NAMES, MAP_CLASSES
from prismad.geometry import box_corners_2d

_MAP_COLOURS = {"divider": "#f0a030", "ped_crossing": "#3070d0", "boundary": "#404040"}
_EXPERT_COLOURS = ("#d04040", "#3a8f3a", "#4060c0")


def _matplotlib():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def bev_figure(frame: dict, outputs: dict, path: str | Path, title: str = "") -> Path:
    """One sample in the ego frame: GT map and boxes, predicted agents with their best motion
    mode, GT (green) and planned (red) ego trajectories with the other plan modes faint, and
    the router's motion/planning weights per expert as bars."""
    plt = _matplotlib()
    fig = plt.figure(figsize=(7.2, 5.2))
    ax = fig.add_axes([0.06, 0.08, 0.6, 0.84])
    # x forward drawn upwards, y left drawn leftwards
    for poly, lab in zip(frame.get("gt_map_polylines", []), frame.get("gt_map_labels", [])):
        if lab < 0:
            continue
        ax.plot(-poly[:, 1], poly[:, 0], color=_MAP_COLOURS[MAP_CLASSES[lab]], lw=1.2, alpha=0.8)
    for box, lab in zip(frame.get("gt_boxes", []), frame.get("gt_labels", [])):
        if lab < 0:
            continue
        c = box_corners_2d(box[0], box[1], np.exp(box[3]), np.exp(box[4]), np.arctan2(box[6], box[7]))
        ax.fill(-c[:, 1], c[:, 0], facecolor="none", edgecolor="#707070", lw=1.0)
    boxes, scores = outputs["agent_boxes"], outputs["agent_scores"]
    motion, mscore = outputs["agent_motion"], outputs["agent_motion_scores"]
    for i in np.flatnonzero(scores > 0.3):
        b = boxes[i]
        c = box_corners_2d(b[0], b[1], b[3], b[4], np.arctan2(b[6], b[7]))
        ax.fill(-c[:, 1], c[:, 0], facecolor="#8060c0", alpha=0.25, edgecolor="#8060c0", lw=0.8)
        best = motion[i, int(np.argmax(mscore[i]))]
        ax.plot(-best[:, 1], best[:, 0], color="#8060c0", lw=0.8, alpha=0.7)
    ego = box_corners_2d(0.5, 0.0, 4.084, 1.85, 0.0)
    ax.fill(-ego[:, 1], ego[:, 0], color="#202020")
    for mode in outputs["plan_modes"]:
        ax.plot(-mode[:, 1], mode[:, 0], color="#e08080", lw=0.7, alpha=0.5)
    gt = frame.get("gt_ego_future")
    if gt is not None:
        ax.plot(-gt[:, 1], gt[:, 0], "o-", color="#20a040", ms=3, lw=2, label="GT")
    plan = outputs["plan"]
    ax.plot(-plan[:, 1], plan[:, 0], "o-", color="#d02020", ms=3, lw=2, label="plan")
    ax.set_xlim(-20, 20)
    ax.set_ylim(-12, 35)
    ax.set_aspect("equal")
    ax.set_xlabel("y (m, left is left)")
    ax.set_ylabel("x (m, forward)")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(title, fontsize=9)
    xt = ax.get_xticks()
    ax.set_xticks(xt)
    ax.set_xticklabels([f"{-v:g}" for v in xt])
    ax.set_xlim(-20, 20)
    bar = fig.add_axes([0.74, 0.55, 0.24, 0.32])
    x = np.arange(3)
    bar.bar(x - 0.2, outputs["route_motion"], 0.4, color=_EXPERT_COLOURS, alpha=0.55, label="motion")
    bar.bar(x + 0.2, outputs["route_plan"], 0.4, color=_EXPERT_COLOURS, label="planning")
    bar.set_xticks(x)
    bar.set_xticklabels(list(EXPERT_NAMES), fontsize=7, rotation=15)
    bar.set_ylim(0, 1)
    bar.set_title("expert weights\n(light: motion, dark: plan)", fontsize=8)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
