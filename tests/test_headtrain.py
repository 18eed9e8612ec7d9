"""Planner training on cached perception (``--freeze-perception``): exact, and it trains only
what it should."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from prismad.checkpoint import load_state_dict
from prismad.config import get_config
from prismad.data.dataset import WorldDataset
from prismad.eval.evaluate import collect
from prismad.model.prismad import PrismAD
from prismad.train.headtrain import (
    HeadTrainer,
    cache_perception,
    head_plans,
    head_terms,
    load_or_build_cache,
    perception_hash,
)
from prismad.sequences import collate, model_inputs
from prismad.train.trainer import StageConfig, Trainer, stage_losses


@pytest.fixture(scope="module")
def xs_set():
    cfg = get_config("xs")
    return WorldDataset("train", 2, cfg.image_height, cfg.image_width, keep_scenes=2)


@pytest.fixture(scope="module")
def stage1_ckpt(xs_set, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    Trainer(get_config("xs"), xs_set, out, StageConfig(stage=1, epochs=1, lanes=2, max_steps=2),
            progress=False).fit()
    return out / "stage1"


def _stage3_model(seed: int = 0) -> PrismAD:
    torch.manual_seed(seed)
    model = PrismAD(get_config("xs")).eval()
    with torch.no_grad():  # routing that differs between frames
        for p in model.router.logits.parameters():
            p.mul_(8.0)
    return model


def test_cached_head_gives_the_full_models_plans(xs_set):
    """Cached perception + the planning step == the full model run in sequence (state carried)."""
    model = _stage3_model()
    cache = cache_perception(model, xs_set, lanes=2, progress=False)
    assert len(cache["command"]) == len(xs_set)
    for k in (1, 3):
        full = collect(model, xs_set, top_k=k, lanes=3, progress=False)  # another lane count too
        head = head_plans(model, cache, top_k=k, batch_size=7)
        np.testing.assert_allclose(head, full["plan"], atol=1e-5, rtol=0)


def test_head_loss_equals_the_full_models_planner_loss(xs_set, stage1_ckpt):
    """The stage-2 planner terms from the cache equal those of the full forward pass."""
    trainer = Trainer(get_config("xs"), xs_set, stage1_ckpt.parent, StageConfig(stage=2, lanes=2),
                      init_from=stage1_ckpt, progress=False)
    model = trainer.model.eval()  # eval: no router noise; nothing else differs in train mode
    cache = cache_perception(model, xs_set, lanes=2, progress=False)
    first = [xs_set.scene_frames[0][0], xs_set.scene_frames[1][0]]  # state reset: as a lane sees them
    batch = collate([xs_set[i] for i in first])
    st = model.initial_state(2)
    with torch.no_grad():
        out, _, aux = model(model_inputs(batch, 3), st)
        full = stage_losses(model, out, aux, batch, 2)
        frames = {k: v[torch.tensor(first)] for k, v in cache.items()}
        head = head_terms(model, frames, stage=2, top_k=3)
    assert set(head) == {k for k in full if "/" in k}
    for k, v in head.items():
        assert torch.allclose(v, full[k], atol=1e-5), (k, float(v), float(full[k]))


@pytest.mark.parametrize("stage", [1, 2])
def test_head_training_changes_only_the_planners(xs_set, stage1_ckpt, tmp_path, stage):
    sc = StageConfig(stage=stage, epochs=4, lr=3e-3, warmup_steps=1, freeze_perception=True)
    trainer = HeadTrainer(get_config("xs"), xs_set, tmp_path, sc, init_from=stage1_ckpt,
                          batch_size=16, cache_root=tmp_path / "pc", progress=False)
    before = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    h0 = perception_hash(trainer.model)
    report = trainer.fit()
    assert report["steps"] == 4 * (len(xs_set) // 16)
    after = trainer.model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    # stage 1 also trains the intent tokens' encoder (command, ego status: planner-side)
    prefix = ("base_planner.", "partition.intent.") if stage == 1 else ("experts.",)
    assert changed and all(k.startswith(prefix) for k in changed), sorted(changed)[:5]
    assert any(k.startswith("partition.intent.status_fc.") for k in changed) == (stage == 1)
    assert perception_hash(trainer.model) == h0  # so the cache stays valid
    saved = load_state_dict(tmp_path / f"stage{stage}")
    assert all(torch.equal(saved[k], after[k]) for k in changed)
    # the cache was written once and is found again for the same perception weights
    files = list((tmp_path / "pc").glob("perception-*.pt"))
    assert len(files) == 1
    again = load_or_build_cache(trainer.model, xs_set, tmp_path / "pc", progress=False)
    assert torch.equal(again["det_feature"], trainer.cache["det_feature"])


def test_two_builders_of_one_cache_do_not_collide(xs_set, tmp_path, monkeypatch):
    """Two trainings of the same perception building its cache at once (the recipe's two
    variants side by side): the second finishes while the first is still writing; both get
    the cache, and one file is left, with no temporary beside it."""
    import prismad.train.headtrain as ht

    model = _stage3_model()
    real_save, nested, calls = torch.save, [], []

    def save_while_another_finishes(obj, f, *args, **kwargs):
        real_save(obj, f, *args, **kwargs)
        calls.append(1)
        if len(calls) == 1:  # the other process builds, writes and renames in between
            nested.append(load_or_build_cache(model, xs_set, tmp_path, progress=False))

    monkeypatch.setattr(ht.torch, "save", save_while_another_finishes)
    first = load_or_build_cache(model, xs_set, tmp_path, progress=False)
    assert nested and torch.equal(first["det_feature"], nested[0]["det_feature"])
    assert [p.suffix for p in tmp_path.iterdir()] == [".pt"]


def test_head_trainer_refuses_unfrozen_stages(xs_set, stage1_ckpt, tmp_path):
    with pytest.raises(ValueError, match="frozen perception"):
        HeadTrainer(get_config("xs"), xs_set, tmp_path, StageConfig(stage=2), init_from=stage1_ckpt,
                    cache_root=tmp_path / "pc", progress=False)


def test_train_cli_freeze_perception(xs_set, stage1_ckpt, tmp_path, capsys):
    from prismad.cli import main

    data = f"synthetic:{tmp_path / 'data'}"
    base = ["train", "--config", "xs", "--data", data, "--num-scenes", "1", "--freeze-perception"]
    assert main(base + ["--stage", "1", "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err.strip()
    assert "give --init" in err and "\n" not in err
    rc = main(base + ["--stage", "2", "--init", str(stage1_ckpt), "--out", str(tmp_path / "b"),
                      "--epochs", "1", "--batch-size", "8", "--val-scenes", "1"])
    assert rc == 0
    assert (tmp_path / "b" / "stage2" / "model.safetensors").is_file()
    # the perception cache sits beside the dataset's cache
    assert list((tmp_path / "data").rglob("perception-*.pt"))


def test_head_training_resumes_exactly(xs_set, stage1_ckpt, tmp_path):
    def trainer(out, max_steps):
        sc = StageConfig(stage=2, epochs=2, lr=2e-3, warmup_steps=1, freeze_perception=True,
                         max_steps=max_steps, checkpoint_every=1000)
        return HeadTrainer(get_config("xs"), xs_set, out, sc, init_from=stage1_ckpt, batch_size=16,
                           cache_root=tmp_path / "pc", progress=False)

    full = trainer(tmp_path / "full", 7)
    full.fit()  # 5 steps per epoch: the resumed run crosses an epoch boundary
    cut = trainer(tmp_path / "cut", 3)
    cut.fit()
    resumed = trainer(tmp_path / "cut", 7)
    assert resumed.try_resume() and resumed.step == 3
    resumed.fit()
    a, b = full.model.state_dict(), resumed.model.state_dict()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_stage1_head_takes_the_configs_planner_on_the_checkpoints_perception(xs_set, stage1_ckpt, tmp_path):
    """--config decides the planner side (no ego status, other plan modes) on a checkpoint's
    perception: the result has --config's settings, k-means plan anchors for its modes, and the
    checkpoint's perception weights bit for bit; a config whose perception differs is refused."""
    import json

    from prismad.checkpoint import read_config
    from prismad.cli import main

    cfg = get_config("xs").to_dict()
    cfg.update(name="xs_blindless", use_ego_status=False)
    cfg["planner"]["plan_modes"] = 2
    path = tmp_path / "xs_no_ego.json"
    path.write_text(json.dumps(cfg))
    data = f"synthetic:{tmp_path / 'data'}"
    base = ["train", "--data", data, "--num-scenes", "1", "--freeze-perception", "--stage", "1",
            "--init", str(stage1_ckpt), "--epochs", "1", "--batch-size", "8", "--max-steps", "1"]
    assert main(base + ["--config", str(path), "--out", str(tmp_path / "a")]) == 0
    got = read_config(tmp_path / "a" / "stage1")
    assert got.use_ego_status is False and got.planner.plan_modes == 2
    sd, init = load_state_dict(tmp_path / "a" / "stage1"), load_state_dict(stage1_ckpt)
    assert sd["plan_anchors"].shape[1] == 2 and torch.isfinite(sd["plan_anchors"]).all()
    assert not any("status_fc" in k for k in sd if k.startswith("partition."))
    for k, v in init.items():
        if k.startswith(("encoder.", "det_head.", "map_head.", "ego_encoder.")):
            assert torch.equal(sd[k], v), k
    cfg["neck"]["out_channels"] = 16
    path.write_text(json.dumps(cfg))
    assert main(base + ["--config", str(path), "--out", str(tmp_path / "b")]) == 2
