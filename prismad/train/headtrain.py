"""Planner training on cached perception outputs (``prismad train --freeze-perception``).

With perception frozen, everything the planning step reads (detection and map instances, the
ego token, and the perception-level history the temporal state carries) is a fixed function of
a frame and the frames before it. :func:`cache_perception` computes it once per split, in
sequence order with the state carried exactly as in training and serving; the planners are
then trained on shuffled frames of that cache, at a small fraction of the cost of running the
cameras through the backbone every step. Because the outputs are exactly those of the full
model, a checkpoint trained this way is an ordinary checkpoint, and the head's validation
figures are the full model's.

Stage 3 freezes perception anyway (the paper), so it gains the same speed; stages 1 (continuing
a trained base planner) and 2 (the experts) keep perception fixed only when asked: the paper
does not say whether perception still trains in stage 2.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch

from prismad.errors import replace_atomically
from prismad.eval.evaluate import ground_truth, score
from prismad.sequences import run_sequences
from prismad.model.fusion import select_command
from prismad.model.prismad import Perception, plan_step_from, sanitize_state
from prismad.train.losses import detection_loss
from prismad.train.trainer import Trainer, detection_targets, planner_terms

# Per frame, the cache holds the fields of Perception (what the planning step reads of perception),
# "det_assign" (the GT box matched to each detection instance, -1: none; for the motion loss)
# and these targets.
# What the planner losses and the metrics read from the targets, per frame.
TARGET_KEYS = (
    "command", "ego_status", "gt_ego_status", "gt_ego_future", "gt_ego_future_mask",
    "gt_agent_future", "gt_agent_future_mask", "gt_boxes", "gt_labels",
)
# 2: det_assign matches observed boxes only (docs/ARCHITECTURE.md, "Observed boxes");
# 3: the ego's motion history (Perception.ego_motion)
CACHE_FORMAT = 3
DEFAULT_CACHE_ROOT = Path("cache") / "perception"  # for datasets without a cache directory


def perception_hash(model) -> str:
    """sha256 over the perception modules' parameters and buffers (and the length of the ego
    motion history the cache holds): a cache is valid for exactly these weights."""
    # the cached ego motion history has the config's length: part of the key
    h = hashlib.sha256(f"format{CACHE_FORMAT}-motion{model.cfg.ego_motion_rows}".encode())
    for module in model.perception_modules():
        for name, t in sorted(module.state_dict().items()):
            h.update(name.encode())
            h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


@torch.no_grad()
def cache_perception(model, dataset, lanes: int = 32, progress: bool = True) -> dict[str, torch.Tensor]:
    """Run ``model`` over ``dataset`` in sequence order; per-frame perception outputs and targets."""
    was_training = model.training
    model.eval()
    store: dict[str, torch.Tensor] = {}
    n = len(dataset)
    for slots, batch, st, _, aux in run_sequences(model, dataset, lanes=lanes, progress=progress,
                                                  desc="perception cache"):
        labels = detection_targets(batch, model.cfg.detection.range_xy)
        _, assign = detection_loss(aux["det"]["layers"][-1:], batch["gt_boxes"], labels)
        rec = {**Perception.of(aux, sanitize_state(st, st["valid"])).tensors(), "det_assign": assign}
        index = torch.tensor([s.index for s in slots])
        rec = {k: v.cpu() for k, v in rec.items()}  # the cache lives on the host
        for k, v in rec.items():
            if k not in store:
                store[k] = torch.zeros((n, *v.shape[1:]), dtype=v.dtype)
            store[k][index] = v
    targets = dataset.all_targets()
    for k in TARGET_KEYS:
        store[k] = torch.as_tensor(np.asarray(targets[k]))
    model.train(was_training)
    return store


def load_or_build_cache(model, dataset, cache_root: str | Path | None = None, lanes: int = 32,
                        progress: bool = True) -> dict[str, torch.Tensor]:
    """The perception cache of ``dataset`` for the model's perception weights: loaded when it
    exists, built and saved otherwise. It lives beside the dataset's own cache (or in
    ``cache_root``, default ``cache/perception``), named by the weights' hash."""
    key = perception_hash(model)[:16]
    root = cache_root or getattr(dataset, "cache_dir", None) or DEFAULT_CACHE_ROOT
    path = Path(root) / f"perception-{len(dataset)}-{key}.pt"
    if path.is_file():
        cache = torch.load(path, map_location="cpu", weights_only=True)
        if len(cache["command"]) == len(dataset):
            return cache
    cache = cache_perception(model, dataset, lanes=lanes, progress=progress)
    # two trainings of the same perception (the recipe's two variants) may build it at once
    replace_atomically(path, lambda f: torch.save(cache, f))
    return cache


