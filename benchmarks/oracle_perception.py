"""How far would the planner get with perfect perception? Stage-1 planners on oracle instances.

    python -m benchmarks.oracle_perception --checkpoint checkpoints/tiny/stage1 \\
        --variants none,det,map,both --epochs 30 --json benchmarks/results/oracle_tiny.json

The planner reads perception through the cached per-frame instances of head training
(``prismad/train/headtrain.py``). Here the cache is edited so that the instances are the ground
truth, and the base planner of ``--checkpoint`` continues on it exactly as ``prismad train
--freeze-perception`` does (same steps, learning rate and batches), once per variant:

- ``none``: the cache as it is (the control: the planner on its own perception);
- ``det``: the detection instances are the GT boxes the detector learns (observed, in range):
  each box the matching already gave a query keeps it, every other box takes a free query; the
  query's box is the GT box (position, size, heading, *velocity*), its class score the GT class,
  its confidence 1 less a thousandth per metre of distance (the planner's nearest agents come
  first); every other query gets confidence 0. The query's image feature stays what perception
  computed (the oracle is the geometry and the class, not the appearance);
- ``map``: the map instances are the GT polylines in the same way (by label order; the map
  cache holds no assignment), the rest confidence 0;
- ``both``: the two together.

Then the plans on the val split (the val cache edited alike): L2, collision rate, colliding
frames, overall and on the ``hazard`` subset. A large gain of ``det`` / ``both`` over ``none``
says the planner can use better perception; none says it could not use it even perfect.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from prismad.errors import write_json

VARIANTS = ("none", "det", "map", "both")
_BIG = 10.0  # logit of the GT class (and minus that for the others)


def _open(data: str, split: str, cfg, progress: bool):
    """The split of ``data``: 'synthetic' or 'synthetic:CACHE_DIR' (the embedded world)."""
    from prismad.data.access import open_split

    if data.partition(":")[0] != "synthetic":
        raise ValueError(f"--data: 'synthetic' or 'synthetic:CACHE_DIR', got {data!r}")
    return open_split(data, split, cfg, None, progress)


def _targets(dataset) -> dict[str, torch.Tensor]:
    t = dataset.all_targets()
    keys = ("gt_boxes", "gt_labels", "gt_visible_px", "gt_map_polylines", "gt_map_labels")
    return {k: torch.as_tensor(np.asarray(t[k])) for k in keys if k in t}


@torch.no_grad()
def oracle_cache(model, cache: dict, targets: dict, det: bool = True, map_: bool = True) -> dict:
    """A copy of the perception ``cache`` (:func:`prismad.train.headtrain.cache_perception`)
    whose detection (``det``) and / or map (``map_``) instances are the ground truth of
    ``targets`` (the split's ``all_targets`` as tensors), as the module docstring says."""
    from prismad.train.trainer import detection_targets

    out = dict(cache)
    if det:
        labels = detection_targets(targets, model.cfg.detection.range_xy)
        anchor = cache["det_anchor"].clone()
        logits = cache["det_logits"].clone()
        conf = torch.zeros_like(cache["det_conf"])
        assign = torch.full_like(cache["det_assign"], -1)
        boxes = targets["gt_boxes"].to(anchor.dtype)
        for i in range(len(anchor)):
            rows = torch.nonzero(labels[i] >= 0).squeeze(1)
            a = cache["det_assign"][i]
            free = [int(q) for q in torch.nonzero(a < 0).squeeze(1)]
            query = {int(a[q]): int(q) for q in torch.nonzero(a >= 0).squeeze(1)}  # GT row -> query
            for r in rows.tolist():
                if r not in query and free:
                    query[r] = free.pop(0)
            for r, q in query.items():
                if labels[i, r] < 0:
                    continue
                anchor[i, q] = boxes[i, r]
                logits[i, q] = -_BIG
                logits[i, q, labels[i, r]] = _BIG
                conf[i, q] = 1.0 - 1e-3 * float(boxes[i, r, :2].norm())
                assign[i, q] = r
            logits[i, assign[i] < 0] = -_BIG
        out.update(det_anchor=anchor, det_logits=logits, det_conf=conf, det_assign=assign,
                   det_embed=model.det_head.anchor_encoder(anchor))
    if map_:
        lines, lab = targets["gt_map_polylines"], targets["gt_map_labels"]
        m = cache["map_conf"].shape[1]
        embed = cache["map_embed"].clone()
        conf = torch.zeros_like(cache["map_conf"])
        for i in range(len(embed)):
            rows = torch.nonzero(lab[i] >= 0).squeeze(1)[:m]
            if rows.numel():
                k = rows.numel()
                flat = lines[i, rows].reshape(k, -1).to(embed.dtype)
                embed[i, :k] = model.map_head.anchor_encoder(flat)
                conf[i, :k] = 1.0 - 1e-3 * lines[i, rows].norm(dim=-1).min(-1).values.to(conf.dtype)
        out.update(map_embed=embed, map_conf=conf)
    return out


def fresh_planner(model, seed: int = 0) -> None:
    """Re-initialise ``model``'s planner side (the partition and the base planner) in place, as
    a new model with ``seed`` would have it; perception and the k-means anchors stay."""
    from prismad.model.prismad import PrismAD

    torch.manual_seed(seed)
    new = PrismAD(model.cfg, with_base_planner=True)
    for name in ("partition", "base_planner"):
        getattr(model, name).load_state_dict(getattr(new, name).state_dict())


def run(checkpoint: str, variants=VARIANTS, epochs: int = 30, lr: float = 1e-3, batch_size: int = 64,
        data: str = "synthetic", seed: int = 0, progress: bool = True, out_dir: str | None = None,
        fresh: bool = False, collision_weight: float = 0.0, log=print) -> dict:
    from prismad.checkpoint import read_config
    from prismad.eval.evaluate import ground_truth, score
    from prismad.train.headtrain import HeadTrainer, head_plans, load_or_build_cache
    from prismad.train.trainer import StageConfig

    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise ValueError(f"--variants: {unknown[0]} is not one of {', '.join(VARIANTS)}")
    cfg = read_config(checkpoint)
    train_set = _open(data, "train", cfg, progress)
    val_set = _open(data, "val", cfg, progress)
    gt = ground_truth(val_set, np.arange(len(val_set)))
    tr_t, va_t = _targets(train_set), _targets(val_set)
    rows, val_raw = [], None
    root = Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix="prismad-oracle-"))
    for v in variants:
        sc = StageConfig(stage=1, epochs=epochs, lanes=1, lr=lr, seed=seed, freeze_perception=True,
                         checkpoint_every=10 ** 9, collision_weight=collision_weight)
        trainer = HeadTrainer(cfg, train_set, root / v, sc, init_from=checkpoint, batch_size=batch_size,
                              progress=progress)
        flags = {"det": v in ("det", "both"), "map_": v in ("map", "both")}
        model = trainer.model
        if fresh:
            fresh_planner(model, seed)
        if val_raw is None:  # every variant has the checkpoint's perception
            val_raw = load_or_build_cache(model, val_set, progress=progress)
        trainer.cache = oracle_cache(model, trainer.cache, tr_t, **flags)
        val_cache = oracle_cache(model, val_raw, va_t, **flags)
        trainer.fit()
        plans = head_plans(trainer.model, val_cache)
        row = {"variant": v, "all": score(plans, gt),
               "hazard": score(plans, gt, gt["hazard"]) if gt["hazard"].any() else None}
        rows.append(row)
        h = row["hazard"] or {}
        log(f"  {v}: val L2 {row['all']['l2_avg']:.3f} m, {row['all']['frames_with_collision']} colliding "
            f"frames; hazard {h.get('l2_avg', float('nan')):.3f} m, {h.get('frames_with_collision')}")
    return {"benchmark": "oracle_perception", "checkpoint": str(checkpoint), "config": cfg.name,
            "planner": "fresh" if fresh else "continued", "collision_weight": collision_weight,
            "epochs": epochs, "lr": lr, "batch_size": batch_size, "seed": seed, "rows": rows}


