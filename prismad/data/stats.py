"""Statistics of a split of the synthetic world (fixed before anyone trains on it).

    python -m prismad.data.stats --split val --num-scenes 50 --json stats.json

Reports the share of LEFT / RIGHT / STRAIGHT commands, GT boxes per frame, how often the ego
must slow for an agent, the hazard manoeuvres (started per scene, share of scenes with one, and
the share of frames in the ``hazard`` evaluation subset), the share of scenes that turn at a junction, and the open-loop L2 /
collision rate of the constant-velocity planner (docs/ARCHITECTURE.md §3, via prismad.metrics).

"Must slow for an agent" (per frame): the ego's IDM acceleration with every agent in view is
at least 0.5 m/s^2 lower than with the traffic rules alone (curves, red lights), i.e. an
agent (lead vehicle, pedestrian, crossing traffic) is the binding constraint. Reported at the
frame itself and anywhere within the next 3 s (the planning horizon); also the share of
frames where the ego is actually braking (< -0.5 m/s^2) with an agent binding.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from prismad.config import COMMANDS
from prismad.data.groundtruth import frame_ground_truth
from prismad.data.world import SAMPLE_EVERY, SCENE_SAMPLES, load_split_scene

SLOW_THRESHOLD = 0.5  # m/s^2


def constant_velocity_plan(ego_status: np.ndarray) -> np.ndarray:
    """(6, 2): keep the current speed straight ahead (ego frame), 0.5 s ... 3.0 s."""
    t = np.arange(1, 7) * 0.5
    return np.stack([ego_status[6] * t, ego_status[7] * t], -1)


def split_stats(split: str, num_scenes: int, progress: bool = False) -> dict:
    from prismad.metrics import plan_collision, plan_l2

    from prismad.data.world import HAZARD_KINDS

    cmds, nboxes, slow_now, slow_3s, braking, stopped = [], [], [], [], [], []
    must_slow, hazard = [], []
    hz_started = {k: 0 for k in HAZARD_KINDS}
    hz_scenes = {k: 0 for k in HAZARD_KINDS}
    hz_frames_by_kind = {k: 0 for k in HAZARD_KINDS}
    preds, gts, masks, agents = [], [], [], []
    turned = 0
    it = range(num_scenes)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"stats {split}", unit="scene")
    for s in it:
        scene = load_split_scene(split, s)
        turned += int(scene.ego_turns)
        for k, c in scene.spec.extras.get("hazards", {}).items():
            hz_started[k] += c
            hz_scenes[k] += int(c > 0)
        inter = scene.ego_interaction
        agent_bound = (inter > SLOW_THRESHOLD) & (scene.ego_lead >= 0)
        for f in range(SCENE_SAMPLES):
            gt = frame_ground_truth(scene, f)
            i = f * SAMPLE_EVERY
            cmds.append(int(gt["command"]))
            nboxes.append(len(gt["boxes"]))
            slow_now.append(bool(agent_bound[i]))
            slow_3s.append(bool(agent_bound[i:i + 6 * SAMPLE_EVERY + 1].any()))
            braking.append(bool(agent_bound[i] and scene.ego[i, 4] < -SLOW_THRESHOLD))
            stopped.append(bool(scene.ego[i, 3] < 0.5))
            must_slow.append(bool(gt["must_slow"]))
            hazard.append(bool(gt["hazard"]))
            if gt["hazard"]:  # which manoeuvres the ego reacted to (a frame may count twice)
                j = slice(i, i + 6 * SAMPLE_EVERY + 1)
                lead = scene.ego_lead[j]
                hit = agent_bound[j] & (scene.ego[j, 4] < -SLOW_THRESHOLD) & (lead >= 0)
                codes = scene.hazard[np.arange(i, i + len(lead)), np.maximum(lead, 0)][hit]
                for c in set(codes[codes > 0].tolist()):
                    hz_frames_by_kind[HAZARD_KINDS[c - 1]] += 1
            preds.append(constant_velocity_plan(gt["ego_status"]))
            gts.append(gt["ego_future"])
            masks.append(gt["ego_future_mask"])
            agents.append((gt["agent_future"][:, :6], gt["agent_future_yaw"][:, :6],
                           gt["boxes"][:, 3:5], gt["agent_future_mask"][:, :6]))
    n = len(preds)
    a_max = max(1, max(len(a[0]) for a in agents))
    centers = np.zeros((n, a_max, 6, 2))
    yaws = np.zeros((n, a_max, 6))
    sizes = np.ones((n, a_max, 2))
    valid = np.zeros((n, a_max, 6), bool)
    for k, (c, y, sz, v) in enumerate(agents):
        centers[k, :len(c)], yaws[k, :len(c)], sizes[k, :len(c)], valid[k, :len(c)] = c, y, sz, v
    pred, gt, mask = np.stack(preds), np.stack(gts), np.stack(masks)
    l2 = plan_l2(pred, gt, mask)
    col = plan_collision(pred, gt, mask, centers, yaws, sizes, valid)
    cmds = np.array(cmds)
    return {
        "split": split,
        "num_scenes": num_scenes,
        "num_frames": n,
        "command_share": {name: float((cmds == i).mean()) for i, name in enumerate(COMMANDS)},
        "boxes_per_frame_mean": float(np.mean(nboxes)),
        "slow_for_agent_share": float(np.mean(slow_now)),
        "slow_for_agent_within_3s_share": float(np.mean(slow_3s)),
        "braking_for_agent_share": float(np.mean(braking)),
        "ego_stopped_share": float(np.mean(stopped)),
        "must_slow_share": float(np.mean(must_slow)),
        "hazard_share": float(np.mean(hazard)),
        "hazards": {
            "started_per_scene": {k: v / max(num_scenes, 1) for k, v in hz_started.items()},
            "scene_share": {k: v / max(num_scenes, 1) for k, v in hz_scenes.items()},
            "hazard_frames_by_kind": hz_frames_by_kind,
        },
        "turning_scene_share": turned / max(num_scenes, 1),
        "constant_velocity": {
            "l2_1s": l2["l2_1s"], "l2_2s": l2["l2_2s"], "l2_3s": l2["l2_3s"], "l2_avg": l2["l2_avg"],
            "collision_1s": col["collision_1s"], "collision_2s": col["collision_2s"],
            "collision_3s": col["collision_3s"], "collision_avg": col["collision_avg"],
            "gt_collision_per_step": col["gt_collision_per_step"],
        },
        "definitions": {
            "must_slow": "GT must_slow flag: within 3 s the ego brakes < -0.5 m/s^2 with an agent binding",
            "hazard": "GT hazard flag: must_slow where the binding agent is in a hazard manoeuvre "
                      "(prismad.data.groundtruth.hazard_for_agent)",
            "hazards.started_per_scene": "manoeuvres started in the 20 s of scene (or ongoing at its start), per scene",
            "slow_for_agent": "IDM accel with agents >= 0.5 m/s^2 below rules-only accel, an agent binding",
            "boxes_per_frame": "GT boxes within |x|,|y| <= 55 m of the ego",
            "constant_velocity": "current speed straight ahead; docs/ARCHITECTURE.md §3 running-mean L2 (m) and collision (%)",
        },
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m prismad.data.stats",
                                description="Statistics of a split of the synthetic world.")
    p.add_argument("--split", default="val", choices=("train", "val", "test", "turning"))
    p.add_argument("--num-scenes", type=int, default=50)
    p.add_argument("--json", default=None, metavar="PATH")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.num_scenes < 1:
        p.error("--num-scenes must be >= 1")
    out = split_stats(args.split, args.num_scenes, progress=not args.no_progress)
    text = json.dumps(out, indent=2)
    print(text)
    if args.json:
        from pathlib import Path

        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
