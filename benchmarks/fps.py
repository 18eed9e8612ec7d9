"""``prismad bench fps``: frames per second per (config, backend, execution, top-K, batch size).

What one run measures, all in one process so that comparisons are ratios within the run:

- the machine's fp32 GEMM peak (``torch.mm``, best of a few sizes) for the efficiency column;
- the full model through the planner interface (``TorchPlanner`` / ``OrtPlanner``) on rendered
  frames of the synthetic world, the temporal state threaded across frames of each sequence
  lane (a fresh state when a lane wraps around); warm-up calls first, then timed calls in
  *interleaved blocks*: every (backend, execution, top-K) stream of one batch size gets
  ``block`` consecutive calls per round, in a new (seeded) row order every round, rounds repeat
  until each has ``iters`` calls, so a drift in machine speed (other jobs, clocks) and the cache
  warm-up after a switch of row hit every row alike;
- the planning head alone (partition, router, the experts, fusion; perception excluded) on
  perception outputs cached from the same frames (:mod:`benchmarks.head`), the same way;
- FLOPs per frame counted with ``torch.utils.flop_counter.FlopCounterMode`` on the very
  batches that are timed: on the sparse path it counts the experts that actually ran (rows
  each expert received), on the dense path all three. The counter covers matmuls,
  convolutions and attention (``mm``, ``addmm``, ``bmm``, ``convolution``, SDPA); element-wise
  ops, ``grid_sample`` (deformable aggregation) and gathers do no counted FLOPs;
- a ``torch.profiler`` profile of one batch-1 top-3 forward: the top operators by self time.

The sparse-execution efficiency per backend and batch size is ``((t3 - t1) / t3) /
((F3 - F1) / F3)``, t the median time per frame and F the counted FLOPs per frame on the
sparse path at top-3 and top-1: 1.0 means every skipped FLOP saved its share of time; a build
that skips nothing scores 0 (the dense rows show it). Its 90% interval comes from bootstrap
resamples of the timed calls of both rows.
"""

from __future__ import annotations

import math
import random
import time
from pathlib import Path

import numpy as np

from benchmarks.common import (FrameSource, Stream, exported_model, gemm_peak, timed_step,
                               latency_summary, machine_info, resolve_checkpoint)
from prismad.devices import available_cpus

EXECUTIONS = ("sparse", "dense")
BACKENDS = ("torch", "onnx")
# a backend row may carry variants, ``base:variant[:variant]``: e.g. ``torch:reference`` (the
# reference deformable aggregation, for the speed-up within one run), ``torch:compile``
# (torch.compile), ``onnx:int8`` / ``onnx:fp16`` (prismad export --precision), ``onnx:cuda`` /
# ``onnx:tensorrt`` (execution providers), ``onnx:reference``
VARIANTS = {"torch": ("reference", "compile"),
            "onnx": ("reference", "fp16", "int8", "cuda", "tensorrt")}


def parse_backends(text: str) -> list[str]:
    """Comma list of ``torch``/``onnx`` with optional ``:variant`` suffixes (:data:`VARIANTS`)."""
    out = []
    for item in str(text).split(","):
        item = item.strip()
        if not item:
            continue
        base, *mods = item.split(":")
        if base not in VARIANTS or any(m not in VARIANTS[base] for m in mods) or len(set(mods)) != len(mods):
            raise ValueError(f"--backend: {item!r}: use torch or onnx, with variants "
                             + "; ".join(f"{b}:{'|'.join(v)}" for b, v in VARIANTS.items()))
        if "fp16" in mods and "int8" in mods:
            raise ValueError(f"--backend: {item!r}: one precision per row")
        out.append(item)
    if not out:
        raise ValueError("--backend: expected at least one backend")
    return list(dict.fromkeys(out))


def backend_parts(label: str) -> tuple[str, set]:
    base, *mods = label.split(":")
    return base, set(mods)
_COMPONENTS = ("encoder", "det_head", "map_head", "ego_encoder", "partition", "router",
               "experts.0", "experts.1", "experts.2")


