"""``prismad export``: a checkpoint to one ONNX file, checked against PyTorch after export."""

from __future__ import annotations

import sys
import time


def _compare(ref, got, batch: int):
    """``ref`` and ``got`` (planners) on the same random mixed-K batch of ``got``'s config:
    (ref's outputs, got's outputs, max abs diff per output)."""
    import numpy as np

    from export.onnx_export import numpy_example

    inputs, _ = numpy_example(got.cfg, batch)
    state = got.initial_state(batch)
    a, _ = ref.plan(inputs, state)
    b, _ = got.plan(inputs, state)
    return a, b, {k: float(np.abs(a[k].astype(np.float64) - b[k].astype(np.float64)).max()) for k in a}


def parity_check(checkpoint_or_model, onnx_path, batch: int = 3) -> dict:
    """Run PyTorch and ONNX Runtime on the same random mixed-K batch; return max abs diffs."""
    from export.ort_planner import OrtPlanner
    from prismad.planner import TorchPlanner

    ort_planner = OrtPlanner(onnx_path, cache=False)
    if isinstance(checkpoint_or_model, (str, bytes)) or hasattr(checkpoint_or_model, "__fspath__"):
        torch_planner = TorchPlanner.from_checkpoint(checkpoint_or_model, execution=ort_planner.execution)
    else:
        torch_planner = TorchPlanner(checkpoint_or_model, execution=ort_planner.execution)
    a, b, diffs = _compare(torch_planner, ort_planner, batch)
    return {
        "max_abs_diff": diffs,
        "expert_active_equal": bool((a["expert_active"] == b["expert_active"]).all()),
        "expert_rows_torch": torch_planner.expert_rows,
        "expert_rows_onnx": ort_planner.expert_rows,
    }


def onnx_parity(src, converted, batch: int = 3) -> dict:
    """The fp32 export ``src`` and its conversion ``converted`` on the same random mixed-K
    batch under ONNX Runtime; return max abs diffs."""
    from export.ort_planner import OrtPlanner

    ref, got = OrtPlanner(src, cache=False), OrtPlanner(converted, cache=False)
    _, _, diffs = _compare(ref, got, batch)
    return {"max_abs_diff": diffs, "expert_rows_fp32": ref.expert_rows, "expert_rows": got.expert_rows}


def _run(args) -> int:
    from export.onnx_export import convert_precision, export_checkpoint
    from prismad.errors import UserError, write_json

    if args.opset is not None and not 17 <= args.opset <= 23:
        raise UserError("--opset must be between 17 and 23")
    if (args.checkpoint is None) == (args.from_onnx is None):
        raise UserError("give --checkpoint (export the weights) or --from-onnx (convert an fp32 "
                        "export to --precision fp16|int8), not both")
    if args.from_onnx is not None and args.precision == "fp32":
        raise UserError("--from-onnx converts an fp32 export: give --precision fp16 or int8")
    if args.from_onnx is not None and args.collision_check:
        raise UserError("--collision-check traces the check from --checkpoint; --from-onnx keeps "
                        "the graph of its export")
    if args.calibration_frames < 1:
        raise UserError("--calibration-frames must be >= 1")
    t0 = time.perf_counter()
    if args.from_onnx is not None:
        report = convert_precision(args.from_onnx, args.out, args.precision,
                                   calibration_frames=args.calibration_frames)
    else:
        report = export_checkpoint(args.checkpoint, args.out, execution=args.execution,
                                   opset=args.opset or 20, exporter=args.exporter,
                                   precision=args.precision, calibration_frames=args.calibration_frames,
                                   collision_check=True if args.collision_check else None)
    report["export_seconds"] = round(time.perf_counter() - t0, 2)
    print(f"wrote {report['path']} ({report['bytes'] / 1e6:.2f} MB, {report['execution']} experts, "
          f"{report['precision']}, {report['exporter']} exporter, opset {report['opset']}, "
          f"{report['export_seconds']} s)")
    for err in report["fallback_errors"]:
        print(f"  (fell back: {err})", file=sys.stderr)
    if args.verify and args.from_onnx is not None:
        check = onnx_parity(args.from_onnx, args.out)
        report["parity"] = check
        worst = max(check["max_abs_diff"].values())
        print(f"{args.precision} vs the fp32 export (ONNX Runtime): max abs diff {worst:.2e}, expert rows "
              f"{check['expert_rows']} (fp32 {check['expert_rows_fp32']})")
    elif args.verify:
        check = parity_check(args.checkpoint, args.out)
        report["parity"] = check
        worst = max(check["max_abs_diff"].values())
        print(f"ONNX Runtime vs PyTorch: max abs diff {worst:.2e}, expert_active equal: "
              f"{check['expert_active_equal']}, expert rows {check['expert_rows_onnx']}")
    write_json(args.json, report)
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "export", help="export a checkpoint to ONNX (sparse or dense experts)",
        description="Export the whole model (uint8 normalisation to docs/ARCHITECTURE.md §4 outputs) to one ONNX "
                    "file with a dynamic batch, the temporal state as state_*/next_state_* tensors, "
                    "per-row top_k and expert_mask inputs, and metadata (config, interface version, "
                    "input conventions, weights and graph hashes). Sparse execution runs each "
                    "expert on the rows that activate it only; dense runs all and masks.")
    p.add_argument("--checkpoint", metavar="PATH",
                   help="checkpoint directory or model.safetensors (or give --from-onnx)")
    p.add_argument("--from-onnx", metavar="PATH",
                   help="convert this fp32 export to --precision fp16|int8 instead of tracing the "
                   "model again (minutes at paper scale): the same graph as a direct export")
    p.add_argument("--out", required=True, metavar="PATH", help="ONNX file to write")
    p.add_argument("--execution", choices=("sparse", "dense"), default="sparse")
    p.add_argument("--precision", choices=("fp32", "fp16", "int8"), default="fp32",
                   help="fp16: half precision (graph inputs/outputs fp32); int8: ONNX Runtime static "
                   "quantisation (QDQ) of the backbone and neck, calibrated on synthetic frames; the "
                   "experts' If gates and expert_rows as in fp32")
    p.add_argument("--calibration-frames", type=int, default=8,
                   help="int8: synthetic val frames the activation ranges are calibrated on")
    p.add_argument("--opset", type=int, default=None, help="ONNX opset (17-23, default 20)")
    p.add_argument("--exporter", choices=("auto", "dynamo", "legacy"), default="auto",
                   help="auto: torch.export (dynamo), falling back to the TorchScript exporter")
    p.add_argument("--no-verify", dest="verify", action="store_false",
                   help="skip the ONNX Runtime vs PyTorch check on a random batch")
    p.add_argument("--collision-check", action="store_true",
                   help="trace the inference-time collision-aware plan check into the graph "
                        "(docs/ARCHITECTURE.md, \"Collision-aware plan check\"; model id suffix -checked)")
    p.add_argument("--json", metavar="PATH", help="write the export report as JSON")
    p.set_defaults(func=_run)
