"""The planning head alone: partition, agent selection, router, the three experts and fusion,
run on cached perception outputs (perception excluded).

:class:`PlanningHead` wraps a stage-3 :class:`~prismad.model.prismad.PrismAD` and calls the
model's own planning step (``PrismAD.plan_step``, steps 2-5 of ``forward``) and
``select_command``, so the experts run exactly as in the full model (sparse: each on the rows
that activate it; in the dynamo ONNX export geometry and intent each inside an ``If``, see
:mod:`export.onnx_export`). Its
inputs are flat tensors (the perception outputs and state the head reads), so it can be
exported to ONNX too and timed under ONNX Runtime.

:func:`capture_perception` runs the full model once per batch and records those tensors.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from prismad.model.fusion import select_command
from prismad.model.prismad import PERCEPTION_KEYS, Perception, plan_step_from, sanitize_state

HEAD_INPUTS = PERCEPTION_KEYS + ("command", "ego_status", "top_k", "expert_mask")
HEAD_GRAPH_VERSION = 3  # bump when PlanningHead or its export changes: cached exports are keyed by it
HEAD_OUTPUTS = ("plan", "plan_mode_scores", "agent_motion", "agent_motion_scores",
                "route_motion", "route_plan", "expert_active", "expert_rows")


class PlanningHead(nn.Module):
    """Steps 2-6 of ``PrismAD.forward`` (without the map decoding and the new state)."""

    def __init__(self, model, execution: str = "sparse", trace: str | None = None):
        super().__init__()
        if execution not in ("sparse", "dense"):
            raise ValueError("execution must be 'sparse' or 'dense'")
        if getattr(model, "stage", 3) != 3:
            raise ValueError("the planning head needs the stage-3 model (router on)")
        self.model = model
        self.execution = execution
        self.trace = trace  # None: eager; the exporter's kind while traced (PrismAD.forward)

    def forward(self, det_feature, det_embed, det_conf, det_anchor, det_logits, det_slot,
                map_feature, map_embed, map_conf, ego_token, agent_hist, agent_hist_mask,
                ego_hist, ego_hist_mask, ego_motion, command, ego_status, top_k, expert_mask):
        m = self.model
        perception = Perception(det_feature, det_embed, det_conf, det_anchor, det_logits,
                                det_slot, map_feature, map_embed, map_conf, ego_token,
                                agent_hist, agent_hist_mask, ego_hist, ego_hist_mask, ego_motion)
        step = plan_step_from(m, perception, command, ego_status, top_k, expert_mask,
                              self.execution, self.trace)
        fused, w_motion, w_plan, executed = step.fused, step.route_motion, step.route_plan, step.executed
        plan, _, plan_prob = select_command(fused["plan"], fused["plan_prob"], command)
        if self.trace is not None:  # graph tensors, counted inside each expert's sub-graph (its If)
            rows = torch.stack(step.expert_rows)
        else:
            rows = torch.tensor(step.expert_rows, dtype=torch.long, device=command.device)
        return (plan, plan_prob, fused["motion"], fused["motion_prob"], w_motion, w_plan,
                executed, rows)


def capture_perception(model, inputs: dict, state: dict) -> dict:
    """Run the full model once (torch, numpy in) and return the head's inputs as numpy."""
    dev = next(model.parameters()).device
    t_in = {k: torch.from_numpy(np.ascontiguousarray(v)).to(dev) for k, v in inputs.items()}
    t_st = {k: torch.from_numpy(np.ascontiguousarray(v)).to(dev) for k, v in state.items()}
    with torch.inference_mode():
        _, new_state, aux = model(t_in, t_st, execution="sparse")
        tensors = Perception.of(aux, sanitize_state(t_st, t_st["valid"])).tensors()
    tensors.update({k: t_in[k] for k in ("command", "ego_status", "top_k", "expert_mask")})
    head_inputs = {k: v.detach().cpu().numpy().copy() for k, v in tensors.items()}
    return head_inputs, {k: v.cpu().numpy() for k, v in new_state.items()}


class TorchHead:
    """The head behind the planners' call shape: ``run(inputs) -> outputs``, ``expert_rows``."""

    backend = "torch"

    def __init__(self, model, execution: str, device: str = "cpu", autocast=None):
        self.module = PlanningHead(model, execution).eval()
        self.execution = execution
        self.device = torch.device(device)
        self.autocast = autocast
        self.expert_rows = [0, 0, 0]

    def run(self, inputs: dict) -> dict:
        args = [torch.from_numpy(inputs[k]).to(self.device) for k in HEAD_INPUTS]
        with torch.inference_mode():
            if self.autocast is not None:
                with self.autocast():
                    out = self.module(*args)
            else:
                out = self.module(*args)
        res = {k: v.float().cpu().numpy() if v.is_floating_point() else v.cpu().numpy()
               for k, v in zip(HEAD_OUTPUTS, out)}
        self.expert_rows = [int(v) for v in res["expert_rows"]]
        return res


