"""Sequence lanes: each batch row is one scene advancing frame by frame.

The temporal state of a row is the state its lane left after the previous frame; a lane that
starts a new scene resets it (``state_valid = False``). The schedule is a pure function of
(scene lengths, lanes, seed, epoch, rank), so resuming replays exactly the same batches.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
