"""``prismad demo``: the shipped tiny model on the synthetic world, end to end, in a minute."""

from __future__ import annotations

import json
from pathlib import Path

SHIPPED = Path(__file__).resolve().parents[2] / "checkpoints" / "tiny"


def _run(args) -> int:
    from types import SimpleNamespace

    from prismad.cli import UserError, write_json
    from prismad.commands.eval import evaluate, markdown

    ckpt = Path(args.checkpoint) if args.checkpoint else SHIPPED / "stage3"
    if not (ckpt / "model.safetensors").is_file():
        raise UserError(f"no checkpoint at {ckpt}: train one with 'prismad train --config tiny --out DIR'")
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


def register(sub) -> None:
    p = sub.add_parser("demo", help="run the shipped tiny model on a few synthetic scenes",
                       description="Generate a few validation scenes of the synthetic world (cached), "
                       "run the shipped tiny checkpoint through them with its temporal state, and print "
                       "open-loop L2 / collision and routing weights; BEV pictures go to OUT/plots.")
    p.add_argument("--out", default="runs/demo", help="output directory")
    p.add_argument("--checkpoint", help="a stage-3 checkpoint (default: the shipped tiny model)")
    p.add_argument("--scenes", type=int, default=6, help="validation scenes to run")
    p.add_argument("--top-k", type=int, default=2, choices=(1, 2, 3))
    p.set_defaults(func=_run)
