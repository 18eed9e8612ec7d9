"""Resolve a ``--data`` argument to a dataset: the synthetic world's cache (generated on first
use) or nuScenes. One place, so ``train``, ``eval``, ``bench`` and the benchmarks agree on
where data lives."""

from __future__ import annotations

from pathlib import Path

from prismad.config import ModelConfig


def open_split(data: str, split: str, cfg: ModelConfig, num_scenes: int | None = None, progress: bool = True):
    kind, _, arg = data.partition(":")
    if kind == "synthetic":
        from prismad.data.dataset import open_synthetic

        return open_synthetic(split, cfg, Path(arg) if arg else None, num_scenes, progress)
    if kind == "nuscenes":
        # nuscenes:ROOT[@v1.0-mini|@v1.0-trainval] (see prismad/data/nuscenes.py)
        from prismad.data.nuscenes import open_nuscenes

        return open_nuscenes(arg, split, cfg.image_height, cfg.image_width, num_scenes, progress)
    raise ValueError(f"unknown --data {data!r}: use 'synthetic', 'synthetic:CACHE_DIR' or 'nuscenes:ROOT[@VERSION]'")
