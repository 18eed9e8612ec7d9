"""The one definition of the model's tensor interface (docs/ARCHITECTURE.md §4).

PyTorch, the ONNX export (names and metadata), the KServe metadata endpoint and the server all
read these specs. Shapes use symbolic names for dynamic dimensions ("B") and integers for the
sizes a config fixes. State tensors enter as ``state_<name>`` and leave as ``next_state_<name>``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from prismad.config import BOX_DIM, EGO_MOTION_DIM, EGO_STATUS_DIM, ModelConfig, check_routing

INTERFACE_VERSION = "1.1"  # 1.1: the state carries the ego's motion history (ego_motion)

_NUMPY = {"uint8": np.uint8, "float32": np.float32, "int64": np.int64, "bool": np.bool_}
# KServe / Open Inference Protocol datatype names.
_KSERVE = {"uint8": "UINT8", "float32": "FP32", "int64": "INT64", "bool": "BOOL"}


@dataclass(frozen=True)
class TensorSpec:
    name: str
    dtype: str  # "uint8" | "float32" | "int64" | "bool"
    shape: tuple  # ints, or "B" for the dynamic batch dimension
    doc: str = ""

    @property
    def numpy_dtype(self):
        return _NUMPY[self.dtype]

    @property
    def kserve_datatype(self) -> str:
        return _KSERVE[self.dtype]

    def concrete_shape(self, batch: int) -> tuple[int, ...]:
        return tuple(batch if d == "B" else d for d in self.shape)

    def check(self, array, batch: int | None = None) -> None:
        """Raise ``ValueError`` naming this tensor if ``array`` does not fit the spec."""
        shape = tuple(array.shape)
        dtype = str(array.dtype).replace("torch.", "")
        if dtype != self.dtype:
            raise ValueError(f"{self.name}: dtype {dtype}, expected {self.dtype}")
        if len(shape) != len(self.shape):
            raise ValueError(f"{self.name}: shape {list(shape)}, expected {self.describe_shape()}")
        for got, want in zip(shape, self.shape):
            if want == "B":
                if batch is not None and got != batch:
                    raise ValueError(f"{self.name}: batch size {got}, expected {batch}")
            elif got != want:
                raise ValueError(f"{self.name}: shape {list(shape)}, expected {self.describe_shape()}")

    def describe_shape(self) -> str:
        return "[" + ", ".join(str(d) for d in self.shape) + "]"


def input_specs(cfg: ModelConfig) -> list[TensorSpec]:
    h, w, n = cfg.image_height, cfg.image_width, cfg.num_cameras
    return [
        TensorSpec("images", "uint8", ("B", n, h, w, 3), "RGB frames, camera order of docs/ARCHITECTURE.md §2"),
        TensorSpec("ego2img", "float32", ("B", n, 4, 4), "ego -> image projection after resize/crop"),
        TensorSpec("command", "int64", ("B",), "0 = right, 1 = left, 2 = straight"),
        TensorSpec("ego_status", "float32", ("B", EGO_STATUS_DIM),
                   "accel (3), rotation rate (3), velocity (3), steering (1)"),
        TensorSpec("ego2world", "float32", ("B", 4, 4), "pose of this frame"),
        TensorSpec("dt", "float32", ("B",), "seconds since the sequence's previous frame"),
        TensorSpec("top_k", "int64", ("B",), "experts per head, 1..3"),
        TensorSpec("expert_mask", "bool", ("B", 3), "experts allowed (interaction, geometry, intent)"),
    ]


def state_specs(cfg: ModelConfig) -> list[TensorSpec]:
    """Temporal state, names without the ``state_`` / ``next_state_`` prefix."""
    d = cfg.embed_dims
    nt, mt = cfg.detection.num_temporal, cfg.map.num_temporal
    q = cfg.planner.queue_length
    mp = cfg.map.num_points * 2
    return [
        TensorSpec("valid", "bool", ("B",), "False: first frame of a sequence, state ignored"),
        TensorSpec("det_feat", "float32", ("B", nt, d), "instance bank: detection features"),
        TensorSpec("det_anchor", "float32", ("B", nt, BOX_DIM), "instance bank: detection anchors"),
        TensorSpec("det_conf", "float32", ("B", nt), "instance bank: decayed confidences"),
        TensorSpec("map_feat", "float32", ("B", mt, d), "instance bank: map features"),
        TensorSpec("map_anchor", "float32", ("B", mt, mp), "instance bank: map polylines"),
        TensorSpec("map_conf", "float32", ("B", mt), "instance bank: decayed confidences"),
        TensorSpec("agent_hist", "float32", ("B", q, nt, d), "past features of banked agents"),
        TensorSpec("agent_hist_mask", "bool", ("B", q, nt), "which of those are real"),
        TensorSpec("ego_hist", "float32", ("B", q, d), "past ego tokens"),
        TensorSpec("ego_hist_mask", "bool", ("B", q), "which of those are real"),
        TensorSpec("ego_motion", "float32", ("B", cfg.ego_motion_rows, EGO_MOTION_DIM),
                   "the ego's motion over the last frame intervals, oldest first (vx, vy m/s, "
                   "yaw rate, a previous frame existed)"),
        TensorSpec("ego2world", "float32", ("B", 4, 4), "pose of the previous frame"),
    ]


def output_specs(cfg: ModelConfig) -> list[TensorSpec]:
    p = cfg.planner
    a, m = p.num_agents, cfg.num_map_out
    return [
        TensorSpec("plan", "float32", ("B", p.plan_steps, 2), "best fused plan, ego frame"),
        TensorSpec("plan_modes", "float32", ("B", p.plan_modes, p.plan_steps, 2),
                   "fused plan modes of the given command"),
        TensorSpec("plan_mode_scores", "float32", ("B", p.plan_modes), "fused mode probabilities"),
        TensorSpec("agent_boxes", "float32", ("B", a, 10), "x, y, z, l, w, h, sin, cos, vx, vy"),
        TensorSpec("agent_labels", "int64", ("B", a), "docs/ARCHITECTURE.md §4 detection classes"),
        TensorSpec("agent_scores", "float32", ("B", a), "detection confidence"),
        TensorSpec("agent_motion", "float32", ("B", a, p.motion_modes, p.motion_steps, 2),
                   "fused motion modes, ego frame"),
        TensorSpec("agent_motion_scores", "float32", ("B", a, p.motion_modes), "mode probabilities"),
        TensorSpec("map_polylines", "float32", ("B", m, cfg.map.num_points, 2), "ego frame"),
        TensorSpec("map_labels", "int64", ("B", m), "divider, ped_crossing, boundary"),
        TensorSpec("map_scores", "float32", ("B", m), "map element confidence"),
        TensorSpec("route_motion", "float32", ("B", 3), "motion weights per expert"),
        TensorSpec("route_plan", "float32", ("B", 3), "planning weights per expert"),
        TensorSpec("expert_active", "bool", ("B", 3), "experts executed for this row"),
    ]


def input_names(cfg: ModelConfig) -> list[str]:
    return [s.name for s in input_specs(cfg)] + ["state_" + s.name for s in state_specs(cfg)]


def output_names(cfg: ModelConfig) -> list[str]:
    return [s.name for s in output_specs(cfg)] + ["next_state_" + s.name for s in state_specs(cfg)]


def all_input_specs(cfg: ModelConfig) -> list[TensorSpec]:
    return input_specs(cfg) + [
        TensorSpec("state_" + s.name, s.dtype, s.shape, s.doc) for s in state_specs(cfg)
    ]


def all_output_specs(cfg: ModelConfig) -> list[TensorSpec]:
    return output_specs(cfg) + [
        TensorSpec("next_state_" + s.name, s.dtype, s.shape, s.doc) for s in state_specs(cfg)
    ]


OPTIONAL_INPUTS = ("ego_status", "ego2world", "top_k", "expert_mask")  # a request may omit these


def input_defaults(cfg: ModelConfig) -> dict[str, np.ndarray]:
    """One frame's value (no batch dimension) of each optional input a request may leave out:
    no ego status (zeros), the identity pose, the config's default top-K, every expert allowed."""
    return {
        "ego_status": np.zeros(EGO_STATUS_DIM, np.float32),
        "ego2world": np.eye(4, dtype=np.float32),
        "top_k": np.int64(cfg.default_top_k),
        "expert_mask": np.ones(3, np.bool_),
    }


