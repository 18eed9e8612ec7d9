"""Checkpoints: safetensors weights + a JSON config (never pickles).

A checkpoint is a directory holding ``model.safetensors`` and ``config.json`` (and, from
training, ``train_state.safetensors`` / ``meta.json``). The config JSON and the training stage
the weights come from are also stored in the safetensors metadata, so the weights file alone is
self-describing. ``model.safetensors.sha256`` (``sha256sum`` format) holds the weights file's
sha256: :func:`load_model` refuses a file that does not match it, and any unreadable (e.g.
truncated) file, with a one-line ``ValueError``.

Only a stage-3 checkpoint is a complete PrismAD: a stage-2 checkpoint holds router weights that
were never trained (stage 2 runs with the router off), and a stage-1 checkpoint holds a single
base planner instead of the experts. :func:`load_model` accepts stage 3 only unless told
otherwise.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from contextlib import contextmanager
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from prismad.config import ModelConfig

WEIGHTS = "model.safetensors"
CONFIG = "config.json"
META = "meta.json"
DIGEST = WEIGHTS + ".sha256"
STAGE_NAMES = {1: "stage-1 (one base planner, no experts)",
               2: "stage-2 (experts trained, router never trained)",
               3: "stage-3"}


class CheckpointStageError(ValueError):
    """A checkpoint of a training stage the caller did not accept (a ``ValueError``: the CLI
    prints it as one line)."""


def weights_path(path: str | Path) -> Path:
    path = Path(path)
    return path / WEIGHTS if path.is_dir() else path


def save_checkpoint(model, out_dir: str | Path, meta: dict | None = None) -> Path:
    """``meta["stage"]`` (the trainer's) is the stage recorded; without it the stage the model
    was loaded from (:func:`load_model`), else ``model.stage``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    config_json = model.cfg.to_json()
    if meta is not None and "stage" in meta:
        stage = int(meta["stage"])
    else:
        stage = getattr(model, "checkpoint_stage", None) or model.stage
    tmp = out / (WEIGHTS + ".tmp")
    save_file(state, str(tmp), metadata={"config": config_json, "format": "prismad", "stage": str(stage)})
    digest_tmp = out / (DIGEST + ".tmp")
    digest_tmp.write_text(f"{weights_hash(tmp)}  {WEIGHTS}\n")
    tmp.replace(out / WEIGHTS)  # atomic: an interrupted save never leaves half a file
    digest_tmp.replace(out / DIGEST)
    (out / CONFIG).write_text(config_json + "\n")
    if meta is not None:
        (out / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    return out


def read_config(path: str | Path) -> ModelConfig:
    wp = weights_path(path)
    if not wp.is_file():
        raise FileNotFoundError(2, "no checkpoint", str(wp))
    with _readable(wp), safe_open(str(wp), framework="pt") as f:
        meta = f.metadata() or {}
    if "config" in meta:
        return ModelConfig.from_json(meta["config"])
    cfg_file = wp.parent / CONFIG
    if not cfg_file.is_file():
        raise ValueError(f"{wp}: no config in its metadata and no {CONFIG} beside it")
    return ModelConfig.from_json(cfg_file.read_text())


def with_collision_check(cfg: ModelConfig, on: bool | None) -> ModelConfig:
    """``cfg`` with ``planner.collision_check`` set to ``on`` (unchanged for None)."""
    if on is None:
        return cfg
    return dataclasses.replace(cfg, planner=dataclasses.replace(cfg.planner, collision_check=bool(on)))


def load_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    wp = weights_path(path)
    out = {}
    with _readable(wp), safe_open(str(wp), framework="pt") as f:
        for k in f.keys():
            out[k] = f.get_tensor(k)
    return out


@contextmanager
def _readable(wp: Path):
    """A file safetensors cannot read (truncated, not safetensors) -> one-line ValueError."""
    try:
        yield
    except OSError:
        raise
    except Exception as exc:  # safetensors' SafetensorError, or torch on a bad dtype/shape
        reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
        raise ValueError(f"{wp}: not a readable checkpoint ({reason}); truncated or "
                         "damaged?") from None


def verify_weights(path: str | Path) -> tuple[str, bool]:
    """(sha256 of the weights file, whether a stored digest vouched for it).

    Raises ``ValueError`` in one line if ``model.safetensors.sha256`` sits beside the weights
    and names another hash (a flipped byte, a truncated or half-saved file).
    """
    wp = weights_path(path)
    digest = weights_hash(wp)
    stored = wp.with_name(wp.name + ".sha256")
    if not stored.is_file():
        return digest, False
    want = (stored.read_text().split() or [""])[0].lower()
    if want != digest:
        raise ValueError(f"{wp}: sha256 {digest[:12]}... does not match {stored.name} "
                         f"({want[:12]}...): the weights were edited, truncated or not saved "
                         "completely")
    return digest, True


def checkpoint_stage(path: str | Path) -> int | None:
    """The training stage (1, 2, 3) a checkpoint was saved at: from the weights' metadata,
    else the trainer's ``meta.json`` beside them, else 1 if it holds a base planner; ``None``
    when nothing records it."""
    wp = weights_path(path)
    if not wp.is_file():
        raise FileNotFoundError(2, "no checkpoint", str(wp))
    with _readable(wp), safe_open(str(wp), framework="pt") as f:
        meta = f.metadata() or {}
        has_base = any(k.startswith("base_planner.") for k in f.keys())
    stage = meta.get("stage")
    if stage is None and (wp.parent / META).is_file():
        stage = json.loads((wp.parent / META).read_text()).get("stage")
    if stage is None:
        return 1 if has_base else None
    stage = int(stage)
    if stage not in STAGE_NAMES or (stage == 1) != has_base:
        raise ValueError(f"{wp}: records stage {stage} but {'holds a' if has_base else 'has no'} base planner")
    return stage


def load_model(path: str | Path, device: str = "cpu", stages=(3,), collision_check: bool | None = None):
    """The model of a checkpoint, in eval mode.

    ``stages``: the training stages accepted (default 3 only); any other raises
    :class:`CheckpointStageError`, as does a checkpoint that records no stage. A stage-3 or
    (accepted) stage-2 checkpoint loads as the mixture, router on (``model.stage`` 3; a
    stage-2 router is untrained); a stage-1 one as its single base planner (``model.stage``
    1). ``model.checkpoint_stage`` says which stage the weights come from.
    ``collision_check``: turn the inference-time plan check on or off (None: as the checkpoint's
    config says; docs/ARCHITECTURE.md, "Collision-aware plan check")."""
    from prismad.model.prismad import PrismAD

    stages = tuple(int(s) for s in stages)
    if weights_path(path).is_file():
        verify_weights(path)
    stage = checkpoint_stage(path)
    if stage not in stages:
        wanted = " or ".join(STAGE_NAMES[s].split(" ")[0] for s in stages)
        what = "records no training stage" if stage is None else f"is a {STAGE_NAMES[stage]} checkpoint"
        hint = ""
        if stage == 2 and 2 not in stages:
            hint = "; train stage 3 from it, or accept its untrained router explicitly (--allow-untrained-router)"
        elif stage == 1:
            hint = "; train stages 2-3 from it (--init), or use it as the stage-1 baseline (--stage1)"
        elif stage is None:
            hint = f" (no 'stage' in its metadata or a {META} beside it)"
        raise CheckpointStageError(f"{weights_path(path)} {what}, not {wanted}{hint}")
    cfg = with_collision_check(read_config(path), collision_check)
    model = PrismAD(cfg, with_base_planner=stage == 1)
    sd = load_state_dict(path)
    try:
        missing, unexpected = model.load_state_dict(sd, strict=False)
    except RuntimeError as exc:  # a tensor of the wrong shape
        raise ValueError(f"checkpoint does not match its config: "
                         f"{str(exc).strip().splitlines()[-1][:200]}") from None
    if missing or unexpected:
        raise ValueError(f"checkpoint does not match its config: missing {missing[:5]}, "
                         f"unexpected {unexpected[:5]}")
    if stage == 1:
        model.set_stage(1)
    model.checkpoint_stage = stage
    return model.to(device).eval()


def weights_hash(path: str | Path) -> str:
    """sha256 of the weights file (model id and ONNX metadata use it)."""
    h = hashlib.sha256()
    with open(weights_path(path), "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