def removal_probe(checkpoint: str, det: bool = True, map_: bool = True, data: str = "synthetic",
                  progress: bool = False) -> dict:
    """Does a trained stage-1 planner read its instances? Its val plans on the (oracle, as
    ``det`` / ``map_`` say) cache, against the same with the agents removed (detection
    confidences -1, features and embeddings 0) and with the map removed alike: the mean and
    largest per-frame plan change (m) and the L2 of each."""
    from prismad.checkpoint import load_model
    from prismad.eval.evaluate import ground_truth, score
    from prismad.train.headtrain import head_plans, load_or_build_cache

    model = load_model(checkpoint, stages=(1,))
    model.set_stage(1)
    val = _open(data, "val", model.cfg, progress)
    gt = ground_truth(val, np.arange(len(val)))
    cache = oracle_cache(model, load_or_build_cache(model, val, progress=progress), _targets(val),
                         det=det, map_=map_)
    base = head_plans(model, cache)
    out = {"checkpoint": str(checkpoint), "oracle": {"det": det, "map": map_},
           "l2_avg": score(base, gt)["l2_avg"]}
    for name, prefix in (("without_agents", "det"), ("without_map", "map")):
        edit = dict(cache)
        edit[f"{prefix}_conf"] = torch.full_like(cache[f"{prefix}_conf"], -1.0)
        for k in (f"{prefix}_feature", f"{prefix}_embed"):
            edit[k] = torch.zeros_like(cache[k])
        plans = head_plans(model, edit)
        change = np.abs(plans - base).max(axis=(1, 2))
        out[name] = {"l2_avg": score(plans, gt)["l2_avg"], "plan_change_mean_m": round(float(change.mean()), 4),
                     "plan_change_max_m": round(float(change.max()), 4)}
    return out


