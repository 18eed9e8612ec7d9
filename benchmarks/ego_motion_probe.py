"""How far the ego's own motion alone can take a planner without ego status (the paper
protocol): the blind MLP of ``prismad eval --baselines`` (command + a per-frame vector, trained on
the train split) fed, instead of the ego status, the ego motion the model itself can read from
``ego2world`` (``prismad.model.partition.ego_motion_from``: the mean velocity and yaw rate over a
frame interval) over the last 1, 2 or 4 intervals (two give the acceleration; the paper-protocol
config's ``planner.ego_motion_history``: docs/ARCHITECTURE.md, "Ego motion history"), and the
ego status itself for reference. Each input is trained twice: as ``--baselines`` trains it
(full batch, 400 Adam steps) and with 4,000 minibatch steps (``train_blind_planner(schedule=
"minibatch")``). Constant velocity, which knows the current speed exactly, is the reference of
issue 14's target (L2 <= 0.5x constant velocity's).

    python -m benchmarks.ego_motion_probe --json benchmarks/results/ego_motion_probe.json
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from prismad.config import EGO_MOTION_DIM, get_config
from prismad.data.dataset import open_synthetic
from prismad.errors import write_json
from prismad.eval.baselines import blind_plans, train_blind_planner
from prismad.eval.evaluate import constant_velocity_plans, ground_truth, score
from prismad.model.partition import ego_motion_from


def ego_motion(targets: dict, lag: int) -> np.ndarray:
    """[N, 4] ego motion over the frame interval ``lag`` intervals back (lag 1: the last one,
    from frame t-1 to t; lag 2: from t-2 to t-1, in frame t-2's axes, as the model's state
    keeps it), zeros where the scene has no such interval, from the split's poses in frame order."""
    e2w = torch.as_tensor(np.asarray(targets["ego2world"]), dtype=torch.float64)
    frame = np.asarray(targets["frame_index"])
    valid = torch.as_tensor(frame >= lag)
    end = torch.where(valid[:, None, None], torch.roll(e2w, lag - 1, 0), e2w)
    start = torch.where(valid[:, None, None], torch.roll(e2w, lag, 0), e2w)
    prev2cur = torch.linalg.solve(end, start)
    dt = torch.as_tensor(np.asarray(targets["dt"]), dtype=torch.float64)
    dt = torch.where(valid, torch.roll(dt, lag - 1, 0), dt)
    return ego_motion_from(prev2cur, dt, valid).float().numpy()


def features(targets: dict, intervals: int) -> np.ndarray:
    """[N, 4 * intervals]: the last ``intervals`` intervals' motion, oldest first."""
    return np.concatenate([ego_motion(targets, lag) for lag in range(intervals, 0, -1)], 1)


INPUTS = (("ego status (the served model's input)", None), ("ego motion, one interval", 1),
          ("ego motion, two intervals", 2), ("ego motion, four intervals", 4))
SCHEDULES = (("full-batch", 400), ("minibatch", 4000))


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

    def vector(t, intervals):
        return t["ego_status"] if intervals is None else features(t, intervals)

    rows = []
    for label, intervals in INPUTS:
        for schedule, steps in SCHEDULES:
            model = train_blind_planner(train_t["command"], vector(train_t, intervals), train_t["gt_ego_future"],
                                        train_t["gt_ego_future_mask"], epochs=steps, schedule=schedule)
            for name in ("val", "test"):
                t, gt = splits[name]
                s = score(blind_plans(model, t["command"], vector(t, intervals)), gt)
                cv = score(constant_velocity_plans(gt), gt)
                rows.append({"input": label, "training": f"{schedule}, {steps} steps", "split": name,
                             "l2_avg": s["l2_avg"], "frames_with_collision": s["frames_with_collision"],
                             "cv_l2_avg": cv["l2_avg"], "x_cv": round(s["l2_avg"] / cv["l2_avg"], 3)})
                print(json.dumps(rows[-1]), flush=True)
    write_json(args.json, {"ego_motion_dim": EGO_MOTION_DIM, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
