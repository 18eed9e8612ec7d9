"""``prismad params``: parameters per component and active parameters per top-K."""

from __future__ import annotations

import torch

from prismad.config import EXPERT_NAMES, ModelConfig, get_config

# The paper's Table (efficiency): total parameters at top-1/2/3.
PAPER_PARAMS_M = {1: 89.0, 2: 101.0, 3: 112.0}


def parameter_report(cfg: ModelConfig) -> dict:
    """Counts on the ``meta`` device (no memory, instant even for the paper config)."""
    from prismad.model.prismad import PrismAD, count_parameters

    with torch.device("meta"):
        model = PrismAD(cfg)
    components = {
        "backbone": count_parameters(model.encoder.backbone),
        "neck": count_parameters(model.encoder.neck),
        "detection_head": count_parameters(model.det_head),
        "map_head": count_parameters(model.map_head),
        "ego_and_intent_tokens": count_parameters(model.ego_encoder) + count_parameters(model.partition),
        "router": count_parameters(model.router),
    }
    for name, expert in zip(EXPERT_NAMES, model.experts):
        components[f"expert_{name}"] = count_parameters(expert)
    total = count_parameters(model)
    assert total == sum(components.values()), "every parameter belongs to one component"
    per_expert = components["expert_interaction"]
    shared = total - 3 * per_expert
    active = {k: shared + k * per_expert for k in (1, 2, 3)}
    return {
        "config": cfg.name,
        "components": components,
        "total": total,
        "shared": shared,
        "per_expert": per_expert,
        # Top-K executes K experts when both heads pick the same ones; at K = 2 the two heads
        # may pick different second experts, so the worst case runs all three.
        "active_by_top_k": {str(k): v for k, v in active.items()},
        "max_executed_by_top_k": {"1": shared + per_expert, "2": total, "3": total},
        "paper_by_top_k_millions": {str(k): v for k, v in PAPER_PARAMS_M.items()},
    }


def _format(report: dict) -> str:
    lines = [f"config {report['config']}: {report['total'] / 1e6:.2f}M parameters"]
    for name, n in report["components"].items():
        lines.append(f"  {name:<24} {n / 1e6:8.3f}M")
    lines.append("  top-K   active   paper")
    for k, v in report["active_by_top_k"].items():
        paper = report["paper_by_top_k_millions"][k]
        lines.append(f"  top-{k}  {v / 1e6:6.2f}M  {paper:5.1f}M")
    return "\n".join(lines)


def _run(args) -> int:
    from prismad.errors import write_json

    report = parameter_report(get_config(args.config))
    print(_format(report))
    write_json(args.json, report)
    return 0


def register(sub) -> None:
    p = sub.add_parser("params", help="count parameters per component and per top-K",
                       description="Count the model's parameters per component (backbone, neck, "
                       "detection, map, each expert, router) and the active parameters at "
                       "top-1/2/3, next to the paper's 89M/101M/112M.")
    p.add_argument("--config", default="paper", help="preset (paper, tiny, xs) or a config .json")
    p.add_argument("--json", metavar="PATH", help="write the report as JSON")
    p.set_defaults(func=_run)
