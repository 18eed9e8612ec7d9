"""``prismad demo``: the shipped tiny model on the synthetic world, end to end, in a minute."""

from __future__ import annotations

import json
from pathlib import Path

SHIPPED = Path(__file__).resolve().parents[2] / "checkpoints" / "tiny"


def _run(args) -> int:
    from types import SimpleNamespace

    from prismad.errors import UserError, write_json
    from prismad.commands.eval import evaluate, markdown

    ckpt = Path(args.checkpoint) if args.checkpoint else SHIPPED / "stage3"
    if not (ckpt / "model.safetensors").is_file():
        raise UserError(f"no checkpoint at {ckpt}: train one with 'prismad train --config tiny --out DIR'")
    if args.video:
        return _video(args, ckpt)
    out = Path(args.out)
    ev = SimpleNamespace(checkpoint=ckpt, data="synthetic", split="val", num_scenes=args.scenes,
                         max_scenes=None, top_k=args.top_k, experts=None, fusion="router",
                         baselines=False, stage1=None, ablations=False, gating_checkpoint=None,
                         allow_untrained_router=False,
                         plot=str(out / "plots"))
    result = evaluate(ev)
    print(markdown(result))
    print("routing (mean weights):", json.dumps(result["routing"]["all"]))
    print("pictures:", *result["plots"], sep="\n  ")
    write_json(out / "demo.json", result)
    return 0


def _video(args, ckpt: Path) -> int:
    """One scene as a video of the viewer's panels (cameras, BEV, expert weights, timing)."""
    from prismad.eval.video import scene_video
    from prismad.planner import TorchPlanner

    planner = TorchPlanner.from_checkpoint(ckpt)
    summary = scene_video(planner, args.video, split=args.video_split, scene=args.video_scene,
                          start=args.video_start, frames=args.video_frames, top_k=args.top_k,
                          fps=args.video_fps)
    print(json.dumps(summary))
    return 0


def register(sub) -> None:
    p = sub.add_parser("demo", help="run the shipped tiny model on a few synthetic scenes",
                       description="Generate a few validation scenes of the synthetic world (cached), "
                       "run the shipped tiny checkpoint through them with its temporal state, and print "
                       "open-loop L2 / collision and routing weights; BEV pictures go to OUT/plots.")
    p.add_argument("--out", default="runs/demo", help="output directory")
    p.add_argument("--checkpoint", help="a stage-3 checkpoint (default: the shipped tiny model)")
    p.add_argument("--scenes", type=int, default=6, help="validation scenes to run")
    p.add_argument("--top-k", type=int, default=2, choices=(1, 2, 3))
    p.add_argument("--video", metavar="PATH.mp4",
                   help="instead of the evaluation, write one scene as a video of the viewer's "
                   "panels (six cameras, BEV with plan and ground truth, expert weights, timing)")
    p.add_argument("--video-split", default="val", choices=("val", "test", "turning", "train"))
    p.add_argument("--video-scene", type=int, default=0, help="scene index in the split")
    p.add_argument("--video-start", type=int, default=0, help="first frame (0..39)")
    p.add_argument("--video-frames", type=int, help="frames to write (default: to the scene's end)")
    p.add_argument("--video-fps", type=float, default=2.0,
                   help="frames per second of the file (2: real time, the world's 2 Hz)")
    p.set_defaults(func=_run)
