"""How much does the scene tell about the ego's future beyond its own status? On ground truth.

    python -m benchmarks.scene_information --train-scenes 160,640,1280 \\
        --json benchmarks/results/scene_information.json

MLPs (``--planners``), trained the same way on the synthetic world's training scenes and scored
on the val split (docs/ARCHITECTURE.md §3 L2 and colliding frames, overall and on the ``hazard``
subset):

- ``blind``: command + ego status (the served model's inputs without the cameras);
- ``lead``: the same plus the GT gap to and velocity of the nearest box ahead in the ego's lane
  (what the ego's own IDM follows);
- ``agents``: the blind inputs plus the *true* boxes of the nearest ``--agents`` agents
  (position, velocity, heading, size, class; a shared per-agent MLP, max-pooled: a set
  encoder), what a perfect detector and tracker would give the planner.

``--ego-reaction`` simulates a world whose ego driver has that reaction time
(docs/ARCHITECTURE.md, "Ego driver reaction time"; default the world's, 0).

No image is rendered: the scenes are simulated and their GT read directly
(``prismad.data.groundtruth.frame_ground_truth``), so the training split can be made many
times larger than the rendered one (160 scenes) for the price of the simulation (about 0.5 s a
scene). If ``agents`` is not clearly below ``blind`` even with many scenes, the world's ego
future is not predictable from the agents beyond what its status already says, and no
perception can buy a planner much L2 here (issue 14's served-model target asks 15 % below the
blind planner).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch
from torch import nn

from prismad.data.world import ego_reaction_seconds
from prismad.errors import write_json
from prismad.eval.baselines import fit_minibatch
from prismad.eval.evaluate import score

KEYS = ("gt_ego_future", "gt_ego_future_mask", "gt_agent_future", "gt_agent_future_yaw",
        "gt_agent_future_mask", "gt_boxes", "gt_labels", "must_slow", "hazard", "turning")
AGENT_FEATURES = 9


def simulate_targets(split: str, scenes: range, progress: bool = False,
                     ego_reaction: float | None = None) -> dict[str, np.ndarray]:
    """Per-frame GT of ``scenes`` of ``split`` (``frame_targets`` form, plus command and ego
    status); ``ego_reaction``: the ego driver's reaction time (default: the world's)."""
    from prismad.data.dataset import SCENE_SAMPLES, frame_targets
    from prismad.data.groundtruth import frame_ground_truth
    from prismad.data.world import load_split_scene

    rec: dict[str, list] = {k: [] for k in KEYS + ("command", "ego_status")}
    for n, i in enumerate(scenes):
        scene = load_split_scene(split, i, ego_reaction=ego_reaction)
        for f in range(SCENE_SAMPLES):
            gt = frame_ground_truth(scene, f)
            t = frame_targets(gt)
            for k in KEYS:
                rec[k].append(t[k])
            rec["command"].append(gt["command"])
            rec["ego_status"].append(gt["ego_status"])
        if progress and (n + 1) % 40 == 0:
            print(f"{split}: {n + 1}/{len(scenes)} scenes", file=sys.stderr, flush=True)
    return {k: np.stack([np.asarray(x) for x in v]) for k, v in rec.items()}


def agent_features(t: dict, k: int) -> np.ndarray:
    """[N, k, 9] of the k nearest GT agents (``frame_targets`` sorts them by distance): x, y,
    vx, vy (scaled), sin / cos of the heading, length, class, present; zeros where none."""
    b, lab = t["gt_boxes"][:, :k], t["gt_labels"][:, :k]
    f = np.stack([b[..., 0] / 30, b[..., 1] / 10, b[..., 8] / 10, b[..., 9] / 10, b[..., 6], b[..., 7],
                  np.exp(b[..., 3]) / 5, lab / 10, np.ones_like(b[..., 0])], -1).astype(np.float32)
    f[lab < 0] = 0.0
    return f


LEAD_FEATURES = 4
LEAD_HALF_WIDTH = 1.6  # m: a box whose centre is this close to the ego's x axis is in its lane


def lead_features(t: dict) -> np.ndarray:
    """[N, 4] of the nearest GT box ahead in the ego's lane (centre ahead of the ego, within
    :data:`LEAD_HALF_WIDTH` of its axis): gap / 30, its velocity x / 10 and y / 10 (ego frame),
    present; zeros where none. What the ego's IDM itself follows, straight roads assumed."""
    b, lab = t["gt_boxes"], t["gt_labels"]
    ahead = (lab >= 0) & (b[..., 0] > 0.0) & (np.abs(b[..., 1]) < LEAD_HALF_WIDTH)
    x = np.where(ahead, b[..., 0], np.inf)
    j = np.argmin(x, axis=1)
    rows = np.arange(len(b))
    some = np.isfinite(x[rows, j])
    f = np.stack([x[rows, j] / 30, b[rows, j, 8] / 10, b[rows, j, 9] / 10, np.ones(len(b))], -1)
    f[~some] = 0.0
    return f.astype(np.float32)


