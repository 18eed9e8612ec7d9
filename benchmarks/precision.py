"""``prismad bench precision``: the ONNX export at fp32, fp16 and int8 side by side.

For each precision (``prismad export --precision``): the frames per second of the full model
through :class:`export.ort_planner.OrtPlanner` (one ``prismad bench fps`` run with a row per
precision: interleaved calls, ratios within one run), and the change of the open-loop L2 and
collision rate and of the detection and map mAP on synthetic val frames against fp32. The
accuracy runs each ONNX file over the same val scenes in sequence order with its own temporal
state (as serving does); detection mAP is computed from the graph's outputs (the top-A agents
it returns, ``agent_boxes`` / ``agent_scores`` / ``agent_labels``), map mAP from its polylines.
The If gates of the experts and ``expert_rows`` are checked in every variant (top-1 frames
must skip geometry and intent inside the graph).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

PRECISIONS = ("fp32", "fp16", "int8")


LANES = 8  # scenes advanced side by side (the dataset keeps that many scenes simulated)


def _run_split(planner, dataset, lanes: int = LANES, top_k: int = 3, log=print) -> dict:
    """Every frame of ``dataset`` through ``planner`` on sequence lanes, the state carried."""
    from prismad.sequences import lane_schedule

    schedule = lane_schedule(dataset.scene_frames, lanes, seed=0, epoch=0, shuffle=False)
    state = planner.initial_state(lanes)
    keys = ("images", "ego2img", "command", "ego_status", "ego2world", "dt")
    plans, index, inst, skipped = [], [], [], 0
    for slots in schedule:
        items = [dataset.numpy_item(s.index) for s in slots]
        inputs = {k: np.stack([np.asarray(it[k]) for it in items]) for k in keys}
        inputs["dt"] = inputs["dt"].astype(np.float32)
        inputs["command"] = inputs["command"].astype(np.int64)
        b = len(slots)
        inputs["top_k"] = np.full(b, top_k, np.int64)
        inputs["expert_mask"] = np.ones((b, 3), np.bool_)
        lane = np.array([s.lane for s in slots])
        st = {k: v[lane] for k, v in state.items()}
        st["valid"] = st["valid"] & ~np.array([s.first for s in slots])
        out, new = planner.plan(inputs, st)
        for k, v in new.items():
            state[k][lane] = v
        plans.append(out["plan"])
        index.extend(s.index for s in slots)
        # the served outputs carry each instance's best class and score only, so mAP here is
        # of best-class decoding (prismad eval decodes one prediction per query and class)
        for i in range(b):
            inst.append({"det_xy": out["agent_boxes"][i, :, :2], "det_label": out["agent_labels"][i],
                         "det_score": out["agent_scores"][i], "map_pts": out["map_polylines"][i],
                         "map_label": out["map_labels"][i], "map_score": out["map_scores"][i]})
    plans = np.concatenate(plans)
    order = np.argsort(index, kind="stable")
    return {"plan": plans[order], "index": np.asarray(index)[order], "instances": [inst[i] for i in order]}


def _gates(planner, cfg) -> dict:
    """The experts' If gates at work: a top-1 batch sends 0 rows to geometry and intent."""
    from export.onnx_export import numpy_example

    inputs, state = numpy_example(cfg, 2)
    inputs["top_k"][:] = 1
    planner.plan(inputs, state)
    top1 = planner.expert_rows
    inputs["top_k"][:] = 3
    planner.plan(inputs, state)
    return {"expert_rows_top1": top1, "expert_rows_top3": planner.expert_rows,
            "if_gates": int(planner.metadata.get("expert_gates", 0))}


