"""``prismad eval`` end to end on the extra-small model: every table, the plots, the JSON."""

from __future__ import annotations

import json

import pytest

from prismad.cli import main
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
    return out


def test_eval_writes_every_table(xs_run, tmp_path, capsys):
    cache = tmp_path / "cache"
    js = tmp_path / "eval.json"
    rc = main(["eval", "--checkpoint", str(xs_run / "stage3"), "--data", f"synthetic:{cache}",
               "--split", "val", "--num-scenes", "1", "--baselines", "--train-scenes", "1",
               "--ablations", "--gating-checkpoint", str(xs_run / "stage3"), "--plot", str(tmp_path / "png"),
               "--json", str(js)])
    assert rc == 0
    res = json.loads(js.read_text())
    assert res["frames"] == 40
    for key in ("prismad", "constant_velocity", "blind", "stage1_single_planner"):
        assert res[key]["all"]["num_samples"] > 0, key
    assert 0.0 <= res["perception"]["detection"]["map"] <= 1.0
    assert 0.0 <= res["perception"]["map"]["map"] <= 1.0
    ab = res["ablations"]
    assert [r["experts"] for r in ab["experts"]][0] == ["interaction"]
    assert len(ab["fusion"]) == 3 and [r["top_k"] for r in ab["top_k"]] == [1, 2, 3]
    assert ab["top_k"][0]["experts_executed_per_frame"] == 1.0
    assert len(res["plots"]) >= 1 and all(p.endswith(".png") for p in res["plots"])
    md = js.with_suffix(".md").read_text()
    assert "Ablation: top-K" in md and "Perception quality" in md
    assert "PrismAD" in capsys.readouterr().out


def test_eval_errors_are_one_line(xs_run, tmp_path, capsys):
    assert main(["eval", "--checkpoint", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("prismad eval: error:") and "\n" not in err
    rc = main(["eval", "--checkpoint", str(xs_run / "stage3"), "--data", f"synthetic:{tmp_path / 'c'}",
               "--num-scenes", "1", "--experts", "geometry,nope"])
    assert rc == 2 and "nope" in capsys.readouterr().err