def head_forward(model, frames: dict, top_k: int, execution: str = "sparse"):
    """The planning step (``PrismAD.plan_step``) on a batch of cached frames, every expert allowed."""
    b = frames["command"].shape[0]
    dev = frames["command"].device
    top = torch.full((b,), int(top_k), dtype=torch.long, device=dev)
    mask = torch.ones((b, 3), dtype=torch.bool, device=dev)
    return plan_step_from(model, frames, frames["command"], frames["ego_status"], top, mask, execution)


def head_terms(model, frames: dict, stage: int, top_k: int, collision_weight: float = 0.0) -> dict:
    step = head_forward(model, frames, top_k)
    return planner_terms(step.agents["index"], step.agents["anchor"][..., 0:2], frames["det_assign"],
                         step.per_expert, step.fused, frames, stage, collision_weight)


@torch.no_grad()
def head_plans(model, cache: dict, top_k: int = 3, batch_size: int = 256) -> np.ndarray:
    """The selected plan [N, S, 2] of every cached frame (the full model's, exactly)."""
    was_training = model.training
    model.eval()
    n = len(cache["command"])
    plans = []
    for start in range(0, n, batch_size):
        frames = {k: v[start:start + batch_size].to(model.plan_anchors.device) for k, v in cache.items()}
        step = head_forward(model, frames, top_k)
        plan, _, _ = select_command(step.fused["plan"], step.fused["plan_prob"], frames["command"])
        plans.append(plan.cpu().numpy())
    model.train(was_training)
    return np.concatenate(plans)


def head_val_callback(model, dataset, progress: bool = True):
    """model -> val L2/collision from the cached val perception (same weights as ``model``'s)."""
    cache = load_or_build_cache(model, dataset, progress=progress)
    gt = ground_truth(dataset, np.arange(len(dataset)))

    def run(m) -> dict:
        s = score(head_plans(m, cache), gt)
        return {"l2_avg": s["l2_avg"], "collision_avg": s["collision_avg"]}

    return run


class HeadTrainer(Trainer):
    """:class:`Trainer` over shuffled cached frames; the planner(s) or the router train."""

    def __init__(self, *args, batch_size: int = 64, cache_root: str | Path | None = None, **kw):
        self.batch_size = batch_size
        super().__init__(*args, **kw)
        if self.world > 1:
            raise ValueError("--freeze-perception trains on one process (it is fast enough)")
        if self.sc.stage in (1, 2) and not self.sc.freeze_perception:
            raise ValueError("HeadTrainer trains stages 1-2 only with frozen perception")
        self.cache = load_or_build_cache(self.model, self.data, cache_root, progress=self.progress)

    def epoch_schedule(self, epoch: int) -> list:
        n = len(self.cache["command"])
        order = np.random.default_rng([self.sc.seed, epoch, 7]).permutation(n)
        return [order[i:i + self.batch_size] for i in range(0, n - self.batch_size + 1, self.batch_size)]

    def train_step(self, rows) -> dict:
        index = torch.as_tensor(rows)
        frames = {k: v[index].to(self.device, non_blocking=True) for k, v in self.cache.items()}
        self.model.train()
        for module in self.model.perception_modules():
            module.eval()
        top_k = self.sc.train_top_k if self.sc.stage == 3 else 3
        return self.optimise(head_terms(self.model, frames, self.sc.stage, top_k, self.sc.collision_weight))
