"""``prismad train``: the three-stage protocol on the synthetic world (or nuScenes)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch

from prismad.config import get_config, get_train_config
from prismad.devices import add_device_arguments


def compute_anchors(model, dataset) -> dict:
    """k-means motion/plan anchors from the training split, written into ``model``'s buffers."""
    from prismad.train.anchors import detection_anchors, map_anchors, motion_anchors

    cfg = model.cfg
    p = cfg.planner
    t = dataset.all_targets()
    valid = t["gt_labels"] >= 0
    mot = motion_anchors(t["gt_agent_future"][valid], t["gt_agent_future_mask"][valid], t["gt_boxes"][valid],
                         t["gt_labels"][valid], cfg.num_det_classes, p.motion_modes, p.motion_steps,
                         fallback=model.motion_anchors.numpy())
    _set_plan_anchors(model, t)
    det = detection_anchors(t["gt_boxes"][valid], cfg.detection.num_anchors)
    mvalid = t["gt_map_labels"] >= 0
    lines = map_anchors(t["gt_map_polylines"][mvalid], cfg.map.num_anchors)
    with torch.no_grad():
        model.motion_anchors.copy_(mot)
        model.det_head.anchor.copy_(det)
        model.map_head.anchor.copy_(lines)
    return {"motion_classes_from_data": int(sum(
        int(((t["gt_labels"] == c) & t["gt_agent_future_mask"].all(-1)).sum() >= p.motion_modes)
        for c in range(cfg.num_det_classes)))}


def _set_plan_anchors(model, t: dict) -> None:
    """k-means plan anchors of the training targets ``t`` into ``model``'s buffer."""
    from prismad.train.anchors import plan_anchors

    p = model.cfg.planner
    plan = plan_anchors(t["gt_ego_future"], t["gt_ego_future_mask"], t["command"], p.num_commands,
                        p.plan_modes, p.plan_steps, fallback=model.plan_anchors.numpy())
    with torch.no_grad():
        model.plan_anchors.copy_(plan)


def compute_plan_anchors(model, dataset) -> str:
    """k-means plan anchors from the training split into ``model`` (when the checkpoint a
    stage 1 continues has other plan modes)."""
    _set_plan_anchors(model, dataset.all_targets())
    return f"k-means, {model.cfg.planner.plan_modes} per command"


def _plan_anchors_differ(model, init) -> bool:
    from prismad.checkpoint import load_state_dict

    return init is not None and load_state_dict(init)["plan_anchors"].shape != model.plan_anchors.shape


def check_same_perception(cfg, init_cfg, init) -> None:
    """``cfg`` may differ from the checkpoint's config in its plan decoder (kind and its
    settings; name), its use of the ego status and its ego motion history only: the perception,
    its cache and the rest of the planner are the checkpoint's."""
    from prismad.errors import UserError

    def rest(c):
        d = c.to_dict()
        d.pop("name")
        # the plan decoder (kind, its settings, modes), whether ego status enters the intent
        # tokens and the router, and the ego query's motion history are planner-side: they may differ
        d.pop("use_ego_status")
        d["planner"] = {k: v for k, v in d["planner"].items()
                        if k not in ("kind", "diffusion", "plan_modes", "ego_motion_history")}
        return d

    a, b = rest(cfg), rest(init_cfg)
    if a != b:
        diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        raise UserError(f"{init}: its config differs from --config in {', '.join(diff)} "
                        "(only the plan decoder, use_ego_status and planner.ego_motion_history may change on a "
                        "trained perception)")


def _head_trainer(args, cfg, train_set, out, sc, init, tc):
    """A trainer over cached perception outputs, with validation on cached val perception."""
    from prismad.checkpoint import load_state_dict, read_config
    from prismad.errors import UserError
    from prismad.commands.data_access import open_split
    from prismad.train.headtrain import HeadTrainer, head_val_callback

    if sc.stage == 1:  # continue the base planner of a stage-1 checkpoint, with its config
        if not any(k.startswith("base_planner.") for k in load_state_dict(init)):
            raise UserError(f"{init}: not a stage-1 checkpoint (no base planner)")
        init_cfg = read_config(init)
        # --config's planner on the checkpoint's perception: another plan decoder (e.g. a
        # diffusion planner, other plan modes) or no ego status (the paper protocol); the base
        # planner's weights that fit are continued
        check_same_perception(cfg, init_cfg, init)
    trainer = HeadTrainer(cfg, train_set, out, sc, init_from=init, batch_size=args.batch_size,
                          device=getattr(args, "device_resolved", None), precision=args.precision,
                          train_config=tc)
    if args.val_scenes:
        val_set = open_split(args.data, "val", cfg, args.val_scenes)
        trainer.val_fn = head_val_callback(trainer.model, val_set)
    return trainer


def model_config(args):
    """The model ``--config`` names with ``--plan-modes`` over its planner's."""
    import dataclasses

    from prismad.errors import UserError

    cfg = get_config(args.config)
    if args.plan_modes is None:
        return cfg
    if args.plan_modes < 1:
        raise UserError(f"--plan-modes must be >= 1, got {args.plan_modes}")
    return dataclasses.replace(cfg, planner=dataclasses.replace(cfg.planner, plan_modes=args.plan_modes))


