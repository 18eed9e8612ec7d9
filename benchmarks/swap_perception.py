"""A stage-1 checkpoint with the planner side of one checkpoint and the perception of another.

    python -m benchmarks.swap_perception --planner checkpoints/tiny/stage1 \\
        --perception runs/vel4x4/stage1 --out runs/vel4x4/merged

The README's velocity experiments (issue 14) train a base planner on a fine-tuned perception
starting from the shipped planner: this writes that starting point. Perception is what
``PrismAD.perception_modules`` names (image encoder, detection and map heads, the ego
encoder), weights and batch-norm statistics; everything else (partition, base planner, plan
and motion anchors, experts, router) and the config come from ``--planner``. The two
perceptions must have the same shapes. ``--keep ego_encoder`` keeps named perception modules
from ``--planner`` instead (e.g. the ego encoder that a planner without ego status reads its
own motion from).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def perception_prefixes(model) -> tuple[str, ...]:
    """State-dict prefixes of the modules ``model.perception_modules()`` names."""
    modules = model.perception_modules()
    return tuple(f"{name}." for name, m in model.named_children() if any(m is p for p in modules))


def swap(planner: str, perception: str, out: str, keep: tuple[str, ...] = ()) -> int:
    """Write the merged checkpoint to ``out``; returns the number of tensors taken from
    ``perception``. ``keep``: perception modules (by attribute name) left as ``planner`` has
    them. ValueError when the perceptions do not fit each other or ``keep`` names no
    perception module."""
    from prismad.checkpoint import load_model, load_state_dict, save_checkpoint

    model = load_model(planner, stages=(1,))
    prefixes = perception_prefixes(model)
    unknown = [k for k in keep if f"{k}." not in prefixes]
    if unknown:
        names = ", ".join(p[:-1] for p in prefixes)
        raise ValueError(f"--keep {unknown[0]!r} is not a perception module (one of {names})")
    prefixes = tuple(p for p in prefixes if p[:-1] not in keep)
    own = model.state_dict()
    theirs = {k: v for k, v in load_state_dict(perception).items() if k.startswith(prefixes)}
    mine = {k for k in own if k.startswith(prefixes)}
    if set(theirs) != mine:
        diff = sorted(set(theirs) ^ mine)
        raise ValueError(f"the perceptions differ in their tensors ({len(diff)}, e.g. {diff[0]})")
    bad = [k for k, v in theirs.items() if v.shape != own[k].shape]
    if bad:
        raise ValueError(f"the perceptions differ in shape: {bad[0]} {tuple(theirs[bad[0]].shape)} "
                         f"against {tuple(own[bad[0]].shape)}")
    model.load_state_dict(theirs, strict=False)
    meta_path = Path(planner) / "meta.json"
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    meta["stage"] = 1
    meta["swapped_perception"] = {"planner_from": str(planner), "perception_from": str(perception),
                                  "kept_from_planner": list(keep)}
    save_checkpoint(model, out, meta=meta)
    return len(theirs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.swap_perception", description=__doc__.split("\n")[0])
    ap.add_argument("--planner", required=True, help="stage-1 checkpoint whose planner side and config are kept")
    ap.add_argument("--perception", required=True, help="checkpoint (any stage) whose perception is taken")
    ap.add_argument("--out", required=True, help="directory of the merged stage-1 checkpoint")
    ap.add_argument("--keep", default="", metavar="MODULES",
                    help="perception modules kept from --planner, comma-separated (e.g. ego_encoder)")
    args = ap.parse_args(argv)
    for c in (args.planner, args.perception):
        if not (Path(c) / "model.safetensors").is_file():
            print(f"swap_perception: no checkpoint at {c} (model.safetensors not found)", file=sys.stderr)
            return 2
    from prismad.checkpoint import CheckpointStageError

    try:
        n = swap(args.planner, args.perception, args.out, tuple(k for k in args.keep.split(",") if k))
    except (ValueError, CheckpointStageError) as exc:
        print(f"swap_perception: {exc}", file=sys.stderr)
        return 2
    print(f"{args.out}: planner of {args.planner}, perception of {args.perception} ({n} tensors)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
