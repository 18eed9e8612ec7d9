"""Checkpoints record their training stage; ``load_model`` serves only what it was asked for."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import save_file

from prismad.checkpoint import (
    CheckpointStageError,
    checkpoint_stage,
    load_model,
    load_state_dict,
    save_checkpoint,
    weights_path,
)
from prismad.cli import main
from prismad.model.prismad import PrismAD
from prismad.planner import TorchPlanner


def _saved(xs_cfg, path, stage, seed=0):
    torch.manual_seed(seed)
    model = PrismAD(xs_cfg, with_base_planner=stage == 1)
    model.set_stage(stage)
    save_checkpoint(model.eval(), path)
    return model


@pytest.fixture(scope="module")
def ckpts(xs_cfg, tmp_path_factory):
    root = tmp_path_factory.mktemp("stages")
    models = {s: _saved(xs_cfg, root / f"stage{s}", s, seed=s) for s in (1, 2, 3)}
    return root, models


def test_the_stage_is_recorded_in_the_weights(ckpts):
    root, _ = ckpts
    assert [checkpoint_stage(root / f"stage{s}") for s in (1, 2, 3)] == [1, 2, 3]
    # the weights file alone says it too (no meta.json beside it here)
    assert not (root / "stage2" / "meta.json").exists()
    assert checkpoint_stage(weights_path(root / "stage2")) == 2


def test_only_stage3_loads_by_default(ckpts):
    root, models = ckpts
    model = load_model(root / "stage3")
    assert model.stage == 3 and model.checkpoint_stage == 3
    with pytest.raises(CheckpointStageError, match="stage-2 .*router never trained.*--allow-untrained-router"):
        load_model(root / "stage2")
    with pytest.raises(CheckpointStageError, match="stage-1 .*base planner"):
        load_model(root / "stage1")
    with pytest.raises(CheckpointStageError, match="stage-3 checkpoint, not stage-1"):
        load_model(root / "stage3", stages=(1,))
    # serving and the benchmarks load through TorchPlanner.from_checkpoint: the same refusal
    with pytest.raises(CheckpointStageError):
        TorchPlanner.from_checkpoint(root / "stage2")


def test_accepted_stages_load_as_what_they_are(ckpts):
    root, models = ckpts
    two = load_model(root / "stage2", stages=(2, 3))
    assert two.stage == 3 and two.checkpoint_stage == 2  # the mixture, with the untrained router
    assert torch.equal(two.router.logits[0].weight, models[2].router.logits[0].weight)
    one = load_model(root / "stage1", stages=(1,))
    assert one.stage == 1 and one.checkpoint_stage == 1 and one.base_planner is not None
    assert not one.training
    for loaded, saved in ((one, models[1]), (two, models[2])):
        a, b = loaded.state_dict(), saved.state_dict()
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # saving a model loaded from a stage-2 checkpoint keeps its stage (no laundering into 3)
    save_checkpoint(two, root / "resaved")
    assert checkpoint_stage(root / "resaved") == 2


def test_stage_from_meta_json_and_unrecorded(ckpts, tmp_path):
    root, _ = ckpts
    sd = load_state_dict(root / "stage2")
    cfg_json = (root / "stage2" / "config.json").read_text()
    old = tmp_path / "old"  # a checkpoint from before the stage was stored in the weights
    old.mkdir()
    save_file(sd, str(old / "model.safetensors"), metadata={"config": cfg_json, "format": "prismad"})
    assert checkpoint_stage(old) is None
    with pytest.raises(CheckpointStageError, match="records no training stage"):
        load_model(old)
    (old / "meta.json").write_text(json.dumps({"stage": 2, "step": 5}))
    assert checkpoint_stage(old) == 2
    with pytest.raises(CheckpointStageError, match="stage-2"):
        load_model(old)
    (old / "meta.json").write_text(json.dumps({"stage": 1}))
    with pytest.raises(ValueError, match="records stage 1 but has no base planner"):
        checkpoint_stage(old)


def test_cli_refuses_a_stage2_checkpoint_in_one_line(ckpts, tmp_path, capsys):
    root, _ = ckpts
    rc = main(["eval", "--checkpoint", str(root / "stage2"), "--data", f"synthetic:{tmp_path}",
               "--num-scenes", "1"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("prismad eval: error:") and "\n" not in err
    assert "stage-2" in err and "--allow-untrained-router" in err
    assert not any(tmp_path.iterdir())  # refused before any data was generated


SHIPPED = {  # checkpoint -> (planner kind, use_ego_status)
    "checkpoints/tiny/stage3": ("anchor", True),
    "checkpoints/tiny_no_ego_status/stage3": ("anchor", False),
    "checkpoints/tiny_diffusion/stage3": ("diffusion", True),
}


@pytest.mark.parametrize("path", sorted(SHIPPED))
def test_shipped_checkpoints_load_as_the_mixtures_they_say(path):
    """Each shipped model is a stage-3 mixture of its config's planner kind, and plans the
    same frame the same way twice (the diffusion noise is seeded per frame)."""
    from pathlib import Path

    from tests.conftest import make_inputs

    if not Path(path).is_dir():
        pytest.skip(f"{path} is not in this checkout")
    model = load_model(path)
    kind, ego = SHIPPED[path]
    assert model.checkpoint_stage == 3 and model.stage == 3
    assert model.cfg.planner.kind == kind and model.cfg.use_ego_status is ego
    inputs = make_inputs(model.cfg, 2, seed=5)
    with torch.no_grad():
        a = model(inputs, model.initial_state(2))[0]["plan"]
        b = model(inputs, model.initial_state(2))[0]["plan"]
    assert torch.isfinite(a).all() and torch.equal(a, b)
