"""One planner loader for both backends (the ``prismad.interface.Planner`` protocol): a
checkpoint directory runs on PyTorch (``prismad.planner.TorchPlanner``), an ``.onnx`` file or a
directory holding ``model.onnx`` on ONNX Runtime (``export.ort_planner.OrtPlanner``). The
server, the HTTP load benchmark and the closed loop load their planners here.
"""

from __future__ import annotations

from pathlib import Path


def backend_of(model: str | Path, backend: str = "auto") -> str:
    """``backend`` itself unless ``auto``; then ``onnx`` for an ``.onnx`` file or a directory
    with ``model.onnx``, else ``torch``."""
    if backend != "auto":
        return backend
    p = Path(model)
    if p.suffix == ".onnx" or (p.is_dir() and (p / "model.onnx").is_file()):
        return "onnx"
    return "torch"


def load_planner(model: str | Path, backend: str = "auto", threads: int | None = None, *,
                 device: str = "cpu", compile: bool = False, providers: list[str] | None = None,
                 spin_wait: bool | str | None = None, allow_stage1: bool = False,
                 collision_check: bool | None = None):
    """A planner for ``model`` on ``backend`` (see :func:`backend_of`). ``threads``: the
    planner's intra-op threads (None: the backend's default); ``device`` and ``compile``
    apply to PyTorch, ``providers`` and ``spin_wait`` (True, False, "run"; None: the
    session's default) to ONNX Runtime. A PyTorch checkpoint must be of stage 3
    unless ``allow_stage1``: then a stage-1 checkpoint runs its single base planner (the
    planner's ``stage`` is 1). ``collision_check`` (PyTorch): the inference-time plan check on
    or off (None: the checkpoint's config); an ONNX graph has it or not from its export
    (``prismad export --collision-check``)."""
    path = Path(model)
    if backend_of(path, backend) == "onnx":
        from export.ort_planner import OrtPlanner

        if collision_check is not None:
            raise ValueError(f"{path}: an ONNX graph carries the collision check of its export "
                             "(prismad export --collision-check); it cannot be switched at load")

        onnx = path / "model.onnx" if path.is_dir() else path
        return OrtPlanner(str(onnx), threads=threads, providers=providers, spin_wait=spin_wait)
    from prismad.planner import TorchPlanner

    if allow_stage1:
        planner = _stage1_planner(path, threads, device, collision_check)
        if planner is not None:
            return planner
    return TorchPlanner.from_checkpoint(path, threads=threads, device=device, compile=compile,
                                        collision_check=collision_check)


def _stage1_planner(path: Path, threads: int | None, device: str, collision_check: bool | None = None):
    """The single base planner of a stage-1 checkpoint, or None for a later stage."""
    from prismad.checkpoint import load_state_dict, read_config, weights_hash, with_collision_check
    from prismad.planner import TorchPlanner

    cfg = with_collision_check(read_config(path), collision_check)  # FileNotFoundError / ValueError: one line, exit 2
    sd = load_state_dict(path)
    if not any(k.startswith("base_planner.") for k in sd):
        return None
    from prismad.model.prismad import PrismAD

    model = PrismAD(cfg, with_base_planner=True)
    model.load_state_dict(sd)
    model.set_stage(1)
    model.eval()
    planner = TorchPlanner(model, threads=threads, device=device,
                           model_id=f"prismad-{cfg.name}-stage1-{weights_hash(path)[:12]}"
                                    + ("-checked" if cfg.planner.collision_check else ""))
    planner.stage = 1
    return planner