# -- FLOPs ------------------------------------------------------------------------------------
def count_flops(call) -> tuple[int, dict]:
    """FLOPs of ``call()`` and per model component (FlopCounterMode needs grad mode on: its
    module tracker hooks autograd; nothing is backpropagated)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False, depth=None)
    with torch.enable_grad(), counter:
        call()
    counts = counter.get_flop_counts()
    total = int(sum(counts.get("Global", {}).values()))
    parts = {}
    for key, ops in counts.items():
        for comp in _COMPONENTS:
            if key.endswith("." + comp):
                parts[comp] = parts.get(comp, 0) + int(sum(ops.values()))
    return total, parts


def model_flops(model, inputs: dict, state: dict, execution: str) -> tuple[int, dict, list]:
    import torch

    dev = next(model.parameters()).device
    t_in = {k: torch.from_numpy(np.ascontiguousarray(v)).to(dev) for k, v in inputs.items()}
    t_st = {k: torch.from_numpy(np.ascontiguousarray(v)).to(dev) for k, v in state.items()}
    aux = {}

    def run():
        out, state, aux["step"] = model(t_in, t_st, execution=execution)
        return out, state

    total, parts = count_flops(run)
    return total, parts, list(aux["step"]["expert_rows"])


# -- planners with autocast (CUDA) --------------------------------------------------------------
class AutocastPlanner:
    """A TorchPlanner's model under ``torch.autocast`` (fp16/bf16 on CUDA); float outputs and
    state come back as float32 numpy, so the interface (and the state fed back) is unchanged."""

    def __init__(self, planner, dtype):
        self.planner, self.dtype = planner, dtype
        self.backend, self.execution, self.cfg = planner.backend, planner.execution, planner.cfg

    def initial_state(self, batch):
        return self.planner.initial_state(batch)

    @property
    def expert_rows(self):
        return self.planner.expert_rows

    def plan(self, inputs, state):
        import torch

        from prismad.interface import validate_batch

        validate_batch(self.cfg, inputs, state)
        dev = self.planner.device
        t_in = {k: torch.from_numpy(np.ascontiguousarray(v)).to(dev) for k, v in inputs.items()}
        t_st = {k: torch.from_numpy(np.ascontiguousarray(v)).to(dev) for k, v in state.items()}
        with torch.inference_mode(), torch.autocast(dev.type, dtype=self.dtype):
            forward = getattr(self.planner, "_forward", self.planner.model)  # (torch.compile'd)
            out, new_state, _ = forward(t_in, t_st, execution=self.execution)

        def conv(d):
            return {k: (v.float() if v.is_floating_point() else v).cpu().numpy() for k, v in d.items()}
        return conv(out), conv(new_state)


def _precision_dtype(precision: str):
    import torch

    return {"fp32": None, "fp16": torch.float16, "bf16": torch.bfloat16}[precision]


# -- the run ------------------------------------------------------------------------------------
class _HeadStream:
    """The planning head fed cached perception outputs (cycled), at one top-K."""

    def __init__(self, runner, cache: list[dict], top_k: int):
        self.runner, self.cache, self.top_k = runner, cache, top_k
        self.batch = cache[0]["command"].shape[0]
        self.step_no = 0
        self.times, self.executed, self.active = [], [], []

    def step(self, record: bool = True, sync=None) -> float:
        inputs = dict(self.cache[self.step_no % len(self.cache)])
        inputs["top_k"] = np.full(self.batch, self.top_k, np.int64)
        return timed_step(self, lambda: self.runner.run(inputs), self.runner, record, sync)


def _interleave(streams: dict, iters: int, warmup: int, block: int, sync, log, label: str,
                max_seconds: float | None = None) -> None:
    for s in streams.values():
        for _ in range(warmup):
            s.step(record=False, sync=sync)
    rounds = math.ceil(iters / block)
    t_start = time.perf_counter()
    # a new row order every round (seeded): a row's block starts with caches its predecessor
    # left cold, and in a fixed order the same rows (e.g. each session's top-1) would always
    # pay that warm-up
    order, rng = list(streams.values()), random.Random(0)
    for r in range(rounds):
        rng.shuffle(order)
        for s in order:
            for _ in range(min(block, iters - r * block)):
                s.step(sync=sync)
        if max_seconds and time.perf_counter() - t_start > max_seconds and r + 1 < rounds:
            log(f"  {label}: stopping after {r + 1} of {rounds} rounds (--max-seconds)")
            break
    log(f"  {label}: {sum(len(s.times) for s in streams.values())} timed calls in "
        f"{time.perf_counter() - t_start:.1f} s")


def _row(key, stream, cfg, params, flops, peak, block: int, part: str) -> dict:
    backend, execution, top_k, batch = key
    executed = float(np.mean(stream.executed)) / batch
    active = float(np.mean(stream.active)) / batch
    per_expert = params["per_expert"]
    base = params["shared"] if part == "model" else params["head_shared"]
    row = {
        "config": cfg.name, "part": part, "backend": backend, "execution": execution,
        "top_k": top_k, "batch_size": batch,
        "total_params": params["total"] if part == "model" else params["head_total"],
        "active_params": int(round(base + per_expert * active)),
        "executed_params": int(round(base + per_expert * executed)),
        "experts_executed_per_frame": round(executed, 3),
        "experts_active_per_frame": round(active, 3),
        "gflops_per_frame": round(flops[(part, execution, top_k, batch)] / 1e9, 5),
        "active_gflops_per_frame": round(flops[(part, "sparse", top_k, batch)] / 1e9, 5),
        "times_ms": [round(t * 1e3, 3) for t in stream.times],
    }
    return derive_row(row, peak)


def derive_row(row: dict, peak: float | None) -> dict:
    """The timing figures of a row from its calls (``times_ms``): fps from the median call
    (robust to a shared machine's spikes; ``fps_mean`` is calls / total time), latency
    percentiles per call, achieved GFLOP/s and its share of the GEMM peak."""
    times = [t / 1e3 for t in row["times_ms"]]
    batch = row["batch_size"]
    lat = latency_summary(times)
    ms_frame = lat["latency_ms_p50"] / batch
    achieved = row["gflops_per_frame"] * 1e3 / ms_frame if ms_frame > 0 else None
    row.update({
        "iterations": len(times),
        "fps": round(batch * 1e3 / lat["latency_ms_p50"], 3),
        "fps_mean": round(batch * len(times) / sum(times), 3),
        **lat, "ms_per_frame_p50": round(ms_frame, 4),
        "achieved_gflops": round(achieved, 3) if achieved is not None else None,
        "efficiency_vs_peak": round(achieved / peak, 5) if achieved is not None and peak else None,
    })
    times_ms = row.pop("times_ms")
    row["times_ms"] = times_ms  # last: the raw calls after the figures in the JSON
    return row


def rederive(report: dict) -> dict:
    """Recompute every derived figure of a saved report from its raw calls."""
    peak = report["gemm_peak"]["gflops"]
    for r in report["rows"]:
        derive_row(r, peak)
    report["sparse_efficiency"] = sparse_efficiency(report["rows"])
    report["variant_speedup"] = variant_speedup(report["rows"])
    return report


def variant_speedup(rows: list[dict]) -> list[dict]:
    """FPS of each backend variant over its base row (``torch`` over ``torch:reference``, i.e.
    the fast deformable aggregation over the reference one; ``onnx:int8`` over ``onnx``; ...),
    per (part, execution, top-K, batch): ratios within one run."""
    by_key = {(r["part"], r["backend"], r["execution"], r["top_k"], r["batch_size"]): r for r in rows}
    out = []
    for (part, backend, execution, k, batch), r in by_key.items():
        base, mods = backend_parts(backend)
        if "reference" in mods:  # the reference is the base of the fast row
            fast = by_key.get((part, ":".join([base] + sorted(mods - {"reference"})), execution, k, batch))
            if fast is not None:
                out.append({"part": part, "row": fast["backend"], "over": backend, "execution": execution,
                            "top_k": k, "batch_size": batch, "speedup": round(fast["fps"] / r["fps"], 3),
                            "fps": fast["fps"], "fps_over": r["fps"]})
        elif mods:
            plain = by_key.get((part, base, execution, k, batch))
            if plain is not None:
                out.append({"part": part, "row": backend, "over": base, "execution": execution,
                            "top_k": k, "batch_size": batch, "speedup": round(r["fps"] / plain["fps"], 3),
                            "fps": r["fps"], "fps_over": plain["fps"]})
    return out


def _bootstrap_efficiency(ms1, ms3, flop_saving: float, n: int = 2000, seed: int = 0):
    """5th and 95th percentiles of the efficiency over bootstrap resamples of both rows' calls
    (``scipy.stats.bootstrap``, percentile method, the rows resampled independently; median per
    resample, as the point estimate)."""
    from scipy.stats import bootstrap

    def efficiency(a, b, axis=-1):
        m1, m3 = np.median(a, axis=axis), np.median(b, axis=axis)
        return ((m3 - m1) / m3) / flop_saving

    ci = bootstrap((np.asarray(ms1, np.float64), np.asarray(ms3, np.float64)), efficiency,
                   n_resamples=n, vectorized=True, confidence_level=0.90, method="percentile",
                   random_state=np.random.default_rng(seed)).confidence_interval
    return float(ci.low), float(ci.high)


def sparse_efficiency(rows: list[dict]) -> list[dict]:
    """((t3 - t1) / t3) / ((F3 - F1) / F3) per (part, backend, execution, batch)."""
    out = []
    groups = {}
    for r in rows:
        groups.setdefault((r["part"], r["backend"], r["execution"], r["batch_size"]), {})[r["top_k"]] = r
    for (part, backend, execution, batch), by_k in groups.items():
        if 1 not in by_k or 3 not in by_k:
            continue
        r1, r3 = by_k[1], by_k[3]
        t1, t3 = r1["ms_per_frame_p50"], r3["ms_per_frame_p50"]
        f1, f3 = r1["active_gflops_per_frame"], r3["active_gflops_per_frame"]
        flop_saving = (f3 - f1) / f3 if f3 else 0.0
        time_saving = (t3 - t1) / t3 if t3 else 0.0
        eff = time_saving / flop_saving if flop_saving > 0 else None
        entry = {"part": part, "backend": backend, "execution": execution, "batch_size": batch,
                 "ms_per_frame_top1": t1, "ms_per_frame_top3": t3,
                 "gflops_per_frame_top1": f1, "gflops_per_frame_top3": f3,
                 "time_saving": round(time_saving, 4), "flop_saving": round(flop_saving, 4),
                 "efficiency": round(eff, 3) if eff is not None else None}
        if flop_saving > 0 and len(r1["times_ms"]) >= 2 and len(r3["times_ms"]) >= 2:
            lo, hi = _bootstrap_efficiency(r1["times_ms"], r3["times_ms"], flop_saving)
            entry["efficiency_90ci"] = [round(lo, 3), round(hi, 3)]
        out.append(entry)
    return out


def profile_top_ops(model, inputs: dict, state: dict, top: int = 3) -> dict:
    """Top operators by self CPU time of one forward (torch.profiler)."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    t_in = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in inputs.items()}
    t_st = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in state.items()}
    dev = next(model.parameters()).device
    t_in = {k: v.to(dev) for k, v in t_in.items()}
    t_st = {k: v.to(dev) for k, v in t_st.items()}
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if dev.type == "cuda" else [])
    with torch.inference_mode(), profile(activities=acts, record_shapes=False) as prof:
        t0 = time.perf_counter()
        model(t_in, t_st, execution="sparse")
        wall = time.perf_counter() - t0
    events = [e for e in prof.key_averages() if e.key.startswith("aten::")]
    total = sum(e.self_cpu_time_total for e in events) or 1
    events.sort(key=lambda e: e.self_cpu_time_total, reverse=True)
    ops = [{"op": e.key, "self_cpu_ms": round(e.self_cpu_time_total / 1e3, 2),
            "share": round(e.self_cpu_time_total / total, 4), "calls": e.count}
           for e in events[:top]]
    return {"forward_s": round(wall, 3), "batch_size": int(inputs["images"].shape[0]),
            "top_k": int(inputs["top_k"][0]), "execution": "sparse", "top_ops": ops}