def train_config(args):
    """The training preset ``--config`` names (:func:`prismad.config.get_train_config`) with the
    explicit ``--lr`` / ``--epochs`` / ``--lanes`` over it."""
    import dataclasses

    from prismad.errors import UserError

    try:
        tc = get_train_config(args.config)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    changes = {}
    if args.lr is not None:
        changes["lr"] = args.lr
    if args.epochs is not None:
        changes["epochs"] = (args.epochs,) * 3
    if args.lanes:
        changes["lanes"] = args.lanes
    return dataclasses.replace(tc, **changes)


def _run(args) -> int:
    from prismad.errors import UserError, write_json
    from prismad.commands.data_access import open_split, val_callback
    from prismad.train.trainer import StageConfig, Trainer, init_distributed

    from prismad.devices import resolve_device

    cfg = model_config(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        device = resolve_device(args.device)  # auto: CUDA when available
    except ValueError as exc:
        raise UserError(str(exc)) from None
    args.device_resolved = device
    if args.stage not in ("1", "2", "3", "all"):
        raise UserError("--stage must be 1, 2, 3 or all")
    if not args.collision_weight >= 0:
        raise UserError(f"--collision-weight must be >= 0, got {args.collision_weight}")
    if not args.velocity_weight >= 0:
        raise UserError(f"--velocity-weight must be >= 0, got {args.velocity_weight}")
    if not 0 <= args.dn_lag <= 1:
        raise UserError(f"--dn-lag must be within [0, 1], got {args.dn_lag}")
    if args.track_gate is not None and not (args.track_match and args.track_gate > 0):
        raise UserError(f"--track-gate must be > 0 and goes with --track-match, got {args.track_gate}")
    if args.track_match and args.freeze_perception:
        raise UserError("--track-match trains detection: it does not go with --freeze-perception")
    stages = [1, 2, 3] if args.stage == "all" else [int(args.stage)]
    if args.freeze_perception and stages[0] == 1 and not args.init:
        raise UserError("stage 1 with --freeze-perception continues a trained stage-1 checkpoint: give --init")
    tc = train_config(args)
    lr, lanes = tc.lr, tc.lanes
    distributed = init_distributed(device)  # NCCL on CUDA, gloo on the CPU
    out = Path(args.out)
    train_set = open_split(args.data, "train", cfg, args.num_scenes)
    # (with --freeze-perception, validation runs on cached val perception instead: _head_trainer)
    val_fn = val_callback(args.data, cfg, args.val_scenes) if args.val_scenes and not args.freeze_perception else None
    init = Path(args.init) if args.init else None
    report = {"config": cfg.name, "train_config": tc.to_dict(), "data": args.data, "lr": lr,
              "weight_decay": args.weight_decay, "lanes": lanes, "seed": args.seed, "stages": []}
    for stage in stages:
        epochs = tc.epochs[stage - 1]
        sc = StageConfig(stage=stage, epochs=epochs, lanes=lanes, lr=lr, weight_decay=args.weight_decay,
                         seed=args.seed, train_top_k=args.train_top_k, noisy_gating=args.fusion == "noisy",
                         max_steps=args.max_steps, checkpoint_every=args.checkpoint_every,
                         freeze_perception=args.freeze_perception,
                         perception_aux=not args.no_perception_aux,
                         collision_weight=args.collision_weight,
                         velocity_weight=args.velocity_weight, dn_lag=args.dn_lag,
                         track_match=args.track_match, track_gate=args.track_gate,
                         detection_targets=args.detection_targets)
        if stage > 1 and init is None:
            init = out / f"stage{stage - 1}"
        if init is not None and not (init / "model.safetensors").is_file() and not init.is_file():
            raise UserError(f"stage {stage} needs a stage-{max(stage - 1, 1)} checkpoint: {init} not found")
        if args.freeze_perception:
            trainer = _head_trainer(args, cfg, train_set, out, sc, init, tc)
        else:
            # stage 1 from --init: the weights that fit this config (e.g. another config's
            # perception, without its ego-status layers), and that checkpoint's anchors
            trainer = Trainer(cfg, train_set, out, sc, init_from=init, val_fn=val_fn, device=device,
                              precision=args.precision, train_config=tc)
        resumed = args.resume and trainer.try_resume()
        if stage == 1 and not resumed and init is None:
            report["anchors"] = compute_anchors(trainer.model, train_set)
        elif stage == 1 and not resumed and _plan_anchors_differ(trainer.model, init):
            report["anchors"] = {"plan": compute_plan_anchors(trainer.model, train_set)}
        t0 = time.time()
        result = trainer.fit()
        result.update({"resumed": bool(resumed), "wall_seconds": round(time.time() - t0, 1),
                       "checkpoint": str(trainer.out)})
        report["stages"].append(result)
        init = None
    if distributed:
        torch.distributed.destroy_process_group()
    final = out / f"stage{stages[-1]}"
    report["final_checkpoint"] = str(final)
    print(json.dumps({"final_checkpoint": str(final),
                      "stages": [{k: s[k] for k in ("stage", "steps", "wall_seconds")} for s in report["stages"]]}))
    write_json(args.json, report)
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "train", help="train PrismAD (three stages)",
        description="Train PrismAD with the paper's three-stage protocol: 1) perception + one "
        "planner, 2) three semantic experts with their own losses (router off), 3) router only, "
        "on fused outputs with noisy top-K gating. Writes OUT/stageN/ (safetensors + JSON "
        "config) and resumes from there with --resume.")
    p.add_argument("--config", default="tiny", help="preset (tiny, paper, xs) or config .json")
    p.add_argument("--data", default="synthetic", help="'synthetic', 'synthetic:CACHE_DIR' or 'nuscenes:ROOT[@v1.0-mini|@v1.0-trainval]'")
    p.add_argument("--stage", default="all", help="1, 2, 3 or all")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--init", help="checkpoint to start a stage from (default: OUT/stage{N-1}; stage 1: "
                   "fresh, with k-means anchors, or the weights of --init that fit the config)")
    p.add_argument("--epochs", type=int, help="epochs per stage (default: the config's training preset)")
    p.add_argument("--lanes", type=int, help="batch size: scenes advanced in parallel (default: the config's training preset; tiny 32, paper 8)")
    p.add_argument("--lr", type=float, help="AdamW learning rate (default: the config's training preset; paper 1e-4, tiny 1e-3)")
    p.add_argument("--weight-decay", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--train-top-k", type=int, default=2, choices=(1, 2, 3), help="stage-3 top-K")
    p.add_argument("--fusion", default="noisy", choices=("noisy", "gating"),
                   help="stage-3 gating with or without the learned noise")
    p.add_argument("--collision-weight", type=float, default=0.0, metavar="W",
                   help="> 0: every plan also learns to keep clear of the GT agents' boxes (a hinge "
                   "on the ego-agent box clearance, VAD's ego-agent constraint) at weight W; "
                   "default 0: imitation only")
    p.add_argument("--velocity-weight", type=float, default=1.0, metavar="W",
                   help="weight of the BEV velocity (vx, vy) in detection's box L1 and matching "
                   "cost (default 1, SparseDrive's; the README's velocity fine-tune used 4)")
    p.add_argument("--dn-lag", type=float, default=0.0, metavar="P",
                   help="share (0-1) of the positive box-denoising copies that are lagged like an "
                   "instance carried from the last frame with a wrong velocity, so the head learns "
                   "velocity from the offset (default 0, as the shipped perception trained)")
    p.add_argument("--track-match", action="store_true",
                   help="track-consistent matching in detection's loss: an instance carried from "
                   "the last frame stays matched to the GT object it was matched to there (MOTR's "
                   "rule for track queries); default off, Hungarian matching alone as the shipped "
                   "perception trained")
    p.add_argument("--track-gate", type=float, default=None, metavar="M",
                   help="with --track-match: a carried instance whose box centre is more than M "
                   "metres from its object counts as lost and is matched like a new query "
                   "(default: no gate)")
    p.add_argument("--detection-targets", default="observed", choices=("observed", "all"),
                   help="the boxes detection learns: 'observed' (default: seen in at least one "
                   "pixel, as nuScenes keeps boxes with a lidar or radar point) or 'all' in range")
    p.add_argument("--plan-modes", type=int, metavar="M",
                   help="plan modes per command of the planner trained (default: the config's); "
                   "the tiny recipe's perception step trains beside a six-mode planner "
                   "(docs/ARCHITECTURE.md, \"Plan modes of the tiny config\")")
    p.add_argument("--num-scenes", type=int, help="training scenes (default: the whole split)")
    p.add_argument("--val-scenes", type=int, default=0, help="validate on this many val scenes per epoch")
    p.add_argument("--max-steps", type=int, help="stop a stage after this many steps")
    p.add_argument("--checkpoint-every", type=int, default=200, help="steps between checkpoints")
    p.add_argument("--threads", type=int, help="intra-op threads (default: torch's choice)")
    add_device_arguments(p)
    p.add_argument("--resume", action="store_true", help="continue from OUT/stageN/train_state.pt")
    p.add_argument("--no-perception-aux", action="store_true",
                   help="stages 1-2 with perception: no query denoising and no dense image supervision "
                        "(the training-only aids of prismad/train/perception_aux.py; ablation)")
    p.add_argument("--freeze-perception", action="store_true",
                   help="keep perception fixed and train the planner(s) or router alone on perception "
                   "outputs cached once per split (exact, much faster); stage 1 then continues the base "
                   "planner of --init")
    p.add_argument("--batch-size", type=int, default=64,
                   help="frames per step with --freeze-perception (default 64)")
    p.add_argument("--json", metavar="PATH", help="write the training report as JSON")
    p.set_defaults(func=_run)