@runtime_checkable
class Planner(Protocol):
    """What every backend provides: ``prismad.planner.TorchPlanner`` (PyTorch) and
    ``export.ort_planner.OrtPlanner`` (ONNX Runtime). The serving engine, the closed loop and
    the benchmarks talk to a planner through this only; ``plan`` takes a batch of §4 inputs
    and the state (numpy) and returns ``(outputs, new_state)``."""

    backend: str  # "torch" | "onnx"
    cfg: ModelConfig
    model_id: str
    expert_names: tuple[str, ...]

    def initial_state(self, batch: int) -> dict[str, np.ndarray]: ...

    @property
    def expert_rows(self) -> list[int]: ...

    def plan(self, inputs: dict[str, np.ndarray],
             state: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]: ...


class PlannerBase:
    """What the two backends share of :class:`Planner`: the fresh state and the rows each
    expert processed in the last call (set by ``plan`` as ``_expert_rows``)."""

    cfg: ModelConfig
    _expert_rows: list[int] = [0, 0, 0]

    def initial_state(self, batch: int) -> dict[str, np.ndarray]:
        return empty_state(self.cfg, batch)

    @property
    def expert_rows(self) -> list[int]:
        """Rows each expert processed in the last call (sparse execution's evidence; the ONNX
        backend reads them from the graph's own ``expert_rows`` output)."""
        return list(self._expert_rows)