def _head_params(model) -> dict:
    from prismad.model.prismad import count_parameters

    shared = count_parameters(model.router) + count_parameters(model.partition)
    per = count_parameters(model.experts[0])
    return {"head_shared": shared, "head_total": shared + 3 * per}


def run_fps(config: str | None = "tiny", checkpoint: str | None = None,
            backends=("torch", "onnx"), executions=EXECUTIONS, top_ks=(1, 2, 3),
            batch_sizes=(1, 8), iters: int = 30, warmup: int = 3, block: int = 5,
            threads: int | None = None, device: str = "cpu", precision: str = "fp32",
            parts=("model", "head"), profile: bool = True, frames: int = 8, scenes: int | None = None,
            workdir: str | Path = "runs/bench", note: str | None = None,
            max_seconds: float | None = None, log=print) -> dict:
    import torch

    from export.ort_planner import OrtPlanner
    from prismad.checkpoint import load_model
    from prismad.parameters import parameter_report
    from prismad.interface import empty_state
    from prismad.planner import TorchPlanner

    from prismad.devices import resolve_device
    from prismad.model.perception import set_deformable_impl

    device = str(resolve_device(device))  # auto: CUDA when available
    backends = tuple(parse_backends(",".join(backends)))
    if precision not in ("fp32", "fp16", "bf16"):
        raise ValueError("--precision must be fp32, fp16 or bf16")
    if precision != "fp32" and not device.startswith("cuda"):
        raise ValueError("--precision fp16/bf16 (autocast) needs --device cuda")
    if iters < 1 or warmup < 0 or block < 1 or frames < 1:
        raise ValueError("--iters and --block must be >= 1, --warmup >= 0, --frames >= 1")
    parts = tuple(parts)
    if not parts or any(p not in ("model", "head") for p in parts):
        raise ValueError("--parts must list model and/or head")
    full, head = "model" in parts, "head" in parts
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    threads = int(threads or available_cpus())
    torch.set_num_threads(threads)
    ckpt, cfg, source = resolve_checkpoint(config, checkpoint, workdir)
    log(f"config {cfg.name}, checkpoint {ckpt} ({source}), {threads} threads, device {device}")

    machine = machine_info(threads, device)
    peak = gemm_peak(threads, device)
    log(f"GEMM peak: {peak['gflops']} GFLOP/s fp32 ({peak['threads']} threads)")
    peak_before = peak["gflops"]
    params = parameter_report(cfg)
    model = load_model(ckpt, device)
    params.update(_head_params(model))
    sync = torch.cuda.synchronize if device.startswith("cuda") else None
    cast = _precision_dtype(precision)

    planners, exports, providers = {}, {}, {}
    ref_model = None
    for backend in (backends if full else ()):
        base, mods = backend_parts(backend)
        impl = "reference" if "reference" in mods else "fast"
        for execution in executions:
            if base == "torch":
                m = model
                if impl == "reference":
                    if ref_model is None:
                        import copy

                        ref_model = copy.deepcopy(model)
                        set_deformable_impl(ref_model, "reference")
                    m = ref_model
                # the reference row is the implementation as it was: reference aggregation,
                # BatchNorms unfolded
                p = TorchPlanner(m, execution=execution, device=device, compile="compile" in mods,
                                 fold_batchnorm=impl != "reference")
                planners[(backend, execution)] = AutocastPlanner(p, cast) if cast else p
                providers[backend] = p.execution_provider
            else:
                prec = "int8" if "int8" in mods else "fp16" if "fp16" in mods else "fp32"
                path, info = exported_model(ckpt, execution, workdir, log, deformable=impl, precision=prec)
                exports[f"model_{execution}" + "".join(f"_{v}" for v in sorted(mods - {"cuda", "tensorrt"}))] = info
                want = (["tensorrt", "cuda", "cpu"] if "tensorrt" in mods else
                        ["cuda", "cpu"] if "cuda" in mods or device.startswith("cuda") else ["cpu"])
                op = OrtPlanner(path, threads=threads, cache_dir=workdir / "ort_cache", providers=want)
                planners[(backend, execution)] = op
                providers[backend] = op.execution_provider
    head_runners = {}
    # the planning head has no deformable aggregation and no conv: its rows are the plain backends
    head_backends = [b for b in backends if b in BACKENDS]
    if head:
        from benchmarks.head import HEAD_GRAPH_VERSION, OrtHead, TorchHead, export_head
        from prismad.checkpoint import weights_hash

        digest = weights_hash(ckpt)[:12]
        for backend in head_backends:
            for execution in executions:
                if backend == "torch":
                    ac = (lambda: torch.autocast(torch.device(device).type, dtype=cast)) if cast else None
                    head_runners[(backend, execution)] = TorchHead(model, execution, device, ac)
                else:
                    path = workdir / f"head{HEAD_GRAPH_VERSION}_{digest}_{execution}.onnx"
                    if not path.is_file():
                        log(f"exporting the {execution} planning head to {path} ...")
                        exports[f"head_{execution}"] = export_head(model, execution, path)
                    else:  # an earlier run's export: checked again (parity, 0 rows)
                        from benchmarks.head import _check_head_graph

                        exports[f"head_{execution}"] = {"path": str(path), "reused": True,
                                                        **_check_head_graph(path, model, execution)}
                    head_runners[(backend, execution)] = OrtHead(path, threads)

    t0 = time.perf_counter()
    src = FrameSource(cfg, max(batch_sizes), frames=frames, scenes=scenes)
    log(f"rendered {src.lanes} lanes x {src.frames} frames in {time.perf_counter() - t0:.1f} s")

    flops, flop_parts, rows = {}, {}, []
    for batch in batch_sizes:
        # FLOPs on the first timed batch of each stream (fresh state, as the timed lanes start)
        # (the sparse count is always needed: it gives the active FLOPs; the dense path runs
        # every expert on every row whatever K is, so it is counted once)
        for execution in ("sparse",) + (("dense",) if "dense" in executions else ()):
            if not full:
                break
            for k in (top_ks if execution == "sparse" else (max(top_ks),)):
                inputs, _ = src.batch(0, batch, k)
                total, comps, _ = model_flops(model, inputs, empty_state(cfg, batch), execution)
                for kk in (top_ks if execution == "dense" else (k,)):
                    flops[("model", execution, kk, batch)] = total / batch
                flop_parts[f"{execution}/top{k}/b{batch}"] = {c: v / batch for c, v in comps.items()}
        if full:
            streams = {(b, e, k, batch): Stream(planners[(b, e)], src, batch, k)
                       for b in backends for e in executions for k in top_ks}
            _interleave(streams, iters, warmup, block, sync, log, f"model b{batch}", max_seconds)
            for key, s in streams.items():
                rows.append(_row(key, s, cfg, params, flops, peak["gflops"], block, "model"))

        if head:
            from benchmarks.head import HEAD_INPUTS, PlanningHead, capture_perception

            cache, state = [], None
            for step in range(src.frames):
                inputs, fresh = src.batch(step, batch, 3)
                if fresh or state is None:
                    state = empty_state(cfg, batch)
                hin, state = capture_perception(model, inputs, state)
                cache.append(hin)
            for execution in ("sparse",) + (("dense",) if "dense" in executions else ()):
                for k in top_ks:
                    hin = dict(cache[0], top_k=np.full(batch, k, np.int64))
                    module = PlanningHead(model, execution)
                    total, _ = count_flops(lambda: module(
                        *[torch.from_numpy(hin[n]).to(device) for n in HEAD_INPUTS]))
                    flops[("head", execution, k, batch)] = total / batch
            hstreams = {(b, e, k, batch): _HeadStream(head_runners[(b, e)], cache, k)
                        for b in head_backends for e in executions for k in top_ks}
            _interleave(hstreams, iters, warmup, block, sync, log, f"head b{batch}", max_seconds)
            for key, s in hstreams.items():
                rows.append(_row(key, s, cfg, params, flops, peak["gflops"], block, "head"))

    prof = None
    if profile and full:
        inputs, _ = src.batch(0, 1, 3)
        # what the torch row ran (TorchPlanner's copy, BatchNorms folded), else the model
        ran = getattr(planners.get(("torch", executions[0])), "model", None)
        prof = profile_top_ops(ran if ran is not None else model, inputs, empty_state(cfg, 1), top=8)
        log("top operators (self time, one batch-1 top-3 forward): " + ", ".join(
            f"{o['op']} {o['share']:.0%}" for o in prof["top_ops"]))
        if ref_model is not None:  # before / after: the reference deformable aggregation too
            prof["reference"] = profile_top_ops(ref_model, inputs, empty_state(cfg, 1), top=8)
            log("reference deformable aggregation: " + ", ".join(
                f"{o['op']} {o['share']:.0%}" for o in prof["reference"]["top_ops"]))

    # the peak again at the end: the best of both is the machine's peak, the pair shows drift
    peak_after = gemm_peak(threads, device)["gflops"]
    peak["gflops_start"], peak["gflops_end"] = peak_before, peak_after
    if peak_after > peak_before:
        peak["gflops"] = peak_after
        for r in rows:
            derive_row(r, peak_after)
    eff = sparse_efficiency(rows)
    speedup = variant_speedup(rows)
    report = {
        "benchmark": "fps",
        "config": cfg.name,
        "checkpoint": {"path": str(ckpt), "source": source},
        "machine": machine,
        "gemm_peak": peak,
        "settings": {"backends": list(backends), "executions": list(executions),
                     "top_k": list(top_ks), "batch_sizes": list(batch_sizes), "iters": iters,
                     "warmup": warmup, "block": block, "threads": threads, "device": device,
                     "providers": providers,
                     "precision": precision, "frames_per_lane": src.frames,
                     "lanes": src.lanes, "parts": list(parts)},
        "note": note,
        "params": {k: params[k] for k in ("total", "shared", "per_expert", "head_shared",
                                          "head_total")},
        "flops_by_component_per_frame": flop_parts,
        "flop_counter": "torch.utils.flop_counter.FlopCounterMode (matmul, convolution, "
                        "attention; element-wise, grid_sample and gathers not counted)",
        "exports": exports,
        "rows": rows,
        "sparse_efficiency": eff,
        "variant_speedup": speedup,
        "profile": prof,
    }
    report["machine"]["load_after"] = machine_info(threads, device)["load"]
    return report


