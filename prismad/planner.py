"""The PyTorch planner; the interface every backend shares is ``prismad.interface.Planner``
(the ONNX Runtime one is ``export/ort_planner.py``).

A planner maps a batch of docs/ARCHITECTURE.md §4 inputs and temporal state (numpy arrays) to outputs and
the new state. The server and the benchmarks only talk to this interface, so swapping the
backend is one flag.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from prismad.config import EXPERT_NAMES, ModelConfig
from prismad.interface import PlannerBase, validate_batch


class TorchPlanner(PlannerBase):
    """The PyTorch backend of the ``prismad.interface.Planner`` protocol."""

    backend = "torch"

    def __init__(self, model, execution: str = "sparse", device: str = "cpu", threads: int | None = None,
                 model_id: str | None = None, compile: bool = False, precision: str = "fp32",
                 fold_batchnorm: bool = True):
        """``device``: cpu, cuda[:N] or auto (CUDA when available); ``compile``: the forward
        pass through ``torch.compile`` (compiled at the first calls of each batch size);
        ``precision`` ``"bf16"``: under ``torch.autocast`` (float outputs come back as fp32);
        ``fold_batchnorm``: run a copy of ``model`` whose backbone BatchNorms are folded into
        its convolutions (the same function, one operation fewer per conv; ``False``: the
        model as given, e.g. the benchmarks' reference row)."""
        from prismad.devices import autocast, resolve_device

        if execution not in ("sparse", "dense"):
            raise ValueError("execution must be 'sparse' or 'dense'")
        if threads:
            torch.set_num_threads(threads)
        self.device = resolve_device(str(device))
        if fold_batchnorm:
            import copy

            from prismad.model.backbone import fold_batchnorm as fold

            model = copy.deepcopy(model).eval()  # the caller's model keeps its BatchNorms
            fold(model.encoder.backbone)
        self.model = model.to(self.device).eval()
        self.cfg: ModelConfig = model.cfg
        self.execution = execution
        self.model_id = model_id or f"prismad-{self.cfg.name}"
        self.expert_names = EXPERT_NAMES
        self.precision = precision
        self._autocast = lambda: autocast(self.device, precision)
        self.compiled = bool(compile)
        self._forward = torch.compile(self.model) if compile else self.model
        # what /v1/model reports as running the model
        self.execution_provider = f"torch-{self.device.type}" + ("-compile" if compile else "")

    @classmethod
    def from_checkpoint(cls, path: str | Path, **kwargs) -> "TorchPlanner":
        from prismad.checkpoint import load_model, weights_hash

        check = kwargs.pop("collision_check", None)
        model = load_model(path, collision_check=check)
        suffix = "-checked" if model.cfg.planner.collision_check else ""
        kwargs.setdefault("model_id", f"prismad-{model.cfg.name}-{weights_hash(path)[:12]}{suffix}")
        if kwargs.pop("fold_batchnorm", True):  # nobody else holds this model: fold it, no copy
            from prismad.model.backbone import fold_batchnorm

            fold_batchnorm(model.eval().encoder.backbone)
        return cls(model, fold_batchnorm=False, **kwargs)

    def plan(self, inputs: dict[str, np.ndarray], state: dict[str, np.ndarray]):
        validate_batch(self.cfg, inputs, state)
        dev = self.device
        t_in = {k: torch.from_numpy(np.ascontiguousarray(v)).to(dev) for k, v in inputs.items()}
        t_state = {k: torch.from_numpy(np.ascontiguousarray(v)).to(dev) for k, v in state.items()}
        with torch.inference_mode(), self._autocast():
            out, new_state, aux = self._forward(t_in, t_state, execution=self.execution)
        self._expert_rows = [int(r) for r in aux["expert_rows"]]

        def host(v):
            return (v.float() if v.is_floating_point() and v.dtype != torch.float32 else v).cpu().numpy()
        return ({k: host(v) for k, v in out.items()}, {k: host(v) for k, v in new_state.items()})
