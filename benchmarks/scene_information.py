"""How much does the scene tell about the ego's future beyond its own status? On ground truth.

    python -m benchmarks.scene_information --train-scenes 160,640,1280 \\
        --json benchmarks/results/scene_information.json

Two MLPs, trained the same way on the synthetic world's training scenes and scored on the val
split (docs/ARCHITECTURE.md §3 L2 and colliding frames, overall and on the ``hazard`` subset):

- ``blind``: command + ego status (the served model's inputs without the cameras);
- ``agents``: the same plus the *true* boxes of the nearest ``--agents`` agents (position,
  velocity, heading, size, class; a shared per-agent MLP, max-pooled: a set encoder), what a
  perfect detector and tracker would give the planner.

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

from prismad.errors import write_json
from prismad.eval.baselines import fit_minibatch
from prismad.eval.evaluate import score

KEYS = ("gt_ego_future", "gt_ego_future_mask", "gt_agent_future", "gt_agent_future_yaw",
        "gt_agent_future_mask", "gt_boxes", "gt_labels", "must_slow", "hazard", "turning")
AGENT_FEATURES = 9


def simulate_targets(split: str, scenes: range, progress: bool = False) -> dict[str, np.ndarray]:
    """Per-frame GT of ``scenes`` of ``split`` (``frame_targets`` form, plus command and ego status)."""
    from prismad.data.dataset import SCENE_SAMPLES, frame_targets
    from prismad.data.groundtruth import frame_ground_truth
    from prismad.data.world import load_split_scene

    rec: dict[str, list] = {k: [] for k in KEYS + ("command", "ego_status")}
    for n, i in enumerate(scenes):
        scene = load_split_scene(split, i)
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


class ScenePlanner(nn.Module):
    def __init__(self, status_dim: int, agents: bool, hidden: int = 256, steps: int = 6):
        super().__init__()
        self.steps = steps
        self.agent_net = nn.Sequential(nn.Linear(AGENT_FEATURES, 128), nn.ReLU(), nn.Linear(128, 128)) if agents else None
        self.net = nn.Sequential(nn.Linear(3 + status_dim + (128 if agents else 0), hidden), nn.ReLU(),
                                 nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, steps * 2))

    def forward(self, command, status, agents):
        x = [nn.functional.one_hot(command, 3).float(), status]
        if self.agent_net is not None:
            present = agents[..., -1:]
            # max over present agents; a frame without any gets zeros
            pooled = (self.agent_net(agents) - 1e4 * (1 - present)).max(1).values
            x.append(torch.where(present.any(1), pooled, torch.zeros_like(pooled)))
        return self.net(torch.cat(x, -1)).view(-1, self.steps, 2)


def train_and_score(train: dict, val: dict, agents: bool, k: int, steps: int, seed: int = 0) -> dict:
    """:func:`prismad.eval.baselines.fit_minibatch`: AdamW, one-cycle to 1e-3, ``steps``
    minibatches of 256, L1."""
    def tensors(t):
        return (torch.as_tensor(t["command"]).long(), torch.as_tensor(t["ego_status"]).float(),
                torch.as_tensor(agent_features(t, k)))

    torch.manual_seed(seed)
    inputs = tensors(train)
    y = torch.as_tensor(train["gt_ego_future"]).float()
    m = torch.as_tensor(train["gt_ego_future_mask"]).float()[..., None]
    model = fit_minibatch(ScenePlanner(inputs[1].shape[1], agents, steps=y.shape[1]), inputs, y, m, steps, seed)
    with torch.no_grad():
        plans = model(*tensors(val)).numpy()
    every, hazard = score(plans, val), score(plans, val, val["hazard"])
    return {"l2_avg": every["l2_avg"], "frames_with_collision": every["frames_with_collision"],
            "hazard_l2_avg": hazard["l2_avg"], "hazard_frames_with_collision": hazard["frames_with_collision"]}


def run(train_scenes: list[int], val_scenes: int = 40, agents: int = 16, steps: int = 4000,
        progress: bool = False) -> dict:
    val = simulate_targets("val", range(val_scenes), progress)
    full = simulate_targets("train", range(max(train_scenes)), progress)
    frames = len(full["command"]) // max(train_scenes)
    rows = []
    for n in sorted(train_scenes):
        train = {key: v[: n * frames] for key, v in full.items()}
        for name, use in (("blind", False), ("agents", True)):
            r = {"train_scenes": n, "planner": name, **train_and_score(train, val, use, agents, steps)}
            rows.append(r)
            if progress:
                print(json.dumps(r), file=sys.stderr, flush=True)
    return {"val_scenes": val_scenes, "agents": agents, "steps": steps, "rows": rows}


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
    torch.set_num_threads(args.threads)
    report = run(sizes, args.val_scenes, args.agents, args.steps, progress=not args.no_progress)
    print(markdown(report), end="")
    write_json(args.json, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
