"""The anchor and diffusion variants side by side, in the paper's table form (Top-K | Params |
FPS), from ``prismad bench fps`` reports of each variant (measured one after the other: a
shared machine's load differs between them, so compare within a column with care).

    python -m benchmarks.variants runs/bench/fps_anchor.json runs/bench/fps_diffusion.json \
        --markdown benchmarks/results/fps_tiny_variants.md
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from benchmarks.fps import rederive


def _variant(report: dict) -> str:
    cfg = report.get("model_config") or {}
    kind = (cfg.get("planner") or {}).get("kind")
    return kind or ("diffusion" if "diffusion" in str(report.get("config")) else "anchor")


def variants_markdown(reports: list[dict]) -> str:
    """Batch 1, sparse execution, full model: one row per (top-K, variant)."""
    backends = list(dict.fromkeys(r["backend"] for rep in reports for r in rep["rows"]
                                  if r["part"] == "model"))
    lines = ["| Top-K | Planner | Params (active) | Params (total) | Experts executed / frame | "
             + " | ".join(f"FPS {b}" for b in backends) + " |",
             "|" + "---|" * (5 + len(backends))]
    ks = sorted({r["top_k"] for rep in reports for r in rep["rows"]})
    for k in ks:
        for rep in reports:
            sel = [r for r in rep["rows"] if r["part"] == "model" and r["execution"] == "sparse"
                   and r["batch_size"] == 1 and r["top_k"] == k]
            if not sel:
                continue
            by_b = {r["backend"]: r for r in sel}
            any_r = sel[0]
            lines.append(f"| {k} | {_variant(rep)} (`{rep['config']}`) | {any_r['active_params'] / 1e6:.2f}M "
                         f"| {any_r['total_params'] / 1e6:.2f}M | {any_r['experts_executed_per_frame']:.2f} | "
                         + " | ".join(f"{by_b[b]['fps']:.2f}" if b in by_b else "" for b in backends) + " |")
    notes = []
    for rep in reports:
        m = rep["machine"]
        load = m.get("load", {})
        notes.append(f"- `{rep['config']}`: {m['date_utc']}, {m['threads']} thread(s), checkpoint "
                     f"`{rep['checkpoint']['source']}`, load average {load.get('loadavg_1m')} at the start "
                     f"and {m.get('load_after', {}).get('loadavg_1m')} at the end, training job running: "
                     f"{load.get('training_job_running')}" + (f"; {rep['note']}" if rep.get("note") else ""))
    return "\n".join(lines + [""] + notes) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("reports", nargs="+", help="bench fps --json reports, one per variant")
    p.add_argument("--markdown", metavar="PATH")
    args = p.parse_args(argv)
    reports = [rederive(json.loads(Path(r).read_text())) for r in args.reports]
    text = variants_markdown(reports)
    print(text)
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
