"""How far the ego's own motion alone can take a planner without ego status (the paper
protocol): the blind MLP of ``prismad eval --baselines`` (command + a 10-d input, trained the
same way on the train split) fed, instead of the ego status, the ego motion the model itself
can read from ``ego2world`` (``prismad.model.partition.ego_motion_from``: the mean velocity and
yaw rate over the last frame interval), over one interval or over the last two (the second
gives the acceleration). Constant velocity, which knows the current speed exactly, is the
reference of issue 14's target (L2 <= 0.5x constant velocity's).

    python -m benchmarks.ego_motion_probe --json benchmarks/results/ego_motion_probe.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from prismad.config import EGO_STATUS_DIM, get_config
from prismad.data.dataset import open_synthetic
from prismad.eval.baselines import blind_plans, train_blind_planner
from prismad.eval.evaluate import constant_velocity_plans, ground_truth, score
from prismad.model.partition import EGO_MOTION_DIM, ego_motion_from


def ego_motion(targets: dict, lag: int) -> np.ndarray:
    """[N, 4] ego motion over the ``lag`` frame intervals before each frame (zeros where the
    scene has fewer frames before it), from the split's poses in frame order."""
    e2w = torch.as_tensor(np.asarray(targets["ego2world"]), dtype=torch.float64)
    frame = np.asarray(targets["frame_index"])
    valid = torch.as_tensor(frame >= lag)
    prev = torch.where(valid[:, None, None], torch.roll(e2w, lag, 0), e2w)
    prev2cur = torch.linalg.solve(e2w, prev)
    dt = torch.as_tensor(np.asarray(targets["dt"]), dtype=torch.float64) * lag
    return ego_motion_from(prev2cur, dt, valid).float().numpy()


def features(targets: dict, lags: tuple[int, ...]) -> np.ndarray:
    parts = [ego_motion(targets, lag) for lag in lags]
    x = np.concatenate(parts, 1)
    if x.shape[1] > EGO_STATUS_DIM:
        raise ValueError("too many lags for the blind planner's input")
    return np.concatenate([x, np.zeros((len(x), EGO_STATUS_DIM - x.shape[1]), np.float32)], 1)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    cfg = get_config("tiny")
    splits = {}
    for name in ("train", "val", "test"):
        ds = open_synthetic(name, cfg, progress=False)
        splits[name] = (ds.all_targets(), ground_truth(ds, np.arange(len(ds))))
    train_t, _ = splits["train"]
    rows = []
    for label, lags in (("one interval", (1,)), ("two intervals", (1, 2))):
        model = train_blind_planner(train_t["command"], features(train_t, lags), train_t["gt_ego_future"],
                                    train_t["gt_ego_future_mask"])
        for name in ("val", "test"):
            t, gt = splits[name]
            s = score(blind_plans(model, t["command"], features(t, lags)), gt)
            cv = score(constant_velocity_plans(gt), gt)
            rows.append({"input": f"command + ego motion, {label}", "split": name, "l2_avg": s["l2_avg"],
                         "frames_with_collision": s["frames_with_collision"], "cv_l2_avg": cv["l2_avg"],
                         "x_cv": round(s["l2_avg"] / cv["l2_avg"], 3)})
    out = {"ego_motion_dim": EGO_MOTION_DIM, "rows": rows}
    print(json.dumps(out, indent=2))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
