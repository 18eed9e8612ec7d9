"""Checkpoints: safetensors weights + a JSON config (never pickles).

A checkpoint is a directory holding ``model.safetensors`` and ``config.json`` (and, from
training, ``train_state.safetensors`` / ``meta.json``). The config JSON is also stored in the
safetensors metadata, so the weights file alone is self-describing.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from prismad.config import ModelConfig

WEIGHTS = "model.safetensors"
CONFIG = "config.json"


def weights_path(path: str | Path) -> Path:
    path = Path(path)
    return path / WEIGHTS if path.is_dir() else path


def save_checkpoint(model, out_dir: str | Path, meta: dict | None = None) -> Path:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    config_json = model.cfg.to_json()
    tmp = out / (WEIGHTS + ".tmp")
    save_file(state, str(tmp), metadata={"config": config_json, "format": "prismad"})
    tmp.replace(out / WEIGHTS)  # atomic: an interrupted save never leaves half a file
    (out / CONFIG).write_text(config_json + "\n")
    if meta is not None:
        (out / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    return out


def read_config(path: str | Path) -> ModelConfig:
    wp = weights_path(path)
    if not wp.is_file():
        raise FileNotFoundError(2, "no checkpoint", str(wp))
    with safe_open(str(wp), framework="pt") as f:
        meta = f.metadata() or {}
    if "config" in meta:
        return ModelConfig.from_json(meta["config"])
    cfg_file = wp.parent / CONFIG
    if not cfg_file.is_file():
        raise ValueError(f"{wp}: no config in its metadata and no {CONFIG} beside it")
    return ModelConfig.from_json(cfg_file.read_text())


def load_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    wp = weights_path(path)
    out = {}
    with safe_open(str(wp), framework="pt") as f:
        for k in f.keys():
            out[k] = f.get_tensor(k)
    return out


def load_model(path: str | Path, device: str = "cpu"):
    """The model of a checkpoint, in eval mode, router on (stage 3)."""
    from prismad.model.prismad import PrismAD

    cfg = read_config(path)
    model = PrismAD(cfg)
    sd = load_state_dict(path)
    missing, unexpected = model.load_state_dict(sd, strict=False)
    if missing or unexpected:
        raise ValueError(f"checkpoint does not match its config: missing {missing[:5]}, "
                         f"unexpected {unexpected[:5]}")
    return model.to(device).eval()


def weights_hash(path: str | Path) -> str:
    """sha256 of the weights file (model id and ONNX metadata use it)."""
    h = hashlib.sha256()
    with open(weights_path(path), "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