def empty_state(cfg: ModelConfig, batch: int) -> dict[str, np.ndarray]:
    """A state for ``batch`` fresh sequences (``valid`` False, zeros elsewhere; numpy)."""
    return {s.name: np.zeros(s.concrete_shape(batch), dtype=s.numpy_dtype)
            for s in state_specs(cfg)}


def interface_metadata(cfg: ModelConfig) -> dict:
    """A JSON-able description, stored in ONNX metadata and served by KServe metadata."""

    def row(s: TensorSpec) -> dict:
        return {"name": s.name, "dtype": s.dtype, "shape": [-1 if d == "B" else d for d in s.shape]}

    return {
        "interface_version": INTERFACE_VERSION,
        "inputs": [row(s) for s in all_input_specs(cfg)],
        "outputs": [row(s) for s in all_output_specs(cfg)],
    }


def validate_batch(cfg: ModelConfig, inputs: dict, state: dict) -> int:
    """Check a batch against the interface and the routing rules; return its batch size.

    Raises ``ValueError`` naming the offending tensor (the server maps it to HTTP 400).
    Both backends call it, so the ONNX graph (which cannot raise) never sees bad routing.
    """
    specs = input_specs(cfg)
    missing = [s.name for s in specs if s.name not in inputs]
    if missing:
        raise ValueError(f"missing input(s): {', '.join(missing)}")
    batch = int(inputs["images"].shape[0]) if getattr(inputs["images"], "ndim", 0) else 0
    if batch < 1:
        raise ValueError("images: batch must hold at least one frame")
    for s in specs:
        s.check(inputs[s.name], batch)
    for s in state_specs(cfg):
        if s.name not in state:
            raise ValueError(f"missing state tensor: {s.name}")
        s.check(state[s.name], batch)
    check_routing(inputs["top_k"], inputs["expert_mask"])
    command = np.asarray(inputs["command"])
    if ((command < 0) | (command > 2)).any():
        raise ValueError("command must be 0 (right), 1 (left) or 2 (straight)")
    return batch
