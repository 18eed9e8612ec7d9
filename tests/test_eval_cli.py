"""``prismad eval`` end to end on the extra-small model: every table, the plots, the JSON."""

from __future__ import annotations

import json

import pytest
import torch

from prismad.checkpoint import load_model, save_checkpoint
from prismad.cli import main
from prismad.commands.eval import markdown
from prismad.config import get_config
from prismad.data.dataset import WorldDataset
from prismad.train.trainer import StageConfig, Trainer


@pytest.fixture(scope="module")
def xs_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    cfg = get_config("xs")
    data = WorldDataset("train", 1, cfg.image_height, cfg.image_width)
    for stage in (1, 2, 3):
        sc = StageConfig(stage=stage, epochs=1, lanes=2, max_steps=2)
        Trainer(cfg, data, out, sc, init_from=out / f"stage{stage - 1}" if stage > 1 else None,
                progress=False).fit()
    # a second stage-3 checkpoint for the fusion table's "gating" row: the same experts, a
    # router that all but ignores geometry and intent (so its row must differ)
    gating = load_model(out / "stage3")
    with torch.no_grad():
        last = gating.router.logits[-1]
        last.weight.zero_()
        last.bias.copy_(torch.tensor([0.0, -30.0, -30.0, 0.0, -30.0, -30.0]))
    save_checkpoint(gating, out / "gating")
    return out


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


def test_eval_writes_every_table(xs_run, cache, tmp_path, capsys):
    js = tmp_path / "eval.json"
    rc = main(["eval", "--checkpoint", str(xs_run / "stage3"), "--data", f"synthetic:{cache}",
               "--split", "val", "--num-scenes", "1", "--baselines", "--train-scenes", "1",
               "--ablations", "--gating-checkpoint", str(xs_run / "gating"), "--plot", str(tmp_path / "png"),
               "--json", str(js)])
    assert rc == 0
    res = json.loads(js.read_text())
    assert res["frames"] == 40
    assert res["checkpoint_stage"] == 3 and res["untrained_router"] is False
    for key in ("prismad", "constant_velocity", "blind", "stage1_single_planner"):
        assert res[key]["all"]["num_samples"] > 0, key
    assert 0.0 <= res["perception"]["detection"]["map"] <= 1.0
    assert 0.0 <= res["perception"]["map"]["map"] <= 1.0
    ab = res["ablations"]
    assert [r["experts"] for r in ab["experts"]][0] == ["interaction"]
    assert len(ab["fusion"]) == 3 and [r["top_k"] for r in ab["top_k"]] == [1, 2, 3]
    assert ab["top_k"][0]["experts_executed_per_frame"] == 1.0
    # the fusion rows: "router" is the evaluated model at top-3 (the main table), "gating" the
    # other checkpoint, scored here on its own
    uniform, router, gating = ab["fusion"]
    assert gating["fusion"].startswith("gating")
    keys = ("l2_avg", "l2_3s", "collision_avg")
    assert {k: router[k] for k in keys} == {k: res["prismad"]["all"][k] for k in keys}
    from prismad.commands.data_access import open_split
    from prismad.eval.evaluate import collect, ground_truth, score

    data = open_split(f"synthetic:{cache}", "val", get_config("xs"), 1)
    rec = collect(load_model(xs_run / "gating"), data, top_k=3, progress=False)
    alone = score(rec["plan"], ground_truth(data, rec["index"]))
    assert {k: gating[k] for k in keys} == {k: alone[k] for k in keys}
    assert gating["l2_avg"] != router["l2_avg"]
    assert len(res["plots"]) >= 1 and all(p.endswith(".png") for p in res["plots"])
    md = js.with_suffix(".md").read_text()
    assert "Ablation: top-K" in md and "Perception quality" in md and "untrained router" not in md
    assert "PrismAD" in capsys.readouterr().out


def test_eval_of_a_stage2_checkpoint_needs_the_flag_and_says_so(xs_run, cache, tmp_path, capsys):
    args = ["eval", "--checkpoint", str(xs_run / "stage2"), "--data", f"synthetic:{cache}",
            "--num-scenes", "1", "--json", str(tmp_path / "e.json")]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "stage-2" in err and "--allow-untrained-router" in err
    assert not (tmp_path / "e.json").exists()
    assert main(args + ["--allow-untrained-router"]) == 0
    res = json.loads((tmp_path / "e.json").read_text())
    assert res["checkpoint_stage"] == 2 and res["untrained_router"] is True
    assert "untrained router" in capsys.readouterr().out


def test_eval_with_the_collision_check_says_so(xs_run, cache, tmp_path, capsys):
    out = tmp_path / "c.json"
    args = ["eval", "--checkpoint", str(xs_run / "stage3"), "--data", f"synthetic:{cache}",
            "--num-scenes", "1", "--json", str(out)]
    assert main(args) == 0
    plain = json.loads(out.read_text())
    assert plain["collision_check"] is False and "velocity" in plain["perception"]
    capsys.readouterr()
    assert main(args + ["--collision-check"]) == 0
    checked = json.loads(out.read_text())
    assert checked["collision_check"] is True
    assert "collision-aware plan check" in capsys.readouterr().out
    # the same weights and perception: only the plans may differ
    assert checked["perception"] == plain["perception"]


def test_eval_errors_are_one_line(xs_run, tmp_path, capsys):
    assert main(["eval", "--checkpoint", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("prismad eval: error:") and "\n" not in err
    rc = main(["eval", "--checkpoint", str(xs_run / "stage3"), "--data", f"synthetic:{tmp_path / 'c'}",
               "--num-scenes", "1", "--experts", "geometry,nope"])
    assert rc == 2 and "nope" in capsys.readouterr().err


def test_markdown_velocity_row_gives_each_class_its_match_count():
    det = {"range_m": 40, "map": 0.05, "thresholds_m": [0.5, 1, 2, 4], "per_class": {"car": {"ap": 0.25}}}
    mp = {"map": 0.25, "thresholds_m": [0.5, 1, 1.5], "per_class": {"divider": {"ap": 0.42}}}
    vel = {"mave": 4.9, "threshold_m": 2.0, "min_score": 0.3, "moving_matches": 10,
           "moving_pred_speed": 0.29, "moving_gt_speed": 4.7,
           "per_class": {"car": {"ave": 1.92, "matches": 4309}, "bus": {"ave": 7.95, "matches": 3}}}
    md = markdown({"split": "val", "top_k": 2, "perception": {"detection": det, "map": mp, "velocity": vel}})
    assert "car 1.92 (4309) / bus 7.95 (3)" in md
    assert "predicted speed 0.29 against 4.70 m/s" in md
    carried = {"moving_matches": 3, "moving_pred_speed": 0.1, "moving_gt_speed": 3.0}
    new = {"moving_matches": 7, "moving_pred_speed": 0.37, "moving_gt_speed": 5.43}
    md = markdown({"split": "val", "top_k": 2, "perception": {"detection": det, "map": mp, "velocity": {
        **vel, "carried": carried, "new": new}}})
    assert "carried instances 3 (0.10 against 3.00), new instances 7 (0.37 against 5.43)" in md
