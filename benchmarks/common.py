"""Shared pieces of the benchmarks: the machine, the GEMM peak, statistics, realistic inputs,
checkpoints and planners of either backend.

Everything here measures or describes; nothing changes the model. Timings are wall-clock
(``time.perf_counter``) around the planner interface call (numpy in, numpy out), so they
include the (small) conversion costs a server pays too.
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
import subprocess
import time
from pathlib import Path

import numpy as np

from prismad.config import ModelConfig, get_config
from prismad.devices import available_cpus


# -- the machine ------------------------------------------------------------------------------
def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_flags() -> list[str]:
    """The vector ISA extensions that matter for fp32 GEMM (avx2, avx512f, amx...)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                have = set(line.split(":", 1)[1].split())
                return [f for f in ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")
                        if f in have]
    except OSError:
        pass
    return []


def _stopped(pid: str) -> bool:
    """Whether process ``pid`` is stopped (state T: paused with SIGSTOP, using no CPU)."""
    try:
        with open(f"/proc/{int(pid)}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("T", "t")
    except (OSError, ValueError, IndexError):
        return False


def other_load() -> dict:
    """What else runs on the machine: load average and whether a training job is alive."""
    out = {}
    try:
        out["loadavg_1m"] = round(os.getloadavg()[0], 2)
    except OSError:
        pass
    try:
        r = subprocess.run(["pgrep", "-f", "prismad train"], capture_output=True, text=True,
                           timeout=5)
        pids = [p for p in r.stdout.split() if p.strip() and int(p) != os.getpid()]
        paused = [p for p in pids if _stopped(p)]  # SIGSTOPped for the benchmark: not load
        out["training_job_running"] = len(pids) > len(paused)
        if paused:
            out["training_jobs_paused"] = len(paused)
        r = subprocess.run(["pgrep", "-af", "prismad "], capture_output=True, text=True, timeout=5)
        others = []
        for line in r.stdout.splitlines():
            pid, _, cmd = line.partition(" ")
            words = cmd.split()
            if int(pid) == os.getpid() or "prismad" not in cmd or "pgrep" in cmd or _stopped(pid):
                continue
            for i, w in enumerate(words):  # "prismad <subcommand>" only, no paths or arguments
                if w.endswith("prismad") and i + 1 < len(words) and words[i + 1] != "bench":
                    others.append("prismad " + words[i + 1])
                    break
        out["other_prismad_jobs"] = sorted(others)
    except (OSError, subprocess.SubprocessError, ValueError):
        pass
    out["nice"] = os.nice(0)
    return out


def machine_info(threads: int, device: str = "cpu") -> dict:
    import torch

    info = {
        "date_utc": _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
        "cpu": cpu_model(),
        "cpu_flags": cpu_flags(),
        "cores": os.cpu_count(),
        "available_cpus": available_cpus(),
        "threads": threads,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "device": device,
    }
    for mod in ("onnxruntime", "cv2", "PIL"):
        try:
            info[mod] = __import__(mod).__version__
        except ImportError:
            info[mod] = None
    if device.startswith("cuda") and torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(torch.device(device))
        info["cuda"] = torch.version.cuda
    info["load"] = other_load()
    return info


# -- peak fp32 GEMM ---------------------------------------------------------------------------
def gemm_peak(threads: int | None = None, device: str = "cpu", dtype: str = "float32",
              sizes=(1024, 2048), min_seconds: float = 0.5) -> dict:
    """The best GFLOP/s of square ``torch.mm`` over a few sizes (the machine's practical peak).

    Each size runs repeatedly for at least ``min_seconds``; the best single call counts
    (2 n^3 FLOPs). On CUDA, TF32 is off for the fp32 figure.
    """
    import torch

    if threads:
        torch.set_num_threads(threads)
    dt = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}[dtype]
    dev = torch.device(device)
    cuda = dev.type == "cuda"
    if cuda:
        torch.backends.cuda.matmul.allow_tf32 = False
    best = {}
    for n in sizes:
        a = torch.randn(n, n, device=dev).to(dt)
        b = torch.randn(n, n, device=dev).to(dt)
        c = torch.empty(n, n, device=dev, dtype=dt)
        torch.mm(a, b, out=c)  # warm-up (packing buffers, clocks)
        if cuda:
            torch.cuda.synchronize()
        fastest, spent, calls = float("inf"), 0.0, 0
        while spent < min_seconds or calls < 3:
            t0 = time.perf_counter()
            torch.mm(a, b, out=c)
            if cuda:
                torch.cuda.synchronize()
            dt_s = time.perf_counter() - t0
            fastest = min(fastest, dt_s)
            spent += dt_s
            calls += 1
        best[n] = 2.0 * n ** 3 / fastest / 1e9
    size, gflops = max(best.items(), key=lambda kv: kv[1])
    return {"gflops": round(gflops, 1), "dtype": dtype, "device": device,
            "threads": threads or torch.get_num_threads(), "best_size": size,
            "by_size": {str(k): round(v, 1) for k, v in best.items()}, "op": "torch.mm"}


