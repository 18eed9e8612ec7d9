"""Resolve a ``--data`` argument to a dataset: the synthetic world's cache (generated on first
use) or nuScenes. One place, so ``train``, ``eval`` and ``bench`` agree on where data lives."""

from __future__ import annotations

from pathlib import Path

from prismad.config import ModelConfig

# Scenes per split of the default synthetic world (40 frames each at 2 Hz).
DEFAULT_SCENES = {"train": 160, "val": 40, "test": 40, "turning": 17}
CACHE_ROOT = Path("cache") / "synthetic"


def synthetic_cache_dir(root: Path, split: str, num: int, cfg: ModelConfig) -> Path:
    return root / f"{cfg.image_width}x{cfg.image_height}" / f"{split}-{num}"


def open_split(data: str, split: str, cfg: ModelConfig, num_scenes: int | None = None, progress: bool = True):
    kind, _, arg = data.partition(":")
    if kind == "synthetic":
        from prismad.data.dataset import CachedWorldDataset, generate_split

        if split not in DEFAULT_SCENES:
            raise ValueError(f"unknown split {split!r}: use one of {sorted(DEFAULT_SCENES)}")
        num = num_scenes or DEFAULT_SCENES[split]
        root = Path(arg) if arg else CACHE_ROOT
        d = synthetic_cache_dir(root, split, num, cfg)
        import torch.distributed as dist

        distributed = dist.is_available() and dist.is_initialized()
        if (not distributed or dist.get_rank() == 0) and not (d / "meta.json").is_file():
            generate_split(split, num, d, cfg.image_height, cfg.image_width, progress=progress)
        if distributed:
            dist.barrier()  # the other ranks wait for rank 0's cache
        try:
            return CachedWorldDataset(d)
        except ValueError:  # an old cache version: rebuild it
            generate_split(split, num, d, cfg.image_height, cfg.image_width, progress=progress)
            return CachedWorldDataset(d)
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
