"""Planning metrics: open-loop L2 / collision (SparseDrive / VAD protocol) and NeuroNCAP scores.

Part of the torch-free core (docs/ARCHITECTURE.md, "Layers"): evaluation, closed loop and the
dataset statistics all score with it, and it imports nothing above ``prismad.geometry``.

Everything is vectorised numpy; torch tensors are accepted and converted (detached, on the
CPU). All trajectories and boxes are in the ego frame of the frame they answer (docs/ARCHITECTURE.md §2:
origin at the rear axle, x forward, y left), metres and radians; the plan has 6 waypoints at
2 Hz (0.5 s ... 3.0 s).

Open-loop protocol (docs/ARCHITECTURE.md §3, as SparseDrive's ``planning_eval`` computes it)
--------------------------------------------------------------------------------
*Sample selection.* A sample counts iff all 6 steps of its ground-truth future are valid
(``gt_mask`` all true); other samples are skipped for L2 and collision alike (they are
reported as ``num_skipped``) and never touch the sums, so NaN there is harmless.

*L2.* Per step t (1..6) the displacement error ``e_t = mean_n ||pred[n,t] - gt[n,t]||_2`` over
the counted samples. ``L2@T = mean_{t <= 2T} e_t`` (a running mean over the steps up to T
seconds, not the error at T): L2@1s = mean(e_1, e_2), L2@2s = mean(e_1..e_4),
L2@3s = mean(e_1..e_6). ``L2 avg = (L2@1s + L2@2s + L2@3s) / 3``. Metres.

*Collision.* At step t the ego is a box 4.084 m x 1.85 m (length along the heading) whose
centre lies 0.5 m ahead of the waypoint (the waypoint is the rear axle) along the heading;
the heading comes from :func:`prismad.geometry.yaw_from_trajectory` (central differences
with the origin prepended, backward difference at the last step, yaw 0 for every step when
the trajectory's first-to-last displacement is < 0.5 m). The ego box collides at step t iff
it intersects (separating-axis test, touching counts) any GT agent box valid at step t.
The same test is applied to the GT ego trajectory; a planned collision at step t counts only
where the GT trajectory does not collide at t: ``c[n,t] = hit(pred)[n,t] & ~hit(gt)[n,t]``.
The per-step rate is ``r_t = sum_n c[n,t] / N`` with N the number of counted samples (as in
SparseDrive, steps where the GT collides stay in the denominator as non-collisions).
``Collision@T`` is the same running mean as L2 (``mean_{t <= 2T} r_t``) and the average is
the mean of the three; collision numbers are percentages. The GT trajectory's own
per-step collision rate is reported as ``gt_collision_per_step`` (percent), a label-noise
diagnostic (SparseDrive's ``obj_col``).

Differences from SparseDrive's code, by intent: no x-mirroring of the trajectories (SparseDrive
flips x in its lidar frame but not the boxes), exact SAT instead of shapely polygons (same
result, touching included), and batched samples.

NeuroNCAP (docs/ARCHITECTURE.md §3)
--------------------
``score = 5`` without collision, else ``4 * max(0, 1 - v_i / v_r)``; aggregated as
NeuroNCAP's ``aggregate_results.py`` does: mean over the runs of a scene, then over the scenes
of a category, then over the categories (stationary, frontal, side); the collision rate
(share of runs with any collision, in percent) is aggregated the same way.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any, Iterable, Mapping

import numpy as np

from prismad.geometry import box_corners_2d, boxes_intersect, yaw_from_trajectory

__all__ = [
    "EGO_LENGTH",
    "EGO_WIDTH",
    "EGO_CENTER_OFFSET",
    "NEURONCAP_EGO_LENGTH",
    "NEURONCAP_EGO_WIDTH",
    "NEURONCAP_CATEGORIES",
    "PLAN_STEPS",
    "valid_sample_mask",
    "ego_boxes_corners",
    "trajectory_collisions",
    "plan_l2",
    "plan_collision",
    "OpenLoopMetrics",
    "neuroncap_score",
    "aggregate_neuroncap",
]

EGO_LENGTH = 4.084  # open-loop ego box (nuScenes / UniAD / SparseDrive), metres
EGO_WIDTH = 1.85
EGO_CENTER_OFFSET = 0.5  # box centre ahead of the rear axle (the waypoint), metres
NEURONCAP_EGO_LENGTH = 4.018  # NeuroNCAP's closed-loop ego box (vehicles only)
NEURONCAP_EGO_WIDTH = 1.85
NEURONCAP_CATEGORIES = ("stationary", "frontal", "side")

PLAN_STEPS = 6  # 2 Hz, 0.5 s ... 3.0 s
STEPS_PER_SECOND = 2
HORIZONS_S = (1, 2, 3)


# --------------------------------------------------------------------------------------
# input handling
# --------------------------------------------------------------------------------------


def _np(x: Any, dtype=np.float64) -> np.ndarray:
    """numpy view of an array-like or torch tensor (detached, CPU)."""
    if hasattr(x, "detach") and hasattr(x, "cpu"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def _traj(x: Any, name: str) -> np.ndarray:
    a = _np(x)
    if a.ndim != 3 or a.shape[1] != PLAN_STEPS or a.shape[2] < 2:
        raise ValueError(f"{name} must be [N, {PLAN_STEPS}, 2], got {tuple(a.shape)}")
    return a[..., :2]


def valid_sample_mask(gt_mask: Any, n: int | None = None) -> np.ndarray:
    """[N] bool: samples whose whole 6-step GT future is valid.

    ``gt_mask`` is [N, 6] (bool or 0/1) or SparseDrive's per-coordinate [N, 6, 2].
    """
    m = _np(gt_mask, dtype=np.float64)
    if m.ndim == 3:
        m = m.min(-1)
    if m.ndim != 2 or m.shape[1] != PLAN_STEPS or (n is not None and m.shape[0] != n):
        raise ValueError(f"gt_mask must be [N, {PLAN_STEPS}] (N = {n}), got {tuple(m.shape)}")
    return (m > 0).all(-1)


def _agents(centers: Any, yaws: Any, sizes: Any, valid: Any, n: int):
    c = _np(centers)
    y = _np(yaws)
    s = _np(sizes)
    v = _np(valid, dtype=bool)
    if c.ndim != 4 or c.shape[0] != n or c.shape[2] != PLAN_STEPS or c.shape[3] < 2:
        raise ValueError(f"agent_centers must be [N={n}, A, {PLAN_STEPS}, 2], got {c.shape}")
    a = c.shape[1]
    if y.shape != (n, a, PLAN_STEPS):
        raise ValueError(f"agent_yaws must be [{n}, {a}, {PLAN_STEPS}], got {y.shape}")
    if s.shape == (n, a, 2):
        s = s[:, :, None, :]
    elif s.shape != (n, a, PLAN_STEPS, 2):
        raise ValueError(f"agent_sizes must be [{n}, {a}, 2] or [{n}, {a}, {PLAN_STEPS}, 2] "
                         f"(length, width), got {s.shape}")
    if v.shape != (n, a, PLAN_STEPS):
        raise ValueError(f"agent_valid must be [{n}, {a}, {PLAN_STEPS}], got {v.shape}")
    return c[..., :2], y, s, v


# --------------------------------------------------------------------------------------
# geometry of the ego box and the collision test
# --------------------------------------------------------------------------------------


def ego_boxes_corners(traj: Any, ego_length: float = EGO_LENGTH, ego_width: float = EGO_WIDTH,
                      center_offset: float = EGO_CENTER_OFFSET) -> np.ndarray:
    """Corners (..., T, 4, 2) of the ego box at each waypoint of a (..., T, 2) trajectory.

    Heading from :func:`yaw_from_trajectory`; the box centre is ``center_offset`` ahead of
    the waypoint (rear axle) along that heading.
    """
    traj = _np(traj)[..., :2]
    yaw = yaw_from_trajectory(traj)
    cx = traj[..., 0] + center_offset * np.cos(yaw)
    cy = traj[..., 1] + center_offset * np.sin(yaw)
    return box_corners_2d(cx, cy, ego_length, ego_width, yaw)


def trajectory_collisions(traj: Any, agent_centers: Any, agent_yaws: Any, agent_sizes: Any,
                          agent_valid: Any, ego_length: float = EGO_LENGTH,
                          ego_width: float = EGO_WIDTH,
                          center_offset: float = EGO_CENTER_OFFSET) -> np.ndarray:
    """[N, 6] bool: the ego box on ``traj`` [N, 6, 2] overlaps a valid agent box at step t.

    Agents: centres [N, A, 6, 2], yaws [N, A, 6], sizes (length, width) [N, A, 2] or
    [N, A, 6, 2], validity [N, A, 6]; all in the current ego frame at each future step.
    """
    traj = _traj(traj, "traj")
    agents = _agents(agent_centers, agent_yaws, agent_sizes, agent_valid, traj.shape[0])
    return _collisions(traj, agents, ego_length, ego_width, center_offset)


def _collisions(traj: np.ndarray, agents, ego_length: float, ego_width: float,
                center_offset: float) -> np.ndarray:
    """:func:`trajectory_collisions` on checked inputs (sizes [N, A, 1 or 6, 2])."""
    c, y, s, v = agents
    n = traj.shape[0]
    if c.shape[1] == 0 or n == 0:
        return np.zeros((n, PLAN_STEPS), dtype=bool)
    ego = ego_boxes_corners(traj, ego_length, ego_width, center_offset)  # [N, 6, 4, 2]
    # Only pairs whose circumscribed circles meet can intersect: run the exact test on those.
    ego_centre = ego.mean(-2)  # [N, 6, 2]
    s = np.broadcast_to(s, c.shape)  # [N, A, 6, 2]
    reach = 0.5 * (np.hypot(ego_length, ego_width) + np.hypot(s[..., 0], s[..., 1]))
    dist = np.linalg.norm(c - ego_centre[:, None], axis=-1)  # [N, A, 6]
    cand = v & (dist <= reach + 1e-6)
    hit = np.zeros(v.shape, dtype=bool)
    if cand.any():
        ni, ai, ti = np.nonzero(cand)
        boxes = box_corners_2d(c[ni, ai, ti, 0], c[ni, ai, ti, 1], s[ni, ai, ti, 0],
                               s[ni, ai, ti, 1], y[ni, ai, ti])  # [M, 4, 2]
        hit[ni, ai, ti] = boxes_intersect(ego[ni, ti], boxes)
    return hit.any(1)


# --------------------------------------------------------------------------------------
# per-step sums (shared by the functions and the accumulator)
# --------------------------------------------------------------------------------------


def _l2_step_sums(pred: np.ndarray, gt: np.ndarray, keep: np.ndarray) -> np.ndarray:
    err = np.linalg.norm(pred[keep] - gt[keep], axis=-1)  # [n, 6]
    return err.sum(0)


def _collision_step_sums(pred, gt, keep, agents, ego_length, ego_width,
                         center_offset) -> tuple[np.ndarray, np.ndarray]:
    sel = tuple(x[keep] for x in agents)
    pred_hit = _collisions(pred[keep], sel, ego_length, ego_width, center_offset)
    gt_hit = _collisions(gt[keep], sel, ego_length, ego_width, center_offset)
    counted = pred_hit & ~gt_hit
    return counted.sum(0).astype(np.float64), gt_hit.sum(0).astype(np.float64)


def _running_mean(per_step: np.ndarray) -> np.ndarray:
    return np.cumsum(per_step) / np.arange(1, len(per_step) + 1)


def _horizon_summary(prefix: str, per_step: np.ndarray) -> dict[str, float]:
    run = _running_mean(per_step)
    out = {f"{prefix}_{h}s": float(run[h * STEPS_PER_SECOND - 1]) for h in HORIZONS_S}
    out[f"{prefix}_avg"] = float(np.mean([out[f"{prefix}_{h}s"] for h in HORIZONS_S]))
    return out


def _nan_steps() -> np.ndarray:
    return np.full(PLAN_STEPS, np.nan)


# --------------------------------------------------------------------------------------
# public open-loop metrics
# --------------------------------------------------------------------------------------


def plan_l2(pred: Any, gt: Any, gt_mask: Any) -> dict:
    """Open-loop L2 (metres) of plans ``pred`` [N, 6, 2] against ``gt`` [N, 6, 2].

    Samples whose GT future is incomplete (``gt_mask`` [N, 6] not all true) are skipped.
    ``l2_{1,2,3}s`` = mean over steps t <= T of the per-step mean L2 error (running mean);
    ``l2_avg`` = their mean. Also returns ``l2_per_step`` (6 floats), ``num_samples`` and
    ``num_skipped``. With no counted sample every value is NaN.
    """
    pred, gt = _traj(pred, "pred"), _traj(gt, "gt")
    if pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} differ")
    keep = valid_sample_mask(gt_mask, pred.shape[0])
    n = int(keep.sum())
    per_step = _l2_step_sums(pred, gt, keep) / n if n else _nan_steps()
    out = _horizon_summary("l2", per_step)
    out.update(l2_per_step=per_step.tolist(), num_samples=n, num_skipped=int((~keep).sum()))
    return out


def plan_collision(pred: Any, gt: Any, gt_mask: Any, agent_centers: Any, agent_yaws: Any,
                   agent_sizes: Any, agent_valid: Any, ego_length: float = EGO_LENGTH,
                   ego_width: float = EGO_WIDTH,
                   center_offset: float = EGO_CENTER_OFFSET) -> dict:
    """Open-loop collision rate (percent) of plans ``pred`` [N, 6, 2] with GT agent boxes.

    Definition (SparseDrive ``planning_eval``): samples with an incomplete GT future are
    skipped. At step t the ego box (``ego_length`` x ``ego_width``, heading from the
    trajectory's central differences, yaw 0 if its first-to-last displacement < 0.5 m,
    centre ``center_offset`` ahead of the waypoint) collides iff it intersects (SAT,
    touching counts) a GT agent box valid at t. The same test runs on the GT trajectory
    ``gt``; ``c[n, t] = hit(pred) & ~hit(gt)``. Per-step rate ``r_t = sum_n c[n, t] / N``
    (N = counted samples, GT-colliding steps stay in the denominator).
    ``collision_{1,2,3}s`` = mean over steps t <= T of ``r_t``; ``collision_avg`` = their
    mean; all times 100. Also ``collision_per_step``, ``gt_collision_per_step`` (the GT
    trajectory's own rate, percent), ``num_samples``, ``num_skipped``.

    Agents: ``agent_centers`` [N, A, 6, 2], ``agent_yaws`` [N, A, 6], ``agent_sizes``
    (length, width) [N, A, 2] or [N, A, 6, 2], ``agent_valid`` [N, A, 6], in the ego frame
    of the sample's current frame.
    """
    pred, gt = _traj(pred, "pred"), _traj(gt, "gt")
    if pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} differ")
    agents = _agents(agent_centers, agent_yaws, agent_sizes, agent_valid, pred.shape[0])
    keep = valid_sample_mask(gt_mask, pred.shape[0])
    n = int(keep.sum())
    col, gt_col = _collision_step_sums(pred, gt, keep, agents, ego_length=ego_length,
                                       ego_width=ego_width, center_offset=center_offset)
    per_step = 100.0 * col / n if n else _nan_steps()
    gt_per_step = 100.0 * gt_col / n if n else _nan_steps()
    out = _horizon_summary("collision", per_step)
    out.update(collision_per_step=per_step.tolist(), gt_collision_per_step=gt_per_step.tolist(),
               num_samples=n, num_skipped=int((~keep).sum()))
    return out


class OpenLoopMetrics:
    """Streaming open-loop planning metrics; ``compute()`` equals :func:`plan_l2` and
    :func:`plan_collision` on the concatenation of every batch passed to ``update``.

    ``compute()`` returns ``l2_1s, l2_2s, l2_3s, l2_avg`` (metres), ``collision_1s,
    collision_2s, collision_3s, collision_avg`` (percent), the per-step lists
    ``l2_per_step``, ``collision_per_step``, ``gt_collision_per_step``, and the counts
    ``num_samples`` (counted) and ``num_skipped`` (incomplete GT future).
    """

    def __init__(self, ego_length: float = EGO_LENGTH, ego_width: float = EGO_WIDTH,
                 center_offset: float = EGO_CENTER_OFFSET):
        self.ego = dict(ego_length=ego_length, ego_width=ego_width, center_offset=center_offset)
        self.reset()

    def reset(self) -> None:
        self.l2_sum = np.zeros(PLAN_STEPS)
        self.col_sum = np.zeros(PLAN_STEPS)
        self.gt_col_sum = np.zeros(PLAN_STEPS)
        self.num_samples = 0
        self.num_skipped = 0

    def update(self, pred: Any, gt: Any, gt_mask: Any, agent_centers: Any, agent_yaws: Any,
               agent_sizes: Any, agent_valid: Any) -> None:
        """Add a batch; arguments as for :func:`plan_collision`."""
        pred, gt = _traj(pred, "pred"), _traj(gt, "gt")
        if pred.shape != gt.shape:
            raise ValueError(f"pred {pred.shape} and gt {gt.shape} differ")
        agents = _agents(agent_centers, agent_yaws, agent_sizes, agent_valid, pred.shape[0])
        keep = valid_sample_mask(gt_mask, pred.shape[0])
        col, gt_col = _collision_step_sums(pred, gt, keep, agents, **self.ego)
        self.l2_sum += _l2_step_sums(pred, gt, keep)
        self.col_sum += col
        self.gt_col_sum += gt_col
        self.num_samples += int(keep.sum())
        self.num_skipped += int((~keep).sum())

    def compute(self) -> dict:
        n = self.num_samples
        l2 = self.l2_sum / n if n else _nan_steps()
        col = 100.0 * self.col_sum / n if n else _nan_steps()
        gt_col = 100.0 * self.gt_col_sum / n if n else _nan_steps()
        out = {**_horizon_summary("l2", l2), **_horizon_summary("collision", col)}
        out.update(l2_per_step=l2.tolist(), collision_per_step=col.tolist(),
                   gt_collision_per_step=gt_col.tolist(), num_samples=n,
                   num_skipped=self.num_skipped)
        return out


# --------------------------------------------------------------------------------------
# NeuroNCAP
# --------------------------------------------------------------------------------------


def neuroncap_score(collided: bool, impact_speed: float | None = None,
                    reference_impact_speed: float | None = None) -> float:
    """NeuroNCAP score of one run: 5 without collision, else ``4 * max(0, 1 - v_i / v_r)``.

    ``impact_speed`` v_i is the magnitude of the relative velocity at first impact (m/s);
    ``reference_impact_speed`` v_r that of the no-reaction run, which must be > 0 (a run
    whose no-reaction run does not collide is re-drawn, so it never reaches scoring).
    """
    if not bool(collided):
        return 5.0
    if impact_speed is None or reference_impact_speed is None:
        raise ValueError("a collided run needs impact_speed and reference_impact_speed")
    v_i, v_r = float(impact_speed), float(reference_impact_speed)
    if not v_r > 0.0:
        raise ValueError(f"reference_impact_speed must be > 0, got {v_r}")
    if not v_i >= 0.0:
        raise ValueError(f"impact_speed must be >= 0, got {v_i}")
    return 4.0 * max(0.0, 1.0 - v_i / v_r)


def _field(run: Any, key: str, default: Any = KeyError) -> Any:
    if isinstance(run, Mapping):
        if key in run:
            return run[key]
    elif hasattr(run, key):
        return getattr(run, key)
    if default is KeyError:
        raise KeyError(f"run {run!r} has no {key!r}")
    return default


def aggregate_neuroncap(runs: Iterable[Any]) -> dict:
    """Aggregate NeuroNCAP runs: mean over runs -> scenes -> categories.

    Each run is a mapping (or object with attributes) with ``category`` (one of
    ``stationary``, ``frontal``, ``side``), ``scene`` (a scene is identified by
    (category, scene), so ``frontal/0103`` and ``side/0103`` are different scenes),
    ``collided`` (bool) and either ``score`` or ``impact_speed`` and
    ``reference_impact_speed`` (needed when collided).

    Returns ``score`` (NCAP score, 0..5) and ``collision_rate`` (percent of runs with any
    collision), both averaged over the runs of a scene, then the scenes of a category, then
    the categories present; ``per_category`` {category: {score, collision_rate, num_scenes,
    num_runs}}; ``per_scene`` {"category/scene": {score, collision_rate, num_runs}};
    ``num_runs``; and the flat means over all runs ``flat_score``, ``flat_collision_rate``
    (for reference only: they weight scenes by their run counts).
    """
    scenes: dict[tuple[str, str], list[tuple[float, float]]] = defaultdict(list)
    for run in runs:
        cat = str(_field(run, "category"))
        if cat not in NEURONCAP_CATEGORIES:
            raise ValueError(f"unknown NeuroNCAP category {cat!r}; expected {NEURONCAP_CATEGORIES}")
        scene = str(_field(run, "scene"))
        collided = bool(_field(run, "collided"))
        score = _field(run, "score", None)
        if score is None:
            score = neuroncap_score(collided, _field(run, "impact_speed", None),
                                    _field(run, "reference_impact_speed", None))
        scenes[(cat, scene)].append((float(score), 100.0 * float(collided)))
    if not scenes:
        raise ValueError("aggregate_neuroncap needs at least one run")

    per_scene: dict[str, dict] = {}
    by_cat: dict[str, list[tuple[float, float, int]]] = defaultdict(list)
    for (cat, scene), vals in scenes.items():
        arr = np.asarray(vals)
        s, c = float(arr[:, 0].mean()), float(arr[:, 1].mean())
        per_scene[f"{cat}/{scene}"] = {"score": s, "collision_rate": c, "num_runs": len(vals)}
        by_cat[cat].append((s, c, len(vals)))

    per_category: dict[str, dict] = {}
    for cat in NEURONCAP_CATEGORIES:
        if cat not in by_cat:
            continue
        arr = np.asarray(by_cat[cat], dtype=np.float64)
        per_category[cat] = {"score": float(arr[:, 0].mean()),
                             "collision_rate": float(arr[:, 1].mean()),
                             "num_scenes": len(arr), "num_runs": int(arr[:, 2].sum())}

    all_runs = np.asarray([v for vals in scenes.values() for v in vals])
    return {
        "score": float(np.mean([c["score"] for c in per_category.values()])),
        "collision_rate": float(np.mean([c["collision_rate"] for c in per_category.values()])),
        "per_category": per_category,
        "per_scene": per_scene,
        "num_runs": int(len(all_runs)),
        "flat_score": float(all_runs[:, 0].mean()),
        "flat_collision_rate": float(all_runs[:, 1].mean()),
    }
