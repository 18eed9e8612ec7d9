"""``prismad closed-loop``: NeuroNCAP's closed-loop protocol against a planner server.

    prismad closed-loop --checkpoint runs/tiny/stage3 --stage1 runs/tiny/stage1 --top-k 1,2,3 \\
        --scenarios stationary,frontal,side --runs 3 --seed 0 --json closed_loop.json --plot docs/

With ``--checkpoint`` a local server (``serving.loopback.planner_server``: the ``serving`` app on
uvicorn, 127.0.0.1, a free port) is started for each evaluated model and stopped at the end; with ``--url`` the same HTTP client
drives any server that speaks NeuroNCAP's model API (``/alive``, ``/reset``, ``/infer``).
The no-reaction run (the reference of the score) and NeuroNCAP's rule-based baseline run
in-process on the same seeded scenarios.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

LABELS = {"no_reaction": "No reaction", "rule_based": "Rule-based (GT corridor, NeuroNCAP)",
          "stage1": "Stage-1 single planner"}


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "closed-loop", help="NeuroNCAP-style closed-loop safety test (stationary/frontal/side)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--checkpoint", metavar="PATH",
                     help="checkpoint directory; a local server is started for it (stage-3 "
                          "checkpoints, and stage-1 ones with their single planner)")
    src.add_argument("--url", metavar="URL",
                     help="a running NeuroNCAP model server, e.g. http://127.0.0.1:8000")
    p.add_argument("--stage1", metavar="PATH",
                   help="also evaluate this stage-1 checkpoint (single planner), served the same way")
    p.add_argument("--top-k", default=None, metavar="K[,K...]",
                   help="experts per head for --checkpoint, one table row per value (e.g. 1,2,3; "
                        "default: the checkpoint's default). Not available with --url: the "
                        "NeuroNCAP API carries no top-K, the server's default applies")
    p.add_argument("--collision-check", action="store_true",
                   help="serve --checkpoint and --stage1 with the inference-time collision-aware "
                        "plan check on (the plan retimed to stop short of a detected agent's "
                        "predicted path; docs/ARCHITECTURE.md, \"Collision-aware plan check\")")
    p.add_argument("--scenarios", default="stationary,frontal,side",
                   help="comma-separated categories (default: all three)")
    p.add_argument("--runs", type=int, default=3, help="jittered runs per base scene (default 3)")
    p.add_argument("--scenes", type=int, default=None, metavar="M",
                   help="base scenes per category (default: all, see --list-scenes)")
    p.add_argument("--seed", type=int, default=0, help="seed of the jitter draws (default 0)")
    p.add_argument("--image-size", default="auto", metavar="WxH",
                   help="camera frames sent to the server. auto: with --checkpoint the model's input "
                        "width at the native 16:9 aspect (e.g. 256x144 for tiny: the server only "
                        "crops, no resampling); with --url NeuroNCAP's 1600x900")
    p.add_argument("--no-baselines", action="store_true",
                   help="skip the rule-based baseline (the no-reaction reference always runs)")
    p.add_argument("--threads", type=int, default=0,
                   help="model threads of the local server (0: all cores)")
    p.add_argument("--timeout", type=float, default=120.0, help="HTTP timeout per request, s")
    p.add_argument("--json", metavar="PATH", help="write the full result (runs, scores, table) here")
    p.add_argument("--markdown", metavar="PATH", help="write the table (Table II form) here")
    p.add_argument("--plot", metavar="DIR",
                   help="write closed_loop_frontal_strip.png: BEV + front camera at several "
                        "steps of the first frontal run of the last evaluated model")
    p.add_argument("--list-scenes", action="store_true", help="print the base scenes and exit")
    p.add_argument("--quiet", action="store_true", help="no per-run progress lines")
    p.set_defaults(func=run)


def _parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--image-size must be WxH (e.g. 256x144) or auto, got {text!r}") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise ValueError(f"--image-size {text}: width and height must be 16..4096")
    return h, w


def _parse_top_k(text: str | None) -> list[int | None]:
    if text is None:
        return [None]
    try:
        ks = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--top-k must be integers in 1..3, got {text!r}") from None
    if not ks or any(k not in (1, 2, 3) for k in ks):
        raise ValueError(f"--top-k must be integers in 1..3, got {text!r}")
    return ks


# ------------------------------------------------------------------------------------------
# local server


class FixedTopKPlanner:
    """A planner that answers every frame at one top-K (the NeuroNCAP API has no such field)."""

    def __init__(self, inner, top_k: int):
        self.inner, self.top_k = inner, int(top_k)
        self.model_id = f"{inner.model_id}-top{self.top_k}"

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def plan(self, inputs, state):
        inputs = dict(inputs)
        inputs["top_k"] = np.full_like(np.asarray(inputs["top_k"]), self.top_k)
        return self.inner.plan(inputs, state)


def load_planner(path: str | Path, threads: int = 0, top_k: int | None = None,
                 collision_check: bool | None = None):
    """A TorchPlanner for a stage-3 checkpoint, or for a stage-1 one (its single planner)."""
    from export.planners import load_planner as load

    path = Path(path)
    planner = load(path, "torch", threads or None, allow_stage1=True, collision_check=collision_check)
    stage1 = getattr(planner, "stage", None) == 1
    if stage1 and top_k is not None:
        raise ValueError(f"{path} is a stage-1 checkpoint (one planner): --top-k does not apply")
    planner.stage = 1 if stage1 else 3
    if top_k is not None:
        planner = FixedTopKPlanner(planner, top_k)
    return planner


# ------------------------------------------------------------------------------------------
# table


def table_rows(results: dict, categories) -> list[dict]:
    rows = []
    for name, res in results.items():
        agg = res["aggregate"]
        rows.append({"name": name, "label": res.get("label", name), "score": agg["score"],
                     "collision_rate": agg["collision_rate"],
                     "per_category": {c: {"score": agg["per_category"][c]["score"],
                                          "collision_rate": agg["per_category"][c]["collision_rate"]}
                                      for c in categories if c in agg["per_category"]}})
    return rows


def markdown_table(rows: list[dict], categories) -> str:
    cats = [c for c in ("stationary", "frontal", "side") if c in categories]
    short = {"stationary": "Stat.", "frontal": "Frontal", "side": "Side"}
    head = ("| Method | " + " | ".join(f"Score {short[c]}" for c in cats) + " | Score Avg. | "
            + " | ".join(f"CR {short[c]} (%)" for c in cats) + " | CR Avg. (%) |")
    sep = "|---|" + "---:|" * (2 * len(cats) + 2)
    lines = [head, sep]
    for r in rows:
        pc = r["per_category"]
        lines.append(f"| {r['label']} | " + " | ".join(f"{pc[c]['score']:.2f}" for c in cats)
                     + f" | **{r['score']:.2f}** | "
                     + " | ".join(f"{pc[c]['collision_rate']:.1f}" for c in cats)
                     + f" | **{r['collision_rate']:.1f}** |")
    return "\n".join(lines)


def markdown_report(payload: dict) -> str:
    """The table with a caption saying what was run (the --markdown file)."""
    pr = payload["protocol"]
    n_scenes = len(pr["base_scenes"])
    models = [f"{r['label']}: {r['model_id']}" for r in payload["results"].values() if r.get("model_id")]
    caption = (
        f"Closed loop, NeuroNCAP protocol in the synthetic world: {n_scenes} base scenes "
        f"({', '.join(pr['categories'])}) x {pr['runs_per_scene']} jittered runs, seed {pr['seed']}, "
        f"{pr['duration_s']:g} s scenarios, {pr['step_s']:g} s steps ({pr['priming_steps']} priming), "
        f"frames {pr['image_size'][0]}x{pr['image_size'][1]}. Score 0-5 (higher is better), "
        "averaged over runs, then scenes, then categories; CR = collision rate (%).")
    lines = [caption, "", payload["table_markdown"]]
    if models:
        lines += ["", "Models: " + "; ".join(models) + "."]
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------
# command


def run(args) -> int:
    from prismad.errors import UserError, write_json
    from prismad.closedloop import runner as R
    from prismad.closedloop.baselines import RuleBased
    from prismad.closedloop.client import NeuroNCAPClient, ServerError
    from prismad.closedloop.scenarios import CATEGORIES, base_scenes, describe

    cats = [c.strip() for c in args.scenarios.split(",") if c.strip()]
    bad = [c for c in cats if c not in CATEGORIES]
    if not cats or bad:
        raise UserError(f"--scenarios: unknown {', '.join(bad) or '(none given)'}; use {','.join(CATEGORIES)}")
    scenes = base_scenes(cats, args.scenes)
    if args.list_scenes:
        for b in scenes:
            print(describe(b))
        return 0
    if not args.checkpoint and not args.url:
        raise UserError("give --checkpoint PATH (a local server is started) or --url URL")
    if args.runs < 1:
        raise UserError("--runs must be at least 1")
    top_ks = _parse_top_k(args.top_k)
    if args.url and args.top_k:
        raise UserError("--top-k needs --checkpoint: the NeuroNCAP API has no top-K field "
                        "(start the server with the wanted model instead)")
    if args.url and args.collision_check:
        raise UserError("--collision-check needs --checkpoint: a server at --url runs its own model")
    log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
    logging.getLogger("prismad.serving").setLevel(logging.WARNING)

    models = []  # (name, label, checkpoint or None, top_k)
    if args.stage1:
        models.append(("stage1", LABELS["stage1"], args.stage1, None))
    if args.checkpoint:
        for k in top_ks:
            name = "prismad" if k is None else f"prismad_top{k}"
            models.append((name, "PrismAD" + ("" if k is None else f" top-{k}"), args.checkpoint, k))
    else:
        models.append(("server", f"server {args.url}", None, None))

    if args.collision_check:  # the same weights, another plan: say so in every row
        models = [(n, f"{label} + collision check", path, k) for n, label, path, k in models]
    planners = {}
    for i, (name, label, path, k) in enumerate(models):  # load first: a bad path fails early
        if path is not None:
            planners[name] = load_planner(path, args.threads, k, True if args.collision_check else None)
            if planners[name].stage == 1 and name != "stage1":  # --checkpoint of a stage-1 model
                models[i] = (name, LABELS["stage1"] + (" + collision check" if args.collision_check else ""), path, k)
    if args.image_size == "auto":
        if planners:
            w = next(iter(planners.values())).cfg.image_width
            hw = (int(round(w * 9 / 16)), int(w))
        else:
            hw = (900, 1600)
    else:
        hw = _parse_size(args.image_size)

    t0 = time.perf_counter()
    log(f"closed loop: {len(scenes)} base scenes x {args.runs} runs, seed {args.seed}, frames {hw[1]}x{hw[0]}")
    prepared = R.prepare_runs(cats, args.runs, args.seed, args.scenes, progress=log)
    results = {}
    ref_rows = []
    for item in prepared:
        sc = item["scenario"]
        ref_rows.append({"category": sc["category"], "scene": sc["scene_name"], "run": sc["run"],
                         **item["reference"], "score": 0.0 if item["reference"]["collided"] else 5.0})
    from prismad.metrics import aggregate_neuroncap

    results["no_reaction"] = {"label": LABELS["no_reaction"], "aggregate": aggregate_neuroncap(ref_rows),
                              "runs": ref_rows}
    if not args.no_baselines:
        res = R.evaluate_policy(prepared, RuleBased, progress=log)
        res.pop("recorded")
        results["rule_based"] = {"label": LABELS["rule_based"], **res}

    recorded = None
    for name, label, path, k in models:
        try:
            if path is not None:
                from serving.loopback import planner_server

                with planner_server(planners[name], args.threads) as url:
                    res = _evaluate_server(R, prepared, url, name, hw, args, log)
            else:
                res = _evaluate_server(R, prepared, args.url, name, hw, args, log)
        except ServerError as exc:
            raise UserError(str(exc)) from None
        rec = res.pop("recorded")
        if rec is not None:
            recorded = dict(rec, policy=label)
        entry = {"label": label, **res}
        if path is not None:
            entry.update(checkpoint=str(path), model_id=planners[name].model_id,
                         stage=getattr(planners[name], "stage", None), top_k=k)
        results[name] = entry

    rows = table_rows(results, cats)
    table = markdown_table(rows, cats)
    payload = {
        "protocol": {
            "categories": cats, "runs_per_scene": args.runs, "seed": args.seed,
            "base_scenes": [describe(b) for b in scenes], "step_s": R.STEP_S,
            "priming_steps": R.PRIMING_STEPS, "collision_substeps": R.SUBSTEPS,
            "duration_s": prepared[0]["scenario"]["duration"] if prepared else None,
            "ego_box": list(R.NEURONCAP_EGO), "vehicle_classes": sorted(R.VEHICLE_CLASSES),
            "image_size": [hw[1], hw[0]], "controller": "pure pursuit + progress/speed control, "
            "kinematic bicycle, 10 Hz", "server": args.url or "local (uvicorn, 127.0.0.1)",
            "collision_check": bool(args.collision_check),
        },
        "table": rows,
        "table_markdown": table,
        "scenarios": prepared,
        "results": results,
        "seconds": round(time.perf_counter() - t0, 1),
    }
    if args.plot and recorded is not None:
        from prismad.closedloop.plots import strip_figure

        out = strip_figure(recorded, Path(args.plot) / "closed_loop_frontal_strip.png")
        payload["plots"] = [str(out)]
        log(f"wrote {out}")
    print(table)
    write_json(args.json, payload)
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(markdown_report(payload))
    return 0


def _evaluate_server(R, prepared, url, name, hw, args, log) -> dict:
    from prismad.closedloop.client import NeuroNCAPClient

    with NeuroNCAPClient(url, timeout_s=args.timeout) as client:
        client.wait_alive(60.0)
        record = "frontal" if args.plot else None
        res = R.evaluate_policy(prepared, lambda: R.ServerPolicy(client, name=name), render_hw=hw,
                                progress=log, record_first=record)
        res["aggregate"]["infer_requests"] = client.requests
        res["aggregate"]["infer_seconds_mean"] = round(client.seconds / max(client.requests, 1), 4)
    return res


__all__ = ["register", "run", "load_planner", "markdown_table", "FixedTopKPlanner"]
