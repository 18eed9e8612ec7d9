"""``prismad eval``: open-loop L2 / collision (docs/ARCHITECTURE.md §3), baselines, routing, ablations, plots."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from prismad.config import EXPERT_NAMES
from prismad.devices import add_device_arguments


def _markdown_table(title: str, header: list[str], rows: list[list]) -> str:
    lines = [f"### {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        lines.append("| " + " | ".join(str(v) for v in r) + " |")
    return "\n".join(lines) + "\n"


def _row(name: str, s: dict) -> list:
    return [name, s["l2_1s"], s["l2_2s"], s["l2_3s"], s["l2_avg"], s["collision_1s"], s["collision_2s"],
            s["collision_3s"], s["collision_avg"], s["frames_with_collision"], s["num_samples"]]


HEADER = ["planner", "L2 1s", "L2 2s", "L2 3s", "L2 avg", "Col 1s %", "Col 2s %", "Col 3s %", "Col avg %",
          "frames colliding", "frames"]


def evaluate(args) -> dict:
    from prismad.checkpoint import load_model
    from prismad.commands.data_access import open_split
    from prismad.parameters import parameter_report
    from prismad.eval.baselines import blind_plans, train_blind_planner
    from prismad.eval.evaluate import (collect, constant_velocity_plans, ground_truth, perception_quality,
                                       routing_summary, score_all_subsets)

    from prismad.devices import resolve_device

    untrained_router = bool(getattr(args, "allow_untrained_router", False))
    args.device = str(resolve_device(getattr(args, "device", None)))  # auto: CUDA when available
    check = True if getattr(args, "collision_check", False) else None
    model = load_model(args.checkpoint, args.device, stages=(2, 3) if untrained_router else (3,),
                       collision_check=check)
    cfg = model.cfg
    model.fusion = args.fusion
    data = open_split(args.data, args.split, cfg, args.num_scenes)
    experts = args.experts.split(",") if args.experts else None
    rec = collect(model, data, top_k=args.top_k, experts=experts, max_scenes=args.max_scenes, perception=True)
    gt = ground_truth(data, rec["index"])
    quality = perception_quality(rec.pop("instances"), data, rec["index"], cfg.detection.range_xy)
    result = {
        "checkpoint": str(args.checkpoint), "config": cfg.name, "split": args.split,
        "checkpoint_stage": model.checkpoint_stage,
        # a stage-2 checkpoint evaluated as the mixture: its router was never trained
        "untrained_router": model.checkpoint_stage != 3,
        "top_k": args.top_k, "experts": experts or list(EXPERT_NAMES), "fusion": args.fusion,
        "collision_check": cfg.planner.collision_check,
        "frames": int(len(rec["plan"])),
        "must_slow_frames": int(gt["must_slow"].sum()), "hazard_frames": int(gt["hazard"].sum()),
        "turning_frames": int(gt["turning"].sum()),
        "prismad": score_all_subsets(rec["plan"], gt),
        "routing": routing_summary(rec, gt),
        "expert_rows": rec["expert_rows"].tolist(),
        "perception": quality,
    }
    if args.baselines:
        result["constant_velocity"] = score_all_subsets(constant_velocity_plans(gt), gt)
        train = open_split(args.data, "train", cfg, args.train_scenes)
        t = train.all_targets()
        blind = train_blind_planner(t["command"], t["ego_status"], t["gt_ego_future"], t["gt_ego_future_mask"])
        result["blind"] = score_all_subsets(blind_plans(blind, gt["command"], gt["ego_status"]), gt)
        stage1 = Path(args.stage1) if args.stage1 else Path(args.checkpoint).parent / "stage1"
        if (stage1 / "model.safetensors").is_file():
            base = load_model(stage1, args.device, stages=(1,), collision_check=check)  # its single base planner (model.stage 1)
            rec1 = collect(base, data, max_scenes=args.max_scenes)
            result["stage1_single_planner"] = score_all_subsets(rec1["plan"], gt)
    if args.ablations:
        result["ablations"] = ablations(model, data, gt, args, parameter_report(cfg))
    if args.plot:
        result["plots"] = plots(model, data, rec, gt, args)
    if getattr(args, "tsne", None):
        from prismad.eval.tsne import tsne_report

        result["tsne"] = tsne_report(
            model, data, args.tsne, max_frames=args.tsne_frames, max_scenes=args.max_scenes,
            title=f"t-SNE of the experts' output ego tokens: {cfg.name} "
                  f"({'/'.join(Path(args.checkpoint).parts[-2:])}), {args.data.split(':')[0]} "
                  f"{args.split}")
    return result


def ablations(model, data, gt, args, params) -> dict:
    """The paper's ablation tables on the same frames: experts, fusion, top-K."""
    from prismad.eval.evaluate import collect, score

    out = {"experts": [], "fusion": [], "top_k": []}
    for names in (["interaction"], ["interaction", "geometry"], ["interaction", "intent"], list(EXPERT_NAMES)):
        rec = collect(model, data, top_k=3, experts=names, max_scenes=args.max_scenes, progress=False)
        out["experts"].append({"experts": names, **score(rec["plan"], gt)})
    for fusion in ("uniform", "router"):
        model.fusion = fusion
        rec = collect(model, data, top_k=3, max_scenes=args.max_scenes, progress=False)
        out["fusion"].append({"fusion": fusion if fusion == "uniform" else "router (as trained)",
                              **score(rec["plan"], gt)})
    model.fusion = args.fusion
    if args.gating_checkpoint:  # a separate stage-3 training without router noise
        from prismad.checkpoint import load_model

        gating = load_model(args.gating_checkpoint, getattr(args, "device", "cpu"),
                            collision_check=model.cfg.planner.collision_check)
        rec = collect(gating, data, top_k=3, max_scenes=args.max_scenes, progress=False)
        out["fusion"].append({"fusion": "gating (trained without noise)", **score(rec["plan"], gt)})
    for k in (1, 2, 3):
        rec = collect(model, data, top_k=k, max_scenes=args.max_scenes, progress=False)
        executed = float(rec["expert_active"].sum(1).mean())
        active = params["shared"] + executed * params["per_expert"]
        out["top_k"].append({"top_k": k, **score(rec["plan"], gt), "experts_executed_per_frame": round(executed, 3),
                             "active_params_m": round(active / 1e6, 3)})
    return out


