"""The closed-loop picture: a strip of BEV + front-camera frames at several steps of one run."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from prismad.closedloop.controller import plan_to_world, to_ego
from prismad.geometry import box_corners_2d

_MAP = {"divider": "#e0b060", "ped_crossing": "#90a8d8", "boundary": "#707070"}
_COLOURS = {"target": "#d02020", "vehicle": "#5070b0", "other": "#909090", "ego": "#202020",
            "plan": "#e07000", "path": "#20a040", "detection": "#8040c0"}


def _pick_steps(frames: list[dict], n: int) -> list[int]:
    """``n`` frames spread over the run, the last one always included."""
    if len(frames) <= n:
        return list(range(len(frames)))
    return sorted({int(round(v)) for v in np.linspace(0, len(frames) - 1, n)})


def strip_figure(recorded: dict, path: str | Path, n_panels: int = 5, dpi: int = 72) -> Path:
    """Top row: BEV in the ego frame at each chosen step (map, actors, the target in red, the
    plan in orange, the ego's driven path in green, the planner's detections dashed); bottom
    row: the front camera at that step (rendered at 480x270 for the picture)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = recorded["frames"]
    if not frames:
        raise ValueError("the recorded run has no frames")
    picks = _pick_steps(frames, n_panels)
    driven = np.array([f["ego"][:2] for f in frames])
    fig, axes = plt.subplots(2, len(picks), figsize=(2.6 * len(picks), 5.0),
                             gridspec_kw={"height_ratios": [1.6, 1.0]}, squeeze=False)
    res, sc = recorded["result"], recorded["scenario"]
    for col, i in enumerate(picks):
        f = frames[i]
        ax = axes[0, col]
        pose = tuple(f["ego"][:3])
        for cls, lines in recorded.get("map_lines", {}).items():
            for line in lines:
                p = to_ego(np.asarray(line, np.float64), pose)
                near = (np.abs(p[:, 0]) < 80) & (np.abs(p[:, 1]) < 40)
                if near.any():
                    ax.plot(-p[:, 1], p[:, 0], color=_MAP.get(cls, "#b0b0b0"), lw=0.7, zorder=0)
        for cx, cy, ln, wd, yaw, is_target, is_vehicle in f["boxes"]:
            rel = to_ego(np.array([cx, cy]), pose)
            if abs(rel[0]) > 60 or abs(rel[1]) > 30:
                continue
            c = box_corners_2d(cx, cy, ln, wd, yaw)
            c = to_ego(c, pose)
            colour = _COLOURS["target"] if is_target else _COLOURS["vehicle" if is_vehicle else "other"]
            ax.fill(-c[:, 1], c[:, 0], facecolor=colour, alpha=0.8 if is_target else 0.45,
                    edgecolor=colour, lw=0.8)
        aux = f.get("aux") or {}
        for obj, score in zip(aux.get("objects_in_bev", []), aux.get("object_scores", [])):
            if score < 0.3 or len(obj) < 5:
                continue
            c = box_corners_2d(*obj[:5])  # the planner's detections, ego frame
            c = np.concatenate([c, c[:1]])
            ax.plot(-c[:, 1], c[:, 0], color=_COLOURS["detection"], lw=0.9, ls="--")
        ego = box_corners_2d(0.5, 0.0, 4.018, 1.85, 0.0)
        ax.fill(-ego[:, 1], ego[:, 0], color=_COLOURS["ego"])
        past = to_ego(driven[: i + 1], pose)
        ax.plot(-past[:, 1], past[:, 0], color=_COLOURS["path"], lw=1.5)
        plan = np.asarray(f["plan"])
        style = "o-" if f["active"] else "o:"
        ax.plot(-plan[:, 1], plan[:, 0], style, color=_COLOURS["plan"], ms=2.5, lw=1.6)
        ax.set_xlim(-12, 12)
        ax.set_ylim(-8, 42)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([0, 20, 40] if col == 0 else [])
        tag = "priming" if not f["active"] else f"{f['ego'][3]:.1f} m/s"
        ax.set_title(f"t = {f['t']:.1f} s ({tag})", fontsize=8)
        cam = axes[1, col]
        cam.imshow(f["front"])
        cam.set_axis_off()
    outcome = ("no collision" if not res["collided"] else
               f"hit at {res['impact_speed']:.1f} m/s (t = {res['impact_time']:.2f} s)")
    fig.suptitle(f"{recorded['policy']}: {sc['category']} {sc['scene_name']} run {sc['run']} "
                 f"- {outcome}, score {res['score']:.2f}.  red: target, orange: plan, "
                 "green: driven path, dashed: the planner's detections", fontsize=8)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


__all__ = ["strip_figure", "plan_to_world"]