class OrtHead:
    backend = "onnx"

    def __init__(self, path: Path, threads: int):
        import onnxruntime as ort

        from benchmarks.common import ort_session_options

        self.session = ort.InferenceSession(str(path), ort_session_options(threads),
                                            providers=["CPUExecutionProvider"])
        self.expert_rows = [0, 0, 0]

    def run(self, inputs: dict) -> dict:
        values = self.session.run(list(HEAD_OUTPUTS), {k: inputs[k] for k in HEAD_INPUTS})
        res = dict(zip(HEAD_OUTPUTS, values))
        self.expert_rows = [int(v) for v in res["expert_rows"]]
        return res


def example_head_inputs(model, batch: int = 3) -> dict:
    """Perception outputs of random images, with every routing case (K = 1, 2, 3)."""
    from export.onnx_export import numpy_example

    inputs, state = numpy_example(model.cfg, batch)
    inputs["top_k"] = (np.arange(batch) % 3 + 1).astype(np.int64)
    inputs["expert_mask"][:] = True
    head_inputs, _ = capture_perception(model, inputs, state)
    return head_inputs


def export_head(model, execution: str, out: Path, opset: int = 20) -> dict:
    """The planning head to ONNX (dynamic batch; sparse or dense experts), through the export
    package's :func:`export.onnx_export.trace_onnx`; a graph is kept only if it runs and agrees
    with PyTorch (:func:`_check_head_graph`), else the next exporter is tried."""
    import onnx

    from export.onnx_export import GATED_EXPERTS, label_expert_gates, trace_onnx

    example = example_head_inputs(model)
    args = tuple(torch.from_numpy(example[k]) for k in HEAD_INPUTS)
    t0 = time.perf_counter()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    checked = {}

    def check(proto, kind):
        if kind == "dynamo":
            gates = label_expert_gates(proto.graph)  # geometry and intent (sparse)
            if execution == "sparse" and sorted(gates) != list(GATED_EXPERTS):
                raise RuntimeError(f"If nodes for experts {sorted(gates)}, expected {list(GATED_EXPERTS)}")
        onnx.save(proto, str(tmp))
        checked.update(_check_head_graph(tmp, model, execution))

    try:
        _, kind, errors = trace_onnx(lambda kind: PlanningHead(model, execution, kind).eval(), model, args,
                                     HEAD_INPUTS, HEAD_OUTPUTS, opset, check=check)
    except RuntimeError as exc:
        raise RuntimeError(f"planning-head {exc}") from None
    tmp.replace(out)
    return {"path": str(out), "exporter": kind, "export_s": round(time.perf_counter() - t0, 1),
            "fallback_errors": errors, **checked}


def _check_head_graph(path: Path, model, execution: str) -> dict:
    """ONNX Runtime vs PyTorch on a mixed-K batch, and a top-1 batch where geometry and intent
    get 0 rows (sparse); raises if the graph fails or disagrees."""
    import onnx

    from export.onnx_export import expert_of_node

    graph = onnx.load(str(path)).graph
    gates = sum(n.op_type == "If" and expert_of_node(n) is not None for n in graph.node)
    ort_head = OrtHead(path, 1)
    ex = example_head_inputs(model, 3)
    want = TorchHead(model, execution).run(ex)
    got = ort_head.run(ex)
    diff = float(np.abs(want["plan"] - got["plan"]).max())
    if not diff < 1e-3 or not np.array_equal(want["expert_rows"], got["expert_rows"]):
        raise RuntimeError(f"exported head disagrees with PyTorch (plan diff {diff:.2e}, rows "
                           f"{got['expert_rows'].tolist()} vs {want['expert_rows'].tolist()})")
    ex["top_k"][:] = 1
    try:
        rows = ort_head.run(ex)["expert_rows"].tolist()
    except Exception as exc:  # noqa: BLE001 - ORT raises its own types
        raise RuntimeError(f"exported head fails when an expert gets 0 rows: "
                           f"{str(exc).splitlines()[0][:200]}") from None
    expect = [3, 0, 0] if execution == "sparse" else [3, 3, 3]
    if rows != expect:
        raise RuntimeError(f"expert_rows {rows} on a top-1 batch of 3, expected {expect}")
    return {"parity_max_abs_diff_plan": diff, "top1_expert_rows": rows, "expert_if_nodes": gates}