# -- statistics -------------------------------------------------------------------------------
def percentile(values, q: float) -> float:
    """Linear-interpolated percentile (numpy's default) of a non-empty sequence."""
    return float(np.percentile(np.asarray(values, np.float64), q))


def latency_summary(seconds: list[float], prefix: str = "latency_ms",
                    qs=(50, 90)) -> dict:
    ms = [s * 1e3 for s in seconds]
    out = {f"{prefix}_p{q}": round(percentile(ms, q), 3) for q in qs}
    out[f"{prefix}_mean"] = round(float(np.mean(ms)), 3)
    return out


def parse_int_list(text: str, name: str, lo: int = 1, hi: int | None = None) -> list[int]:
    try:
        values = [int(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{name}: expected comma-separated integers, got {text!r}") from None
    if not values:
        raise ValueError(f"{name}: expected at least one value")
    for v in values:
        if v < lo or (hi is not None and v > hi):
            rng = f"{lo}..{hi}" if hi is not None else f">= {lo}"
            raise ValueError(f"{name}: {v} is out of range ({rng})")
    return list(dict.fromkeys(values))


def parse_choice_list(text: str, name: str, choices) -> list[str]:
    values = [v.strip() for v in str(text).split(",") if v.strip()]
    bad = [v for v in values if v not in choices]
    if bad or not values:
        raise ValueError(f"{name}: {bad[0] if bad else text!r} is not one of {', '.join(choices)}")
    return list(dict.fromkeys(values))


# -- checkpoints --------------------------------------------------------------------------------
def resolve_checkpoint(config: str | None, checkpoint: str | None, workdir: Path):
    """``(checkpoint dir, ModelConfig, source)``; without a checkpoint a seeded random
    initialisation of ``config`` is saved under ``workdir`` (timing does not depend on the
    weights except through top-2 routing)."""
    import torch

    from prismad.checkpoint import checkpoint_stage, read_config, save_checkpoint, weights_path
    from prismad.model.prismad import PrismAD

    if checkpoint:
        if not weights_path(checkpoint).is_file():
            raise FileNotFoundError(2, "no checkpoint", str(weights_path(checkpoint)))
        cfg = read_config(checkpoint)
        if config and config != cfg.name and get_config(config).to_dict() != cfg.to_dict():
            raise ValueError(f"--checkpoint holds config {cfg.name!r}, not {config!r}")
        return Path(checkpoint), cfg, "checkpoint"
    cfg = get_config(config or "tiny")
    out = workdir / f"random_{cfg.name}"
    # (re-saved when an older save recorded no training stage: load_model refuses those)
    if (not weights_path(out).is_file() or read_config(out).to_dict() != cfg.to_dict()
            or checkpoint_stage(out) is None):
        torch.manual_seed(0)
        save_checkpoint(PrismAD(cfg).eval(), out)
    return out, cfg, "random-init (seed 0)"


# -- realistic inputs ---------------------------------------------------------------------------
class FrameSource:
    """Rendered frames of the synthetic world at the model's input size, per sequence lane.

    Lane ``i`` plays scene ``i % scenes`` from frame ``(i // scenes) * frames``; every lane holds
    ``frames`` consecutive frames that the benchmarks cycle through with the temporal state
    threaded (a fresh state when a lane wraps around).
    """

    def __init__(self, cfg: ModelConfig, lanes: int, frames: int = 8, scenes: int | None = None,
                 split: str = "val"):
        from prismad.data.dataset import WorldDataset

        self.cfg, self.lanes, self.frames = cfg, int(lanes), int(frames)
        scenes = max(1, min(int(scenes or lanes), lanes))
        ds = WorldDataset(split, scenes, cfg.image_height, cfg.image_width, keep_scenes=1)
        keys = ("images", "ego2img", "command", "ego_status", "ego2world", "dt")
        self.data = []  # [lane][frame] -> dict of per-frame arrays
        per_scene = ds.frames_per_scene
        for lane in range(self.lanes):
            scene, offset = lane % scenes, (lane // scenes) * self.frames
            rows = []
            for f in range(self.frames):
                item = ds.numpy_item(ds.index(scene, (offset + f) % per_scene))
                rows.append({k: np.asarray(item[k]) for k in keys})
            self.data.append(rows)

    def batch(self, step: int, batch: int, top_k: int) -> tuple[dict, bool]:
        """Inputs of ``batch`` lanes at ``step`` and whether this step starts the sequences."""
        f = step % self.frames
        rows = [self.data[lane][f] for lane in range(batch)]
        inputs = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
        inputs["dt"] = inputs["dt"].astype(np.float32)
        inputs["top_k"] = np.full(batch, top_k, np.int64)
        inputs["expert_mask"] = np.ones((batch, 3), np.bool_)
        return inputs, f == 0


class Stream:
    """One planner fed one lane set at one top-K, the state threaded across calls."""

    def __init__(self, planner, source: FrameSource, batch: int, top_k: int):
        self.planner, self.source, self.batch, self.top_k = planner, source, batch, top_k
        self.step_no = 0
        self.state = None
        self.times: list[float] = []
        self.executed: list[int] = []  # sum of expert rows per call
        self.active: list[int] = []  # experts active (weights > 0) per call, summed over rows

    def step(self, record: bool = True, sync=None) -> float:
        inputs, fresh = self.source.batch(self.step_no, self.batch, self.top_k)
        if fresh or self.state is None:
            self.state = self.planner.initial_state(self.batch)

        def call():
            out, self.state = self.planner.plan(inputs, self.state)
            return out

        return timed_step(self, call, self.planner, record, sync)


def timed_step(stream, call, runner, record: bool, sync) -> float:
    """One timed call of a benchmark stream (``call()`` -> outputs, then ``sync()``), recorded
    in ``stream.times`` / ``executed`` (``runner.expert_rows`` summed) / ``active`` when
    ``record``; returns its seconds."""
    t0 = time.perf_counter()
    out = call()
    if sync is not None:
        sync()
    dt = time.perf_counter() - t0
    stream.step_no += 1
    if record:
        stream.times.append(dt)
        stream.executed.append(int(sum(runner.expert_rows)))
        stream.active.append(int(np.asarray(out["expert_active"]).sum()))
    return dt


# -- servers ------------------------------------------------------------------------------------
def wait_until_ready(proc, url: str, limit: float, exited) -> bool:
    """Poll ``url``/readyz until it answers 200 (True) or ``limit`` seconds pass (False); when
    the server process ``proc`` exits first, ``RuntimeError(exited())``."""
    import httpx

    t0 = time.monotonic()
    while time.monotonic() - t0 < limit:
        if proc.poll() is not None:
            raise RuntimeError(exited())
        try:
            if httpx.get(url + "/readyz", timeout=2, trust_env=False).status_code == 200:
                return True
        except Exception:  # noqa: BLE001 - not listening yet
            pass
        time.sleep(0.3)
    return False


# -- planners -----------------------------------------------------------------------------------
def ort_session_options(threads: int):
    """The session options :class:`export.ort_planner.OrtPlanner` uses (for side graphs),
    fully optimised as an uncached planner's."""
    import onnxruntime as ort

    from export.ort_planner import session_options

    so = session_options(threads)
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    return so


def exported_model(checkpoint: Path, execution: str, workdir: Path, log=print, deformable: str = "fast",
                   precision: str = "fp32") -> tuple[Path, dict]:
    """The ONNX export of ``checkpoint`` (reused when an earlier run exported the same weights
    in the current form: ``prismad.expert_gates`` says how many experts sit in an If, 2 in a
    sparse export since the interaction expert runs in the main graph, 3 before that; and the
    same deformable aggregation, in its current ONNX form, and precision)."""
    from export.onnx_export import DEFORMABLE_FORMS, GATED_EXPERTS, export_checkpoint
    from export.ort_planner import OrtPlanner
    from prismad.checkpoint import weights_hash

    digest = weights_hash(checkpoint)
    suffix = ("_ref" if deformable == "reference" else "") + ("" if precision == "fp32" else f"_{precision}")
    path = workdir / f"model_{digest[:12]}_{execution}{suffix}.onnx"
    gates = str(len(GATED_EXPERTS)) if execution == "sparse" else "0"
    try:
        meta = OrtPlanner(path, weights_sha256=digest, execution=execution, cache=False).metadata
        # (exports made before the key existed traced the reference aggregation)
        if (meta.get("expert_gates") == gates and meta.get("deformable", "reference") == deformable
                # (exports made before the key existed wrote the reference in today's form,
                # the fast aggregation in an older one)
                and meta.get("deformable_form", DEFORMABLE_FORMS["reference"]) == DEFORMABLE_FORMS[deformable]
                and meta.get("precision", "fp32") == precision):
            return path, {"path": str(path), "export_s": None, "reused": True}
    except (OSError, ValueError):
        pass
    t0 = time.perf_counter()
    if precision != "fp32":  # from the fp32 export (made first if need be): no second trace
        from export.onnx_export import convert_precision

        base, _ = exported_model(checkpoint, execution, workdir, log, deformable=deformable)
        log(f"converting {base} to {precision} ({path}) ...")
        info = convert_precision(base, path, precision)
        return path, {"path": str(path), "export_s": round(time.perf_counter() - t0, 1),
                      "exporter": info["exporter"], "reused": False, "converted_from": str(base)}
    log(f"exporting {execution} ONNX model ({precision}, {deformable} deformable aggregation) to {path} ...")
    info = export_checkpoint(checkpoint, path, execution=execution, deformable=deformable, precision=precision)
    return path, {"path": str(path), "export_s": round(time.perf_counter() - t0, 1),
                  "exporter": info["exporter"], "reused": False}