def run_precision(checkpoint: str, precisions=PRECISIONS, split: str = "val", num_scenes: int = 10,
                  threads: int = 1, iters: int = 20, warmup: int = 2, speed_config: str | None = None,
                  workdir: str | Path = "runs/bench", calibration_frames: int = 8, note: str | None = None,
                  log=print) -> dict:
    """Speed of each precision (``speed_config``: a config to time instead of the checkpoint's,
    e.g. ``paper`` with random weights) and its accuracy on ``num_scenes`` scenes of ``split``."""
    from benchmarks.common import exported_model, machine_info
    from benchmarks.fps import run_fps
    from export.ort_planner import OrtPlanner
    from prismad.checkpoint import read_config
    from prismad.data.dataset import WorldDataset
    from prismad.eval.evaluate import ground_truth, perception_quality, score

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    cfg = read_config(checkpoint)
    precisions = tuple(precisions)
    if "fp32" not in precisions:
        precisions = ("fp32",) + precisions
    machine = machine_info(threads)
    exports, acc, gates = {}, {}, {}
    # every lane's scene stays simulated while its frames are read (with fewer kept, scenes
    # were simulated again for every step of the lanes: minutes per precision)
    data = WorldDataset(split, num_scenes, cfg.image_height, cfg.image_width, keep_scenes=LANES)
    gt = ground_truth(data, np.arange(len(data)))
    for p in precisions:
        t0 = time.perf_counter()
        path, info = exported_model(Path(checkpoint), "sparse", workdir, log, precision=p)
        info["seconds"] = round(time.perf_counter() - t0, 1)
        exports[p] = info
        planner = OrtPlanner(path, threads=threads, cache_dir=workdir / "ort_cache")
        gates[p] = _gates(planner, cfg)
        log(f"{p}: running {len(data)} {split} frames ...")
        rec = _run_split(planner, data, log=log)
        s = score(rec["plan"], gt)
        q = perception_quality(rec["instances"], data, rec["index"], cfg.detection.range_xy)
        acc[p] = {"l2_avg": s["l2_avg"], "collision_avg": s["collision_avg"],
                  "det_map": q["detection"]["map"], "map_map": q["map"]["map"],
                  "plan": rec["plan"]}
    ref = acc["fp32"]
    for p in precisions:
        a = acc[p]
        a["plan_max_abs_diff_vs_fp32"] = float(np.abs(a["plan"] - ref["plan"]).max())
        a["l2_change_pct"] = (100.0 * (a["l2_avg"] - ref["l2_avg"]) / ref["l2_avg"]) if ref["l2_avg"] else None
        a["collision_change"] = a["collision_avg"] - ref["collision_avg"]
        a["det_map_change"] = a["det_map"] - ref["det_map"]
        a["map_map_change"] = a["map_map"] - ref["map_map"]
    for p in precisions:
        acc[p].pop("plan")
    # speed: one bench fps run, a row per precision (interleaved)
    speed = {}
    for label, cfg_name, ckpt in ((cfg.name, None, checkpoint),) + (
            ((speed_config, speed_config, None),) if speed_config else ()):
        report = run_fps(config=cfg_name, checkpoint=ckpt, device="cpu",
                         backends=tuple("onnx" if p == "fp32" else f"onnx:{p}" for p in precisions),
                         executions=("sparse",), top_ks=(3,), batch_sizes=(1,), iters=iters,
                         warmup=warmup, block=2 if iters < 10 else 5, threads=threads, parts=("model",),
                         profile=False, frames=4, scenes=1, workdir=workdir, log=log)
        rows = {r["backend"]: r for r in report["rows"]}
        base = rows["onnx"]["fps"]
        speed[label] = {p: {"fps": rows["onnx" if p == "fp32" else f"onnx:{p}"]["fps"],
                            "ms_p50": rows["onnx" if p == "fp32" else f"onnx:{p}"]["latency_ms_p50"],
                            "speedup": round(rows["onnx" if p == "fp32" else f"onnx:{p}"]["fps"] / base, 3)}
                        for p in precisions}
        speed[label]["gemm_peak_gflops"] = report["gemm_peak"]["gflops"]
    return {"benchmark": "precision", "checkpoint": str(checkpoint), "config": cfg.name,
            "split": split, "num_scenes": num_scenes, "frames": len(data), "machine": machine,
            "threads": threads, "precisions": list(precisions), "exports": exports, "gates": gates,
            "accuracy": acc, "speed": speed, "note": note}


def precision_markdown(report: dict) -> str:
    m = report["machine"]
    load = m.get("load", {})
    lines = [f"# PrismAD ONNX precision variants (`{report['config']}`)", "",
             f"- Date (UTC): {m['date_utc']}; {m['cpu']}, {report['threads']} thread(s); onnxruntime "
             f"{m.get('onnxruntime')}; load average {load.get('loadavg_1m')}, training job running: "
             f"{load.get('training_job_running')}",
             f"- Checkpoint `{report['checkpoint']}`; accuracy on {report['frames']} frames "
             f"({report['num_scenes']} scenes) of the synthetic `{report['split']}` split, top-3, sparse",
             "- Detection mAP from the graph's top-A agent outputs (centre distance), map mAP from "
             "its polylines (Chamfer); changes against fp32 in absolute points (collision, mAP) or % (L2)"]
    if report.get("note"):
        lines.append(f"- Note: {report['note']}")
    speed_cols = list(report["speed"])
    lines += ["", "| Precision | " + " | ".join(f"FPS {c} (x fp32)" for c in speed_cols)
              + " | L2 avg (m) | L2 change | Col avg (%) | Col change | det mAP (change) | map mAP (change) "
              "| max plan diff vs fp32 (m) | If gates | expert rows top-1 |",
              "|" + "---|" * (10 + len(speed_cols))]
    for p in report["precisions"]:
        a, g = report["accuracy"][p], report["gates"][p]
        sp = " | ".join(f"{report['speed'][c][p]['fps']:.2f} ({report['speed'][c][p]['speedup']:.2f}x)"
                        for c in speed_cols)
        l2c = "-" if p == "fp32" else f"{a['l2_change_pct']:+.1f}%"
        lines.append(f"| {p} | {sp} | {a['l2_avg']:.3f} | {l2c} | {a['collision_avg']:.2f} "
                     f"| {a['collision_change']:+.2f} | {a['det_map']:.3f} ({a['det_map_change']:+.3f}) "
                     f"| {a['map_map']:.3f} ({a['map_map_change']:+.3f}) | {a['plan_max_abs_diff_vs_fp32']:.3g} "
                     f"| {g['if_gates']} | {g['expert_rows_top1']} |")
    lines.append("")
    return "\n".join(lines)