# -- reporting ----------------------------------------------------------------------------------
def _m(n) -> str:
    return f"{n / 1e6:.2f}M"


def fps_markdown(report: dict) -> str:
    m, peak = report["machine"], report["gemm_peak"]
    load = m.get("load", {})
    lines = [
        f"# PrismAD FPS: config `{report['config']}`",
        "",
        f"- Date (UTC): {m['date_utc']}",
        f"- Machine: {m['cpu']} ({m['available_cpus']} CPUs available, {m['threads']} threads"
        f"{', GPU ' + m['gpu'] if m.get('gpu') else ''}); torch {m['torch']}, onnxruntime "
        f"{m.get('onnxruntime')}; device {m['device']}, precision {report['settings']['precision']}",
        f"- Measured GEMM peak: {peak['gflops']} GFLOP/s fp32 (`torch.mm` {peak['best_size']}^2, "
        f"{peak['threads']} threads; {peak.get('gflops_start')} at the start, "
        f"{peak.get('gflops_end')} at the end of the run)",
        f"- Checkpoint: `{report['checkpoint']['path']}` ({report['checkpoint']['source']})",
        f"- Load: 1-min load average {load.get('loadavg_1m')} at start, training job running: "
        f"{load.get('training_job_running')}, other jobs: "
        f"{', '.join(load.get('other_prismad_jobs') or []) or 'none'}; nice {load.get('nice')}; "
        f"load average at the end {m.get('load_after', {}).get('loadavg_1m')}",
        f"- {report['settings']['iters']} timed calls per row after {report['settings']['warmup']} "
        f"warm-up calls, interleaved in blocks of {report['settings']['block']}; "
        f"{report['settings']['lanes']} sequence lanes x {report['settings']['frames_per_lane']} "
        "rendered frames, state threaded",
    ]
    if report.get("note"):
        lines.append(f"- Note: {report['note']}")
    lines += ["", "FPS: batch size / median call time (`fps_mean` in the JSON: calls / total "
              "time, which a shared machine's spikes pull down). Latencies are per call (batch).",
              "", "FLOPs: " + report["flop_counter"] + ". `GFLOPs/frame` is what the row's "
              "execution path computes (dense: all three experts); `active` counts the experts "
              "that were executed on the sparse path.", ""]
    rows = report["rows"]
    lines += _paper_form(report)
    for part, title in (("model", "Full model (six cameras in, plan out)"),
                        ("head", "Planning head alone (perception outputs cached)")):
        part_rows = [r for r in rows if r["part"] == part]
        if not part_rows:
            continue
        lines += [f"## {title}", ""]
        for backend in dict.fromkeys(r["backend"] for r in part_rows):
            for batch in dict.fromkeys(r["batch_size"] for r in part_rows):
                sel = [r for r in part_rows if r["backend"] == backend and r["batch_size"] == batch]
                if not sel:
                    continue
                lines += [f"### {backend}, batch {batch}", "",
                          "| Top-K | Params (active) | Experts executed / frame | Execution | FPS "
                          "| p50 ms / batch | p90 ms / batch | GFLOPs / frame (active) | GFLOP/s "
                          "| of peak |",
                          "|---|---|---|---|---|---|---|---|---|---|"]
                for r in sorted(sel, key=lambda r: (r["top_k"], r["execution"] != "sparse")):
                    eff = r["efficiency_vs_peak"]
                    lines.append(
                        f"| {r['top_k']} | {_m(r['active_params'])} of {_m(r['total_params'])} "
                        f"| {r['experts_executed_per_frame']:.2f} | {r['execution']} "
                        f"| {r['fps']:.2f} | {r['latency_ms_p50']:.2f} | {r['latency_ms_p90']:.2f} "
                        f"| {r['gflops_per_frame']:.3f} ({r['active_gflops_per_frame']:.3f}) "
                        f"| {r['achieved_gflops']:.1f} | {eff * 100:.1f}% |")
                lines.append("")
    if report["sparse_efficiency"]:
        lines += ["## Sparse-execution efficiency", "",
                  "`((t3 - t1) / t3) / ((F3 - F1) / F3)`: the share of the ideal saving of "
                  "top-1 over top-3 that is realised (t: median ms per frame, F: counted "
                  "FLOPs per frame on the sparse path). 1.0: every skipped FLOP saved its time; "
                  "0: nothing saved. Interval: 5th-95th percentile over bootstrap resamples of "
                  "the timed calls.", "",
                  "| Part | Backend | Execution | Batch | ms/frame top-1 | ms/frame top-3 | time "
                  "saved | FLOPs saved | efficiency | 90% interval |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for e in sorted(report["sparse_efficiency"],
                        key=lambda e: (e["part"] != "model", e["backend"], e["execution"] != "sparse",
                                       e["batch_size"])):
            rng = e.get("efficiency_90ci")
            lines.append(
                f"| {e['part']} | {e['backend']} | {e['execution']} | {e['batch_size']} "
                f"| {e['ms_per_frame_top1']:.3f} | {e['ms_per_frame_top3']:.3f} "
                f"| {e['time_saving'] * 100:.1f}% | {e['flop_saving'] * 100:.1f}% "
                f"| {e['efficiency'] if e['efficiency'] is not None else 'n/a'} "
                f"| {f'{rng[0]} .. {rng[1]}' if rng else ''} |")
        lines.append("")
    if report.get("variant_speedup"):
        lines += ["## Variants against their base row (FPS ratio within this run)", "",
                  "`torch` over `torch:reference` is the fast deformable aggregation over the "
                  "reference one (grid_sample + einsum); `onnx:int8` over `onnx` the int8 export "
                  "over fp32; and so on.", "",
                  "| Part | Row | over | Execution | Top-K | Batch | FPS | FPS (base) | speed-up |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for s in sorted(report["variant_speedup"], key=lambda s: (s["part"] != "model", s["row"], s["over"],
                                                                  s["execution"] != "sparse", s["batch_size"],
                                                                  s["top_k"])):
            lines.append(f"| {s['part']} | `{s['row']}` | `{s['over']}` | {s['execution']} | {s['top_k']} "
                         f"| {s['batch_size']} | {s['fps']:.3f} | {s['fps_over']:.3f} | **{s['speedup']:.2f}x** |")
        lines.append("")
    prof = report.get("profile")
    if prof:
        for title, p in (("", prof), (", reference deformable aggregation", prof.get("reference"))):
            if not p:
                continue
            lines += [f"## Where the time goes (torch.profiler, one batch-1 top-3 sparse forward{title}, "
                      f"{p['forward_s']} s)", "", "| Operator | self CPU ms | share of op time | calls |",
                      "|---|---|---|---|"]
            for o in p["top_ops"]:
                lines.append(f"| `{o['op']}` | {o['self_cpu_ms']} | {o['share'] * 100:.1f}% | {o['calls']} |")
            lines.append("")
    return "\n".join(lines)