def markdown(report: dict) -> str:
    how = ("trained afresh" if report.get("planner") == "fresh" else "continued")
    lines = [f"Stage-1 planners of `{report['checkpoint']}` {how} {report['epochs']} epochs on "
             "oracle instances (val):", "",
             "| instances | val L2 (m) | collision rate | colliding frames | hazard L2 | hazard colliding |",
             "|---|---|---|---|---|---|"]
    for r in report["rows"]:
        a, h = r["all"], r["hazard"] or {}
        lines.append(f"| {r['variant']} | {a['l2_avg']:.3f} | {a['collision_avg']:.4f} | "
                     f"{a['frames_with_collision']} | {h.get('l2_avg', float('nan')):.3f} | "
                     f"{h.get('frames_with_collision', '-')} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.oracle_perception",
                                description="Continue a stage-1 base planner on GT (oracle) detection "
                                "and / or map instances and report val L2 and collisions per variant.")
    p.add_argument("--checkpoint", default="checkpoints/tiny/stage1", help="a stage-1 checkpoint")
    p.add_argument("--variants", default=",".join(VARIANTS), help="comma list of " + ", ".join(VARIANTS))
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--data", default="synthetic", help="'synthetic' or 'synthetic:CACHE_DIR'")
    p.add_argument("--fresh-planner", action="store_true",
                   help="start the planner side (partition, base planner) from a fresh initialisation "
                   "instead of the checkpoint's (perception and anchors stay)")
    p.add_argument("--collision-weight", type=float, default=0.0, metavar="W",
                   help="train with the ego-agent clearance hinge at weight W, as prismad train "
                   "--collision-weight (default 0: imitation only)")
    p.add_argument("--out-dir", help="where the trained planners go (default: a temporary directory)")
    p.add_argument("--probe", metavar="CHECKPOINT",
                   help="instead of training: how much a trained stage-1 planner's val plans move "
                   "without its agents and without its map (on the instances --variants names: one)")
    p.add_argument("--json", help="write the report here")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if not (Path(args.checkpoint) / "model.safetensors").is_file():
        print(f"oracle_perception: error: {args.checkpoint}: no checkpoint there", file=sys.stderr)
        return 2
    if not args.collision_weight >= 0:
        print("oracle_perception: error: --collision-weight must be >= 0", file=sys.stderr)
        return 2
    if args.epochs < 1:
        print("oracle_perception: error: --epochs must be >= 1", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    if args.probe:
        v = args.variants
        if v not in VARIANTS or not (Path(args.probe) / "model.safetensors").is_file():
            print("oracle_perception: error: --probe takes a stage-1 checkpoint and one of --variants "
                  + ", ".join(VARIANTS), file=sys.stderr)
            return 2
        report = removal_probe(args.probe, det=v in ("det", "both"), map_=v in ("map", "both"), data=args.data)
        write_json(args.json, report)
        print(json.dumps(report, indent=2))
        return 0
    try:
        report = run(args.checkpoint, tuple(v for v in args.variants.split(",") if v), args.epochs, args.lr,
                     args.batch_size, args.data, progress=not args.no_progress, out_dir=args.out_dir,
                     fresh=args.fresh_planner, collision_weight=args.collision_weight)
    except ValueError as exc:
        print(f"oracle_perception: error: {exc}", file=sys.stderr)
        return 2
    write_json(args.json, report)
    print(markdown(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
