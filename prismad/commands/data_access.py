"""``--data`` for the commands: :func:`prismad.data.access.open_split` (re-exported here) and
the periodic validation callback of training."""

from __future__ import annotations

from prismad.config import ModelConfig
from prismad.data.access import open_split

__all__ = ["open_split", "val_callback"]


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
