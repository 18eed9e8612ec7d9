"""Sequence lanes: each batch row is one scene advancing frame by frame.

The temporal state of a row is the state its lane left after the previous frame; a lane that
starts a new scene resets it (``state_valid = False``). The schedule is a pure function of
(scene lengths, lanes, seed, epoch, rank), so resuming replays exactly the same batches.

Training (``prismad.train``) and evaluation (``prismad.eval``) both stand on this module:
:func:`lane_schedule` orders the frames, :func:`collate` and :func:`model_inputs` turn dataset
items into the model's docs/ARCHITECTURE.md §4 inputs, :func:`run_sequences` runs a model over
a split with its state carried.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm


@dataclass(frozen=True)
class Slot:
    lane: int
    index: int  # dataset index of the frame
    first: bool  # first frame of its scene in this lane


def lane_schedule(scenes: list[list[int]], lanes: int, seed: int, epoch: int,
                  rank: int = 0, world: int = 1, shuffle: bool = True) -> list[list[Slot]]:
    """Steps of one epoch for this rank; every rank gets the same number of steps."""
    order = np.arange(len(scenes))
    if shuffle:
        order = np.random.default_rng([seed, epoch]).permutation(len(scenes))
    per_rank = [_schedule([scenes[i] for i in order[r::world]], lanes) for r in range(world)]
    steps = min(len(s) for s in per_rank)  # equal step counts keep distributed ranks in step
    return per_rank[rank][:steps]


def _schedule(scenes: list[list[int]], lanes: int) -> list[list[Slot]]:
    queue = list(scenes)
    current: list[list[int] | None] = [None] * lanes
    pos = [0] * lanes
    steps = []
    while True:
        row = []
        for lane in range(lanes):
            if current[lane] is None or pos[lane] >= len(current[lane]):
                current[lane] = queue.pop(0) if queue else None
                pos[lane] = 0
            if current[lane] is None:
                continue
            row.append(Slot(lane, current[lane][pos[lane]], pos[lane] == 0))
            pos[lane] += 1
        if not row:
            return steps
        steps.append(row)


def collate(items: list[dict]) -> dict:
    out = {}
    for k in items[0]:
        v = items[0][k]
        if isinstance(v, torch.Tensor):
            out[k] = torch.stack([it[k] for it in items])
        elif isinstance(v, (int, float, bool)):
            out[k] = torch.tensor([it[k] for it in items])
    return out


def model_inputs(batch: dict, top_k: int, expert_mask=(True, True, True)) -> dict:
    """The model's docs/ARCHITECTURE.md §4 inputs from a collated dataset batch, with routing for every row."""
    from prismad.data.dataset import INPUT_KEYS

    b = batch["images"].shape[0]
    dev = batch["images"].device  # routing inputs on the batch's device
    inputs = {k: batch[k] for k in INPUT_KEYS}
    inputs["top_k"] = torch.full((b,), int(top_k), dtype=torch.long, device=dev)
    inputs["expert_mask"] = torch.tensor([list(expert_mask)] * b, dtype=torch.bool, device=dev)
    return inputs


@torch.no_grad()
def run_sequences(model, dataset, top_k: int = 3, expert_mask=(True, True, True), lanes: int = 8,
                  execution: str = "sparse", scenes: list[list[int]] | None = None, progress: bool = True,
                  desc: str = "eval"):
    """Run ``model`` over the scenes (default: all of ``dataset``'s) on sequence lanes, the
    temporal state carried frame by frame (reset at each scene's first frame), as in serving.
    Yields ``(slots, batch, state, out, aux)`` per step; ``state`` is what the step read."""
    schedule = lane_schedule(dataset.scene_frames if scenes is None else scenes, lanes, seed=0, epoch=0,
                             shuffle=False)
    from prismad.devices import to_device

    carried = model.initial_state(lanes)  # on the model's device, as every batch below
    dev = model.plan_anchors.device
    for slots in tqdm(schedule, desc=desc, disable=not progress, dynamic_ncols=True, leave=False):
        lane_idx = torch.tensor([s.lane for s in slots], device=dev)
        batch = to_device(collate([dataset[s.index] for s in slots]), dev)
        st = {k: v[lane_idx] for k, v in carried.items()}
        st["valid"] = st["valid"] & ~torch.tensor([s.first for s in slots], device=dev)
        out, new_state, aux = model(model_inputs(batch, top_k, expert_mask), st, execution=execution)
        for k, v in new_state.items():
            carried[k][lane_idx] = v
        yield slots, batch, st, out, aux