# The paper's efficiency table (A100): total parameters and FPS at top-1/2/3.
PAPER_TABLE = {1: (89.0, 6.4), 2: (101.0, 6.0), 3: (112.0, 5.5)}


def _paper_form(report: dict) -> list[str]:
    """Top-K | Params | FPS, batch 1, sparse execution, per backend (the paper's form)."""
    sel = [r for r in report["rows"] if r["part"] == "model" and r["execution"] == "sparse"
           and r["batch_size"] == 1]
    if not sel:
        return []
    backends = list(dict.fromkeys(r["backend"] for r in sel))
    head = "| Top-K | Params (active) | Experts executed / frame | " + " | ".join(
        f"FPS {b}" for b in backends) + " | paper: Params | paper: FPS (A100) |"
    lines = ["## In the paper's form (full model, batch 1, sparse execution)", "", head,
             "|" + "---|" * (5 + len(backends))]
    for k in sorted({r["top_k"] for r in sel}):
        by_b = {r["backend"]: r for r in sel if r["top_k"] == k}
        any_r = next(iter(by_b.values()))
        paper = PAPER_TABLE.get(k, (None, None))
        lines.append(f"| {k} | {_m(any_r['active_params'])} | {any_r['experts_executed_per_frame']:.2f} | "
                     + " | ".join(f"{by_b[b]['fps']:.2f}" if b in by_b else "" for b in backends)
                     + f" | {paper[0]}M | {paper[1]} |")
    lines += ["", "Active parameters count the shared parts plus the experts executed per frame "
              "(at top-2 the motion and planning heads may pick different second experts, so a "
              "frame can execute all three).", ""]
    return lines