class ScenePlanner(nn.Module):
    """An MLP on command + ego status, with (``agents``) a set encoder of the nearest GT boxes
    and / or (``lead``) the features of the GT lead box."""

    def __init__(self, status_dim: int, agents: bool, hidden: int = 256, steps: int = 6, lead: bool = False):
        super().__init__()
        self.steps, self.lead = steps, lead
        self.agent_net = nn.Sequential(nn.Linear(AGENT_FEATURES, 128), nn.ReLU(), nn.Linear(128, 128)) if agents else None
        width = 3 + status_dim + (128 if agents else 0) + (LEAD_FEATURES if lead else 0)
        self.net = nn.Sequential(nn.Linear(width, hidden), nn.ReLU(),
                                 nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, steps * 2))

    def forward(self, command, status, agents, lead=None):
        x = [nn.functional.one_hot(command, 3).float(), status]
        if self.lead:
            x.append(lead)
        if self.agent_net is not None:
            present = agents[..., -1:]
            # max over present agents; a frame without any gets zeros
            pooled = (self.agent_net(agents) - 1e4 * (1 - present)).max(1).values
            x.append(torch.where(present.any(1), pooled, torch.zeros_like(pooled)))
        return self.net(torch.cat(x, -1)).view(-1, self.steps, 2)


PLANNERS = {"blind": (False, False), "lead": (False, True), "agents": (True, False)}  # (set encoder, lead box)


def train_and_score(train: dict, val: dict, agents: bool, k: int, steps: int, seed: int = 0,
                    lead: bool = False) -> dict:
    """:func:`prismad.eval.baselines.fit_minibatch`: AdamW, one-cycle to 1e-3, ``steps``
    minibatches of 256, L1."""
    def tensors(t):
        return (torch.as_tensor(t["command"]).long(), torch.as_tensor(t["ego_status"]).float(),
                torch.as_tensor(agent_features(t, k)), torch.as_tensor(lead_features(t)))

    torch.manual_seed(seed)
    inputs = tensors(train)
    y = torch.as_tensor(train["gt_ego_future"]).float()
    m = torch.as_tensor(train["gt_ego_future_mask"]).float()[..., None]
    model = fit_minibatch(ScenePlanner(inputs[1].shape[1], agents, steps=y.shape[1], lead=lead), inputs, y, m, steps, seed)
    with torch.no_grad():
        plans = model(*tensors(val)).numpy()
    every, hazard = score(plans, val), score(plans, val, val["hazard"])
    return {"l2_avg": every["l2_avg"], "frames_with_collision": every["frames_with_collision"],
            "hazard_l2_avg": hazard["l2_avg"], "hazard_frames_with_collision": hazard["frames_with_collision"]}


def run(train_scenes: list[int], val_scenes: int = 40, agents: int = 16, steps: int = 4000,
        progress: bool = False, ego_reaction: float | None = None,
        planners: tuple[str, ...] = ("blind", "agents")) -> dict:
    ego_reaction = ego_reaction_seconds(ego_reaction)
    val = simulate_targets("val", range(val_scenes), progress, ego_reaction)
    full = simulate_targets("train", range(max(train_scenes)), progress, ego_reaction)
    frames = len(full["command"]) // max(train_scenes)
    rows = []
    for n in sorted(train_scenes):
        train = {key: v[: n * frames] for key, v in full.items()}
        for name in planners:
            use, lead = PLANNERS[name]
            r = {"train_scenes": n, "planner": name, **train_and_score(train, val, use, agents, steps, lead=lead)}
            rows.append(r)
            if progress:
                print(json.dumps(r), file=sys.stderr, flush=True)
    return {"val_scenes": val_scenes, "agents": agents, "steps": steps,
            "ego_reaction": ego_reaction, "rows": rows}


def markdown(report: dict) -> str:
    lines = ["| train scenes | planner | val L2 (m) / colliding | hazard L2 / colliding |", "|---|---|---|---|"]
    for r in report["rows"]:
        lines.append(f"| {r['train_scenes']} | {r['planner']} | {r['l2_avg']:.3f} / {r['frames_with_collision']} | "
                     f"{r['hazard_l2_avg']:.3f} / {r['hazard_frames_with_collision']} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--train-scenes", default="160", help="comma list of training-split sizes (scenes)")
    p.add_argument("--val-scenes", type=int, default=40)
    p.add_argument("--agents", type=int, default=16, help="nearest GT agents the agents planner reads")
    p.add_argument("--steps", type=int, default=4000, help="minibatches of 256 per planner")
    p.add_argument("--planners", default="blind,agents",
                   help=f"comma list of {', '.join(PLANNERS)} (lead: blind + the GT lead box in the ego's lane)")
    p.add_argument("--ego-reaction", type=float, default=None,
                   help="the ego driver's reaction time in s (default: the world's, prismad.data.world.EGO_REACTION)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", help="write the report here")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    try:
        sizes = [int(x) for x in args.train_scenes.split(",") if x.strip()]
    except ValueError:
        p.error(f"--train-scenes: expected a comma list of integers, got {args.train_scenes!r}")
    if not sizes or min(sizes) <= 0 or args.val_scenes <= 0 or args.agents <= 0 or args.steps <= 0:
        p.error("--train-scenes, --val-scenes, --agents and --steps must be positive")
    planners = tuple(x.strip() for x in args.planners.split(",") if x.strip())
    unknown = [x for x in planners if x not in PLANNERS]
    if unknown or not planners:
        p.error(f"--planners: unknown {', '.join(unknown) or '(none given)'}; use a comma list of {', '.join(PLANNERS)}")
    try:
        ego_reaction_seconds(args.ego_reaction, "--ego-reaction")
    except ValueError as exc:
        p.error(str(exc))
    torch.set_num_threads(args.threads)
    report = run(sizes, args.val_scenes, args.agents, args.steps, progress=not args.no_progress,
                 ego_reaction=args.ego_reaction, planners=planners)
    print(markdown(report), end="")
    write_json(args.json, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
