"""``prismad params``: parameters per component and active parameters per top-K."""

from __future__ import annotations

from prismad.config import get_config
from prismad.parameters import parameter_report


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