def fps_plot(report: dict, path: str | Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = report["rows"]
    parts = [p for p in ("model", "head") if any(r["part"] == p for r in rows)]
    batches = list(dict.fromkeys(r["batch_size"] for r in rows))
    fig, axes = plt.subplots(len(parts), len(batches), figsize=(4.2 * len(batches), 3.4 * len(parts)),
                             squeeze=False)
    styles = {("torch", "sparse"): ("C0", "-o"), ("torch", "dense"): ("C0", "--s"),
              ("onnx", "sparse"): ("C1", "-o"), ("onnx", "dense"): ("C1", "--s")}
    for i, part in enumerate(parts):
        for j, batch in enumerate(batches):
            ax = axes[i][j]
            for (backend, execution), (color, style) in styles.items():
                sel = sorted((r for r in rows if (r["part"], r["backend"], r["execution"],
                                                  r["batch_size"]) == (part, backend, execution, batch)),
                             key=lambda r: r["top_k"])
                if sel:
                    ax.plot([r["top_k"] for r in sel], [r["fps"] for r in sel], style, color=color,
                            label=f"{backend} {execution}")
            ax.set_title(f"{'full model' if part == 'model' else 'planning head'}, batch {batch}",
                         fontsize=10)
            ax.set_xlabel("top-K")
            ax.set_ylabel("frames / s")
            ax.set_xticks([1, 2, 3])
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
    m = report["machine"]
    threads = f"{m['threads']} thread" + ("s" if m["threads"] != 1 else "")
    fig.suptitle(f"PrismAD {report['config']}: FPS vs top-K ({m['cpu']}, {threads}, "
                 f"{m['date_utc'][:10]})", fontsize=10)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
