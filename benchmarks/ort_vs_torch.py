"""PyTorch vs ONNX Runtime latency of the planner, sparse vs dense experts, top-1 vs top-3.

    .venv/bin/python benchmarks/ort_vs_torch.py [--checkpoint DIR] [--config tiny] \
        [--batches 1 8] [--iters 30] [--threads N] [--json PATH]

Without ``--checkpoint`` a randomly initialised model of ``--config`` is saved with
``prismad.checkpoint.save_checkpoint`` and exported (sparse and dense) into ``--workdir``.
Prints one JSON object: median / p90 milliseconds per call for every (backend, execution,
batch, top_k), the rows each expert received, and the share of FLOPs each expert represents
(``torch.utils.flop_counter`` on the dense top-3 forward), so the saving of skipping two
experts can be set against the compute they stand for.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from export.onnx_export import export_checkpoint, numpy_example  # noqa: E402
from export.ort_planner import OrtPlanner  # noqa: E402
from prismad.devices import available_cpus  # noqa: E402
from prismad.checkpoint import save_checkpoint, weights_hash  # noqa: E402
from prismad.config import get_config  # noqa: E402
from prismad.model.prismad import PrismAD  # noqa: E402
from prismad.planner import TorchPlanner  # noqa: E402


def timed(planner, inputs, state, iters: int, warmup: int = 3) -> dict:
    for _ in range(warmup):
        planner.plan(inputs, state)
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        planner.plan(inputs, state)
        times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    return {"median_ms": round(statistics.median(times), 3),
            "p90_ms": round(times[int(0.9 * (len(times) - 1))], 3),
            "expert_rows": planner.expert_rows}


def flop_shares(model, cfg) -> dict:
    from torch.utils.flop_counter import FlopCounterMode

    inputs, state = numpy_example(cfg, 1)
    t_in = {k: torch.from_numpy(v) for k, v in inputs.items()}
    t_state = {k: torch.from_numpy(v) for k, v in state.items()}
    t_in["top_k"][:] = 3
    counter = FlopCounterMode(display=False, depth=None)
    with counter:  # (grad mode on: the counter's module tracker hooks autograd)
        model(t_in, t_state, execution="dense")
    counts = counter.get_flop_counts()
    total = sum(counts.get("Global", {}).values())
    out = {"total_gflop_per_frame": round(total / 1e9, 4)}
    for e in range(3):
        key = next((k for k in counts if k.endswith(f"experts.{e}")), None)
        flops = sum(counts[key].values()) if key else 0
        out[f"expert_{e}_share"] = round(flops / total, 4) if total else None
    out["idle_experts_share_at_top1"] = round(
        (out["expert_1_share"] or 0) + (out["expert_2_share"] or 0), 4)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--workdir", default="runs/bench_ort")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--iters", type=int, default=30)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    work = Path(args.workdir)
    work.mkdir(parents=True, exist_ok=True)
    threads = args.threads or available_cpus()
    torch.set_num_threads(threads)
    if args.checkpoint:
        ckpt = Path(args.checkpoint)
    else:
        torch.manual_seed(0)
        ckpt = save_checkpoint(PrismAD(get_config(args.config)).eval(), work / f"{args.config}_random")
    files = {}
    for execution in ("sparse", "dense"):
        path = work / f"model_{execution}.onnx"
        try:  # an earlier run's export of the same weights is reused
            meta = OrtPlanner(path, weights_sha256=weights_hash(ckpt), execution=execution,
                              cache=False).metadata
            files[execution] = {"path": str(path), "exporter": meta["exporter"], "export_s": None}
            continue
        except (OSError, ValueError):
            pass
        t0 = time.perf_counter()
        info = export_checkpoint(ckpt, path, execution=execution)
        files[execution] = {"path": str(path), "exporter": info["exporter"],
                            "export_s": round(time.perf_counter() - t0, 1)}

    planners = {}
    for execution in ("sparse", "dense"):
        planners[("torch", execution)] = TorchPlanner.from_checkpoint(ckpt, execution=execution)
        planners[("onnx", execution)] = OrtPlanner(files[execution]["path"], threads=threads,
                                                   cache_dir=work / "ort_cache")
    cfg = planners[("onnx", "sparse")].cfg
    flops = flop_shares(planners[("torch", "dense")].model, cfg)
    results = []
    for batch in args.batches:
        inputs, state = numpy_example(cfg, batch)
        for top_k in (1, 3):
            inputs["top_k"][:] = top_k
            inputs["expert_mask"][:] = True
            # round robin over the planners, so load from elsewhere hits them all alike
            times = {key: [] for key in planners}
            for key, planner in planners.items():  # warm-up
                for _ in range(3):
                    planner.plan(inputs, state)
            for _ in range(args.iters):
                for key, planner in planners.items():
                    t0 = time.perf_counter()
                    planner.plan(inputs, state)
                    times[key].append((time.perf_counter() - t0) * 1e3)
            for (backend, execution), planner in planners.items():
                t = sorted(times[(backend, execution)])
                planner.plan(inputs, state)
                results.append({"backend": backend, "execution": execution, "batch": batch,
                                "top_k": top_k, "median_ms": round(statistics.median(t), 3),
                                "p90_ms": round(t[int(0.9 * (len(t) - 1))], 3),
                                "expert_rows": planner.expert_rows})
                print(json.dumps(results[-1]), file=sys.stderr, flush=True)
    report = {
        "config": cfg.name,
        "machine": {"cpu": platform.processor() or platform.machine(), "threads": threads,
                    "available_cpus": available_cpus(), "torch": torch.__version__,
                    "onnxruntime": __import__("onnxruntime").__version__},
        "exports": files,
        "flops": flops,
        "results": results,
    }

    def ms(backend, execution, batch, k):
        return next(r["median_ms"] for r in results if (r["backend"], r["execution"], r["batch"],
                                                         r["top_k"]) == (backend, execution, batch, k))

    report["summary"] = {
        f"{b}/b{batch}": {
            "top1_sparse_ms": ms(b, "sparse", batch, 1), "top3_sparse_ms": ms(b, "sparse", batch, 3),
            "top1_dense_ms": ms(b, "dense", batch, 1),
            "sparse_top1_saving_vs_dense": round(1 - ms(b, "sparse", batch, 1) / ms(b, "dense", batch, 1), 3),
        }
        for b in ("torch", "onnx") for batch in args.batches
    }
    text = json.dumps(report, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", str(available_cpus()))
    sys.exit(main())
