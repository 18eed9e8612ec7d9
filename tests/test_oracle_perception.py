"""benchmarks/oracle_perception.py: the GT instances put into a perception cache."""

from __future__ import annotations

import math

import pytest
import torch

from benchmarks.oracle_perception import main, oracle_cache
from prismad.config import get_config
from prismad.model.prismad import PrismAD


def _box(x, y, vx=0.0):
    return torch.tensor([x, y, 0.8, math.log(4.5), math.log(1.9), math.log(1.6), 0.0, 1.0, vx, 0.0, 0.0])


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return PrismAD(get_config("xs")).eval()


def _cache(model, n=4, m=3):
    d = model.cfg.embed_dims
    c = model.cfg.num_det_classes
    p = model.cfg.map.num_points
    return {
        "det_anchor": torch.stack([_box(30, 30)] * n)[None].clone(),
        "det_logits": torch.zeros(1, n, c), "det_conf": torch.full((1, n), 0.5),
        "det_embed": torch.zeros(1, n, d), "det_feature": torch.randn(1, n, d),
        "det_assign": torch.tensor([[-1, 1, -1, -1]]),  # query 1 matched GT row 1
        "map_embed": torch.zeros(1, m, d), "map_conf": torch.full((1, m), 0.5),
        "map_feature": torch.randn(1, m, d),
    }, p


def test_gt_boxes_take_their_matched_query_or_a_free_one(model):
    cache, p = _cache(model)
    targets = {
        "gt_boxes": torch.stack([_box(10, 0, 5.0), _box(-5, 3), _box(20, 0), _box(0, 0)])[None],
        "gt_labels": torch.tensor([[0, 8, 1, -1]]),  # row 3: padding
        "gt_visible_px": torch.tensor([[50, 50, 0, 0]]),  # row 2 unobserved: not a target
        "gt_map_polylines": torch.zeros(1, 2, p, 2), "gt_map_labels": torch.tensor([[1, -1]]),
    }
    out = oracle_cache(model, cache, targets, det=True, map_=False)
    assert out["det_assign"].tolist() == [[0, 1, -1, -1]]  # row 1 kept its query, row 0 the first free one
    assert torch.equal(out["det_anchor"][0, 0], targets["gt_boxes"][0, 0])  # velocity 5 m/s included
    assert torch.equal(out["det_anchor"][0, 1], targets["gt_boxes"][0, 1])
    assert out["det_logits"][0, 0].argmax() == 0 and out["det_logits"][0, 1].argmax() == 8
    conf = out["det_conf"][0]
    assert conf[0] == pytest.approx(1 - 1e-3 * 10) and conf[1] == pytest.approx(1 - 1e-3 * math.hypot(5, 3))
    assert conf[2] == 0 and conf[3] == 0 and (out["det_logits"][0, 2:] < 0).all()
    assert torch.allclose(out["det_embed"], model.det_head.anchor_encoder(out["det_anchor"]))
    assert torch.equal(out["det_feature"], cache["det_feature"])  # the appearance stays perception's
    assert torch.equal(out["map_embed"], cache["map_embed"])  # map untouched without map_
    assert torch.equal(cache["det_conf"], torch.full((1, 4), 0.5))  # the input cache is not modified


def test_gt_polylines_fill_the_first_map_queries(model):
    cache, p = _cache(model)
    line = torch.stack([torch.linspace(2, 20, p), torch.full((p,), 3.0)], -1)
    targets = {"gt_map_polylines": torch.stack([line, line * 0])[None], "gt_map_labels": torch.tensor([[2, -1]])}
    out = oracle_cache(model, cache, targets, det=False, map_=True)
    assert out["map_conf"][0].tolist() == pytest.approx([1 - 1e-3 * math.hypot(2, 3), 0.0, 0.0])
    assert torch.allclose(out["map_embed"][0, 0], model.map_head.anchor_encoder(line.reshape(-1)))
    assert torch.equal(out["map_embed"][0, 1:], cache["map_embed"][0, 1:])
    assert torch.equal(out["det_anchor"], cache["det_anchor"])


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert main(["--checkpoint", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no checkpoint" in err[0]
    assert main(["--collision-weight", "-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--collision-weight" in err[0]


def test_fresh_planner_resets_the_planner_side_only():
    from benchmarks.oracle_perception import fresh_planner

    torch.manual_seed(3)
    m = PrismAD(get_config("xs"), with_base_planner=True)
    with torch.no_grad():
        for p in m.parameters():
            p.add_(1.0)
    before = {k: v.clone() for k, v in m.state_dict().items()}
    fresh_planner(m, seed=0)
    torch.manual_seed(0)
    ref = PrismAD(get_config("xs"), with_base_planner=True).state_dict()
    for k, v in m.state_dict().items():
        if k.startswith(("partition.", "base_planner.")):
            assert torch.equal(v, ref[k]), k
        else:
            assert torch.equal(v, before[k]), k


def test_probe_refuses_a_missing_checkpoint_or_a_list_of_variants(tmp_path, capsys):
    for argv in (["--probe", str(tmp_path), "--variants", "both"],
                 ["--probe", "checkpoints/tiny/stage1", "--variants", "det,map"]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--probe" in err[0]
