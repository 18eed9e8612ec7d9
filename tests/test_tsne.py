"""``prismad eval --tsne``: the experts' ego tokens, their t-SNE figure and silhouette scores."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from prismad.checkpoint import save_checkpoint
from prismad.cli import main
from prismad.config import EXPERT_NAMES
from prismad.eval.tsne import SCENARIOS, expert_tsne, scenario_types

pytest.importorskip("sklearn", reason="the tsne extra")


def test_silhouette_measures_the_separation():
    rng = np.random.default_rng(0)
    n, d = 120, 16
    centres = np.eye(3, d) * 30.0
    apart = centres[:, None] + rng.normal(size=(3, n, d))  # three far-apart clusters
    mixed = rng.normal(size=(3, n, d))  # one cloud
    scen = np.zeros(n, np.int64)
    scen[: n // 2] = 1
    a = expert_tsne(apart, scen, max_frames=80, perplexity=20)
    b = expert_tsne(mixed, scen, max_frames=80, perplexity=20)
    assert a["frames"] == 80 and a["points"] == 240 and a["embedding"].shape == (240, 2)
    for name in EXPERT_NAMES:
        assert a["silhouette"]["tokens"][name] > 0.8
        assert abs(b["silhouette"]["tokens"][name]) < 0.1
    assert a["silhouette"]["embedding"]["all"] > 0.5 > b["silhouette"]["embedding"]["all"]
    assert set(a["scenario_silhouette_tokens"]) == set(EXPERT_NAMES)


def test_scenario_types_take_the_first_that_applies():
    gt = {"command": np.array([2, 0, 1, 2, 0]), "must_slow": np.array([0, 1, 0, 1, 0], bool),
          "hazard": np.array([0, 0, 0, 1, 1], bool)}
    names = [SCENARIOS[k] for k in scenario_types(gt)]
    assert names == ["other", "must-slow", "turning", "hazard", "hazard"]


def test_eval_tsne_writes_the_figure_and_the_scores(xs_model, tmp_path, capsys):
    ckpt = save_checkpoint(xs_model, tmp_path / "ckpt")
    png, js = tmp_path / "tsne.png", tmp_path / "eval.json"
    rc = main(["eval", "--checkpoint", str(ckpt), "--data", f"synthetic:{tmp_path / 'cache'}",
               "--split", "val", "--num-scenes", "1", "--tsne", str(png), "--tsne-frames", "30",
               "--json", str(js)])
    assert rc == 0
    res = json.loads(js.read_text())["tsne"]
    assert res["path"] == str(png) and res["frames"] == 30 and res["points"] == 90
    for space in ("tokens", "embedding"):
        sil = res["silhouette"][space]
        assert set(sil) == {*EXPERT_NAMES, "all"}
        assert all(-1.0 <= v <= 1.0 for v in sil.values())
    assert sum(res["scenario_frames"].values()) == 30
    pic = cv2.imread(str(png))
    assert pic is not None and pic.shape[1] > pic.shape[0] and pic.std() > 5
    out = capsys.readouterr().out
    assert "t-SNE of the experts' ego tokens" in out
    assert "t-SNE" in js.with_suffix(".md").read_text()