def plots(model, data, rec, gt, args) -> list[str]:
    import torch

    from prismad.eval.plots import bev_figure
    from prismad.devices import to_device
    from prismad.sequences import collate, model_inputs

    out_dir = Path(args.plot)
    paths = []
    # pick a turning frame, a must-slow frame, a hazard frame and a plain one, as available
    picks = []
    for flag in ("turning", "must_slow", "hazard"):
        idx = np.flatnonzero(gt[flag])
        if len(idx):
            picks.append((flag, int(idx[len(idx) // 2])))
    picks.append(("sample", len(rec["index"]) // 3))
    fps = data.frames_per_scene
    for name, pos in picks:
        frame_idx = int(rec["index"][pos])
        scene, frame = divmod(frame_idx, fps)
        # replay the scene up to the frame so the temporal state is as in evaluation
        state = model.initial_state(1)
        with torch.no_grad():
            for f in range(frame + 1):
                item = data[scene * fps + f]
                batch = to_device(collate([item]), model.plan_anchors.device)
                inputs = model_inputs(batch, args.top_k)
                state["valid"] = torch.tensor([f > 0], device=model.plan_anchors.device)
                out, state, _ = model(inputs, state)
        frame_np = data.targets(frame_idx)
        outputs = {k: v[0].cpu().numpy() for k, v in out.items()}
        cmd = ["right", "left", "straight"][int(frame_np["command"])]
        title = f"{name}: scene {scene} frame {frame}, command {cmd}"
        paths.append(str(bev_figure(frame_np, outputs, out_dir / f"bev_{name}_{scene}_{frame}.png", title)))
    return paths


def markdown(result: dict) -> str:
    parts = []
    if result.get("untrained_router"):
        parts.append(f"**A stage-{result['checkpoint_stage']} checkpoint with its untrained router "
                     "(--allow-untrained-router): not a trained PrismAD.**\n")
    if result.get("collision_check"):
        parts.append("**With the collision-aware plan check (--collision-check): PrismAD and the "
                     "stage-1 planner brake for the agents they detect; the baselines do not.**\n")
    rows = []
    for key, name in (("prismad", "PrismAD"), ("stage1_single_planner", "stage-1 single planner"),
                      ("blind", "blind (command + ego status)"), ("constant_velocity", "constant velocity")):
        if key in result:
            rows.append(_row(name, result[key]["all"]))
    parts.append(_markdown_table(f"Open loop, synthetic {result['split']} (top-{result['top_k']})", HEADER, rows))
    for subset in ("must_slow", "hazard", "turning"):
        srows = [_row(name, result[key][subset]) for key, name in (
            ("prismad", "PrismAD"), ("stage1_single_planner", "stage-1 single planner"),
            ("blind", "blind"), ("constant_velocity", "constant velocity"))
            if key in result and result[key].get(subset)]
        if srows:
            parts.append(_markdown_table(f"Subset: {subset}", HEADER, srows))
    q = result.get("perception")
    if q:
        det, mp = q["detection"], q["map"]
        rows = [["detection (BEV centre distance, within ±%g m)" % det["range_m"], det["map"],
                 " / ".join(f"{k} {v['ap']:.3f}" for k, v in det["per_class"].items())],
                ["map (Chamfer distance)", mp["map"],
                 " / ".join(f"{k} {v['ap']:.3f}" for k, v in mp["per_class"].items())]]
        parts.append(_markdown_table(
            "Perception quality (mAP over thresholds %s m and %s m)" % (
                "/".join(f"{t:g}" for t in det["thresholds_m"]), "/".join(f"{t:g}" for t in mp["thresholds_m"])),
            ["task", "mAP", "AP per class"], rows))
        v = q.get("velocity")
        if v and v["per_class"]:
            speeds = ("" if v["moving_gt_speed"] is None else
                      f"; moving GT ({v['moving_matches']} matches): predicted speed "
                      f"{v['moving_pred_speed']:.2f} against {v['moving_gt_speed']:.2f} m/s")
            if speeds and v.get("carried"):
                speeds += "; " + ", ".join(
                    f"{k} instances {x['moving_matches']}"
                    + ("" if x["moving_gt_speed"] is None else
                       f" ({x['moving_pred_speed']:.2f} against {x['moving_gt_speed']:.2f})")
                    for k, x in (("carried", v["carried"]), ("new", v["new"])))
            parts.append(_markdown_table(
                "Velocity (matches at %g m with score >= %g%s)" % (v["threshold_m"], v["min_score"], speeds),
                ["mAVE (m/s)", "AVE per class (matches)"],
                [[v["mave"], " / ".join(f"{k} {x['ave']:.2f} ({x['matches']})"
                                        for k, x in v["per_class"].items())]]))
    ts = result.get("tsne")
    if ts:
        sil = ts["silhouette"]
        parts.append(_markdown_table(
            f"t-SNE of the experts' ego tokens ({ts['frames']} frames, {ts['path']})",
            ["expert", "silhouette (token space)", "silhouette (t-SNE 2-D)",
             "scenario silhouette (token space)"],
            [[name, sil["tokens"].get(name, "-"), sil["embedding"].get(name, "-"),
              ts["scenario_silhouette_tokens"].get(name, "-")]
             for name in [*EXPERT_NAMES, "all"]]))
    ab = result.get("ablations")
    if ab:
        parts.append(_markdown_table("Ablation: semantic experts", ["experts", "L2 avg", "Col avg %", "frames colliding"],
                                     [["+".join(r["experts"]), r["l2_avg"], r["collision_avg"], r["frames_with_collision"]]
                                      for r in ab["experts"]]))
        parts.append(_markdown_table("Ablation: fusion", ["fusion", "L2 avg", "Col avg %"],
                                     [[r["fusion"], r["l2_avg"], r["collision_avg"]] for r in ab["fusion"]]))
        parts.append(_markdown_table("Ablation: top-K", ["top-K", "L2 avg", "Col avg %", "experts executed", "active params (M)"],
                                     [[r["top_k"], r["l2_avg"], r["collision_avg"], r["experts_executed_per_frame"],
                                       r["active_params_m"]] for r in ab["top_k"]]))
    return "\n".join(parts)


def _run(args) -> int:
    from prismad.errors import write_json

    if args.top_k not in (1, 2, 3):
        raise ValueError("--top-k must be 1, 2 or 3")
    result = evaluate(args)
    md = markdown(result)
    print(md)
    write_json(args.json, result)
    if args.json and (args.ablations or args.baselines or getattr(args, "tsne", None)):
        Path(args.json).with_suffix(".md").write_text(md)
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "eval", help="open-loop evaluation (L2, collision), baselines and ablations",
        description="Run a checkpoint through a split in sequence order and report docs/ARCHITECTURE.md §3 "
        "L2 @1/2/3 s and collision rate @1/2/3 s (+ averages), also on the must-slow and turning "
        "subsets, with the routing weights per expert. --baselines adds constant velocity, a "
        "blind planner (command + ego status MLP) and the stage-1 single planner; --ablations "
        "the paper's expert / fusion / top-K tables.")
    p.add_argument("--checkpoint", required=True, help="checkpoint directory (stage 3)")
    add_device_arguments(p, precision=False)
    p.add_argument("--allow-untrained-router", action="store_true",
                   help="accept a stage-2 checkpoint, evaluated as the mixture with its never-trained "
                   "router (the JSON and the tables say so); otherwise only stage 3 is accepted")
    p.add_argument("--data", default="synthetic")
    p.add_argument("--split", default="val", choices=("val", "test", "turning", "train"))
    p.add_argument("--num-scenes", type=int, help="scenes in the split's cache (default: the split's size)")
    p.add_argument("--max-scenes", type=int, help="evaluate only the first N scenes")
    p.add_argument("--top-k", type=int, default=3)
    p.add_argument("--experts", help="comma-separated allowed experts (must include interaction)")
    p.add_argument("--fusion", default="router", choices=("router", "uniform"),
                   help="router weights (as trained) or uniform weights over the top-K")
    p.add_argument("--baselines", action="store_true", help="add constant velocity, blind and stage-1 planners")
    p.add_argument("--collision-check", action="store_true",
                   help="evaluate PrismAD (and --stage1, --gating-checkpoint) with the inference-time "
                        "collision-aware plan check on (docs/ARCHITECTURE.md, \"Collision-aware plan check\")")
    p.add_argument("--train-scenes", type=int,
                   help="training scenes the blind baseline learns from (default: the whole train split)")
    p.add_argument("--stage1", help="stage-1 checkpoint for the single-planner baseline (default: ../stage1)")
    p.add_argument("--ablations", action="store_true", help="the expert / fusion / top-K ablation tables")
    p.add_argument("--gating-checkpoint", help="stage-3 checkpoint trained with --fusion gating, for the fusion table")
    p.add_argument("--plot", metavar="DIR", help="write BEV pictures of a few samples")
    p.add_argument("--tsne", metavar="PATH.png",
                   help="t-SNE of the three experts' output ego tokens over the split (the paper's "
                   "Fig. 2), by expert and by scenario type, with silhouette scores per expert in "
                   "the JSON (needs the tsne extra: scikit-learn)")
    p.add_argument("--tsne-frames", type=int, default=600,
                   help="frames in the t-SNE, evenly spaced over the split (3 points each)")
    p.add_argument("--json", metavar="PATH", help="write the results as JSON (and .md beside it)")
    p.set_defaults(func=_run)

