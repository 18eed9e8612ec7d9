"""Resolve a ``--data`` argument to a dataset: the synthetic world's cache (generated on first
use) or nuScenes. One place, so ``train``, ``eval`` and ``bench`` agree on where data lives."""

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


def val_callback(data: str, cfg: ModelConfig, num_scenes: int):
    """A function model -> small val figures, for periodic validation during training."""
    from prismad.eval.evaluate import collect, ground_truth, score

    val = open_split(data, "val", cfg, num_scenes)

    def run(model) -> dict:
        was_training = model.training
        rec = collect(model, val, top_k=3, progress=False)
        gt = ground_truth(val, rec["index"])
        model.train(was_training)
        s = score(rec["plan"], gt)
        return {"l2_avg": s["l2_avg"], "collision_avg": s["collision_avg"]}

    return run
