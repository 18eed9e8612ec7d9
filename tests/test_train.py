"""Training mechanics: lanes, overfitting one batch, exact resume, torchrun with 2 processes."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from prismad.config import TRAIN_PRESETS, get_config, get_train_config
from prismad.data.dataset import WorldDataset
from prismad.model.prismad import PrismAD
from prismad.sequences import collate, lane_schedule
from prismad.train.losses import weighted_total
from prismad.train.trainer import StageConfig, Trainer, stage_losses

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def xs_train_set():
    cfg = get_config("xs")
    return WorldDataset("train", 2, cfg.image_height, cfg.image_width, keep_scenes=2)


def test_lane_schedule_keeps_scene_order_and_splits_ranks():
    scenes = [[0, 1, 2], [3, 4], [5, 6, 7, 8]]
    steps = lane_schedule(scenes, lanes=2, seed=0, epoch=0, shuffle=False)
    lane0 = [s.index for step in steps for s in step if s.lane == 0]
    lane1 = [s.index for step in steps for s in step if s.lane == 1]
    assert lane0 == [0, 1, 2] and lane1 == [3, 4, 5, 6, 7, 8]  # a free lane takes the next scene
    firsts = [s.index for step in steps for s in step if s.first]
    assert sorted(firsts) == [0, 3, 5]
    r0 = lane_schedule(scenes, 1, 0, 0, rank=0, world=2, shuffle=False)
    r1 = lane_schedule(scenes, 1, 0, 0, rank=1, world=2, shuffle=False)
    assert len(r0) == len(r1)  # ranks stay in step
    assert not {s.index for st in r0 for s in st} & {s.index for st in r1 for s in st}


def test_model_overfits_one_batch(xs_train_set):
    torch.manual_seed(0)
    cfg = get_config("xs")
    model = PrismAD(cfg, with_base_planner=True)
    model.set_stage(1)
    model.train()
    batch = collate([xs_train_set[i] for i in (5, 45)])
    inputs = {k: batch[k] for k in ("images", "ego2img", "command", "ego_status", "ego2world", "dt")}
    inputs["top_k"] = torch.full((2,), 3)
    inputs["expert_mask"] = torch.ones(2, 3, dtype=torch.bool)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=2e-3)
    losses, plan = [], []
    for _ in range(50):
        out, _, aux = model(inputs, model.initial_state(2))
        terms = stage_losses(model, out, aux, batch, 1)
        loss = weighted_total(terms)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        plan.append(float(terms["base/plan_reg"].detach()))
    # measured: total 36 -> ~18 (x0.5), plan L1 1.6 -> ~0.2 (x0.12) in 50 steps
    assert losses[-1] < 0.6 * losses[0], losses[::10]
    assert plan[-1] < 0.3 * plan[0], plan[::10]


def _weights(model):
    return {k: v.clone() for k, v in model.state_dict().items()}


def test_resume_gives_the_same_steps_as_an_uninterrupted_run(xs_train_set, tmp_path):
    cfg = get_config("xs")
    sc = dict(stage=1, epochs=1, lanes=2, lr=1e-3, warmup_steps=2, checkpoint_every=1000)
    full = Trainer(cfg, xs_train_set, tmp_path / "full", StageConfig(**sc, max_steps=6), progress=False)
    full.fit()
    cut = Trainer(cfg, xs_train_set, tmp_path / "cut", StageConfig(**sc, max_steps=3), progress=False)
    cut.fit()
    resumed = Trainer(cfg, xs_train_set, tmp_path / "cut", StageConfig(**sc, max_steps=6), progress=False)
    assert resumed.try_resume() and resumed.step == 3
    resumed.fit()
    a, b = _weights(full.model), _weights(resumed.model)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    # and the state carried in the lanes is the same too
    for k, v in full.lane_state.items():
        assert torch.equal(v, resumed.lane_state[k]), k


def test_stage_chain_and_stage3_freezes(xs_train_set, tmp_path):
    cfg = get_config("xs")
    t1 = Trainer(cfg, xs_train_set, tmp_path, StageConfig(stage=1, epochs=1, lanes=2, max_steps=2), progress=False,
                 train_config=get_train_config("xs"))
    t1.fit()
    import json

    assert json.loads((tmp_path / "stage1" / "meta.json").read_text())["train_config"] == {
        "name": "xs", "lr": 1e-3, "epochs": [3, 1, 1], "lanes": 32}
    t2 = Trainer(cfg, xs_train_set, tmp_path, StageConfig(stage=2, epochs=1, lanes=2, max_steps=2),
                 init_from=tmp_path / "stage1", progress=False)
    for e in t2.model.experts:  # stage 2 starts from the base planner
        assert torch.equal(e.plan_reg[-1].weight, t1.model.base_planner.plan_reg[-1].weight)
    t2.fit()
    t3 = Trainer(cfg, xs_train_set, tmp_path, StageConfig(stage=3, epochs=1, lanes=2, max_steps=2),
                 init_from=tmp_path / "stage2", progress=False)
    before = {k: v.clone() for k, v in t3.model.state_dict().items()}
    t3.fit()
    after = t3.model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("router.") for k in changed), sorted(changed)[:5]
    with pytest.raises(ValueError, match="previous stage"):
        Trainer(cfg, xs_train_set, tmp_path, StageConfig(stage=2), progress=False)


def test_a_config_file_names_its_training_preset(tmp_path):
    import argparse

    from prismad.commands import train as train_cmd

    tiny = TRAIN_PRESETS["tiny"]
    assert (tiny.lr, tiny.epochs, tiny.lanes) == (1e-3, (3, 1, 1), 32)
    # the paper-protocol and diffusion variants of tiny train on tiny's schedule, not the paper's
    for name in ("tiny_no_ego_status.json", "tiny_diffusion.json"):
        tc = get_train_config(ROOT / "configs" / name)
        assert (tc.name, tc.lr, tc.epochs, tc.lanes) == ("tiny", tiny.lr, tiny.epochs, tiny.lanes), name
    assert get_train_config("paper").lr == 1e-4
    assert get_train_config(ROOT / "configs" / "paper_diffusion.json").lr == 1e-4
    # a config saved from a preset (a checkpoint's config.json) keeps that preset's schedule
    saved = tmp_path / "config.json"
    saved.write_text(get_config("xs").to_json())
    assert get_train_config(saved).name == "xs"
    # `prismad train`: the preset unless a flag says otherwise
    parser = argparse.ArgumentParser()
    train_cmd.register(parser.add_subparsers())
    base = ["train", "--config", str(ROOT / "configs" / "tiny_no_ego_status.json"), "--out", str(tmp_path)]
    assert train_cmd.train_config(parser.parse_args(base)) == tiny
    tc = train_cmd.train_config(parser.parse_args(base + ["--lr", "5e-4", "--epochs", "2", "--lanes", "4"]))
    assert (tc.name, tc.lr, tc.epochs, tc.lanes) == ("tiny", 5e-4, (2, 2, 2), 4)


def test_plan_modes_flag_overrides_only_the_planners_modes(tmp_path, capsys):
    import argparse
    import dataclasses

    from prismad.cli import main
    from prismad.commands import train as train_cmd

    parser = argparse.ArgumentParser()
    train_cmd.register(parser.add_subparsers())
    base = ["train", "--config", "tiny", "--out", str(tmp_path)]
    tiny = get_config("tiny")
    assert train_cmd.model_config(parser.parse_args(base)) == tiny
    six = train_cmd.model_config(parser.parse_args(base + ["--plan-modes", "6"]))
    assert six.planner.plan_modes == 6 and tiny.planner.plan_modes == 1
    assert six == dataclasses.replace(tiny, planner=dataclasses.replace(tiny.planner, plan_modes=6))
    assert PrismAD(six).plan_anchors.shape[1] == 6
    assert main(base + ["--plan-modes", "0"]) == 2
    err = capsys.readouterr().err
    assert "--plan-modes" in err and "Traceback" not in err


def test_torchrun_two_processes(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--standalone",
           "-m", "prismad.cli", "train", "--config", "xs", "--data", f"synthetic:{tmp_path / 'cache'}",
           "--num-scenes", "2", "--stage", "1", "--lanes", "1", "--epochs", "1", "--max-steps", "3",
           "--out", str(tmp_path / "run"), "--json", str(tmp_path / "report.json")]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "run" / "stage1" / "model.safetensors").is_file()
    import json

    report = json.loads((tmp_path / "report.json").read_text())
    assert report["stages"][0]["steps"] == 3


def test_track_matching_carries_gt_ids_through_the_bank_and_resumes_them(xs_train_set, tmp_path):
    cfg = get_config("xs")
    sc = dict(stage=1, epochs=1, lanes=2, lr=1e-3, warmup_steps=2, checkpoint_every=1000, track_match=True)
    full = Trainer(cfg, xs_train_set, tmp_path / "full", StageConfig(**sc, max_steps=4), progress=False)
    full.fit()
    ids = full.track_ids
    assert ids.shape == (2, cfg.detection.num_temporal) and int((ids >= 0).sum()) > 0
    known = {int(i) for n in range(len(xs_train_set)) for i in xs_train_set[n]["gt_instance_ids"] if i >= 0}
    assert {int(i) for i in ids.flatten() if i >= 0} <= known
    cut = Trainer(cfg, xs_train_set, tmp_path / "cut", StageConfig(**sc, max_steps=2), progress=False)
    cut.fit()
    resumed = Trainer(cfg, xs_train_set, tmp_path / "cut", StageConfig(**sc, max_steps=4), progress=False)
    assert resumed.try_resume() and torch.equal(resumed.track_ids, cut.track_ids)
    resumed.fit()
    assert torch.equal(resumed.track_ids, full.track_ids)
    a, b = _weights(full.model), _weights(resumed.model)
    for k in a:
        assert torch.equal(a[k], b[k]), k
