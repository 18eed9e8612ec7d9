"""Perception quality of checkpoints of any stage, side by side (issue 14).

``prismad eval`` evaluates the served mixture (stage-3 checkpoints); a perception run ends in a
stage-1 checkpoint. This runs each checkpoint over the synthetic splits as ``prismad eval``
does (``prismad.eval.evaluate.collect`` with ``perception=True``, the temporal state carried in
scene order) and reports ``perception_quality``: detection mAP over every box in range and over
the observed boxes (docs/ARCHITECTURE.md, "Observed boxes"), per class and per threshold, and
map mAP.

    python -m benchmarks.perception_eval --checkpoint checkpoints/tiny/stage1,runs/obs/stage1 \\
        --split val,test --json benchmarks/results/perception_observed_tiny.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DEFAULT_SPLITS = "val,test"


def evaluate(checkpoint: str, split: str, lanes: int = 8, progress: bool = True) -> dict:
    from prismad.checkpoint import load_model
    from prismad.data.dataset import open_synthetic
    from prismad.eval.evaluate import collect, perception_quality

    model = load_model(checkpoint, "cpu", stages=(1, 2, 3))
    data = open_synthetic(split, model.cfg, progress=progress)
    rec = collect(model, data, top_k=model.cfg.default_top_k, lanes=lanes, progress=progress, perception=True)
    quality = perception_quality(rec.pop("instances"), data, rec["index"], model.cfg.detection.range_xy)
    return {"checkpoint": checkpoint, "split": split, "stage": model.checkpoint_stage,
            "frames": int(len(rec["index"])), **quality}


def table(rows: list[dict]) -> str:
    """Markdown: one row per checkpoint and split."""
    out = ["| checkpoint | split | det mAP (all / observed) | car AP (0.5 / 1 / 2 / 4 m), observed | "
           "pedestrian (all / observed) | truck | map mAP | mAVE (m/s) | car AVE (m/s) | speed of moving "
           "matches, predicted / GT (m/s) | moving matches carried / new (carried: predicted / GT m/s) |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        det, obs = r["detection"], r.get("detection_observed")
        car = (obs or det)["per_class"]["car"]
        ped = det["per_class"]["pedestrian"]["ap"]
        ped_obs = obs["per_class"]["pedestrian"]["ap"] if obs else float("nan")
        cells = [r["checkpoint"], r["split"], f"{det['map']:.3f} / {obs['map']:.3f}" if obs else f"{det['map']:.3f}",
                 f"{car['ap']:.3f} ({' / '.join(f'{a:.2f}' for a in car['ap_by_threshold'])})",
                 f"{ped:.3f} / {ped_obs:.3f}", f"{det['per_class']['truck']['ap']:.3f}", f"{r['map']['map']:.3f}"]
        v = r.get("velocity")
        if v and v["moving_gt_speed"] is not None:
            # the class mean weighs a class with three matches like cars with thousands: the
            # car AVE beside it is the figure a few rare matches cannot swing
            car_ave = v.get("per_class", {}).get("car", {}).get("ave")
            cells += [f"{v['mave']:.2f}", "-" if car_ave is None else f"{car_ave:.2f}",
                      f"{v['moving_pred_speed']:.2f} / {v['moving_gt_speed']:.2f}"]
        else:
            cells += ["-", "-", "-"]
        c, n = (v or {}).get("carried"), (v or {}).get("new")
        if c and n:
            tail = "" if c["moving_gt_speed"] is None else \
                f" ({c['moving_pred_speed']:.2f} / {c['moving_gt_speed']:.2f})"
            cells.append(f"{c['moving_matches']} / {n['moving_matches']}{tail}")
        else:
            cells.append("-")
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.perception_eval", description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True, help="checkpoint directories, comma-separated")
    ap.add_argument("--split", default=DEFAULT_SPLITS, help=f"synthetic splits, comma-separated (default {DEFAULT_SPLITS})")
    ap.add_argument("--lanes", type=int, default=8, help="scenes run in parallel")
    ap.add_argument("--json", help="write the report here")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    checkpoints = [c for c in args.checkpoint.split(",") if c]
    splits = [s for s in args.split.split(",") if s]
    for c in checkpoints:
        if not (Path(c) / "model.safetensors").is_file():
            print(f"perception_eval: no checkpoint at {c} (model.safetensors not found)", file=sys.stderr)
            return 2
    from prismad.data.dataset import DEFAULT_SCENES

    for s in splits:
        if s not in DEFAULT_SCENES:
            print(f"perception_eval: unknown split {s!r}: use {', '.join(sorted(DEFAULT_SCENES))}", file=sys.stderr)
            return 2
    rows = [evaluate(c, s, args.lanes, not args.no_progress) for c in checkpoints for s in splits]
    md = table(rows)
    print(md)
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "table_markdown": md}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
