"""Where the PyTorch model runs: ``--device cpu|cuda[:N]`` (default: CUDA when available) and
``--precision fp32|bf16`` (``torch.autocast``), for ``prismad train | eval | bench`` and
``prismad serve --backend torch``.

The model and every batch go to the device; the model itself creates its tensors on its
inputs' device (the meta-device tests check it: a tensor made on the CPU inside the model
fails there).
"""

from __future__ import annotations

import contextlib
import os

PRECISIONS = ("fp32", "bf16")


def available_cpus() -> int:
    """The CPUs this process may run on (its affinity mask; ``os.cpu_count()`` off Linux)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def default_device() -> str:
    """``cuda`` when PyTorch sees a CUDA GPU, else ``cpu``."""
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def resolve_device(name: str | None = None):
    """A ``torch.device`` from ``cpu``, ``cuda``, ``cuda:N``, ``meta`` or ``auto``/None (the
    default device). Raises ``ValueError`` for CUDA on a machine without it."""
    import torch

    text = (name or "auto").strip().lower()
    if text == "auto":
        text = default_device()
    try:
        dev = torch.device(text)
    except (RuntimeError, ValueError):
        raise ValueError(f"--device must be cpu, cuda or cuda:N, got {name!r}") from None
    if dev.type not in ("cpu", "cuda", "meta"):
        raise ValueError(f"--device must be cpu, cuda or cuda:N, got {name!r}")
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"--device {text}: no CUDA device is available to PyTorch "
                             f"(torch {torch.__version__}, CUDA build: {torch.version.cuda or 'none'})")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"--device {text}: only {torch.cuda.device_count()} CUDA device(s)")
    return dev


def autocast(device, precision: str = "fp32"):
    """``torch.autocast`` to bfloat16 on ``device`` for ``precision="bf16"``, else a no-op."""
    import torch

    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "fp32":
        return contextlib.nullcontext()
    dev_type = torch.device(device).type
    return torch.autocast(device_type=dev_type, dtype=torch.bfloat16)


def to_device(tree, device, non_blocking: bool = True):
    """Tensors of a (nested) dict / list / tuple moved to ``device``."""
    import torch

    if isinstance(tree, torch.Tensor):
        return tree.to(device, non_blocking=non_blocking and tree.device.type == "cpu")
    if isinstance(tree, dict):
        return {k: to_device(v, device, non_blocking) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return type(tree)(to_device(v, device, non_blocking) for v in tree)
    return tree


def add_device_arguments(parser, precision: bool = True) -> None:
    """``--device`` (and ``--precision``) for a command."""
    parser.add_argument("--device", default="auto",
                        help="cpu, cuda or cuda:N (default: cuda when available, else cpu)")
    if precision:
        parser.add_argument("--precision", default="fp32", choices=PRECISIONS,
                            help="bf16: torch.autocast to bfloat16 on the device (fp32 master weights)")
