"""benchmarks/swap_perception.py: the merged checkpoint's tensors against both sources, and its
error lines."""

import pytest
import torch
from safetensors.torch import save_file

from benchmarks import swap_perception
from prismad.checkpoint import load_model, load_state_dict, save_checkpoint
from prismad.config import get_config
from prismad.model.prismad import PrismAD


def _stage1(seed, out):
    torch.manual_seed(seed)
    model = PrismAD(get_config("xs"), with_base_planner=True)
    model.set_stage(1)
    return save_checkpoint(model, out, meta={"stage": 1})


@pytest.fixture(scope="module")
def two(tmp_path_factory):
    root = tmp_path_factory.mktemp("swap")
    return _stage1(0, root / "a"), _stage1(1, root / "b"), root


def test_merged_has_the_perception_of_one_and_the_planner_of_the_other(two):
    a, b, root = two
    out = root / "merged"
    assert swap_perception.main(["--planner", str(a), "--perception", str(b), "--out", str(out)]) == 0
    merged, sa, sb = load_state_dict(out), load_state_dict(a), load_state_dict(b)
    assert set(merged) == set(sa)
    model = load_model(out, stages=(1,))
    prefixes = swap_perception.perception_prefixes(model)
    assert set(prefixes) == {"encoder.", "det_head.", "map_head.", "ego_encoder."}
    perception = [k for k in merged if k.startswith(prefixes)]
    planner = [k for k in merged if k.startswith(("base_planner.", "partition."))]
    assert perception and planner
    # the two sources differ, so each tensor says where it came from
    assert any(not torch.equal(sa[k], sb[k]) for k in perception)
    assert all(torch.equal(merged[k], sb[k]) for k in perception)
    assert all(torch.equal(merged[k], sa[k]) for k in merged if k not in perception)


def test_keep_leaves_the_named_perception_module_as_the_planner_has_it(two):
    a, b, root = two
    out = root / "kept"
    assert swap_perception.main(["--planner", str(a), "--perception", str(b), "--out", str(out),
                                 "--keep", "ego_encoder"]) == 0
    merged, sa, sb = load_state_dict(out), load_state_dict(a), load_state_dict(b)
    ego = [k for k in merged if k.startswith("ego_encoder.")]
    heads = [k for k in merged if k.startswith(("encoder.", "det_head.", "map_head."))]
    assert ego and any(not torch.equal(sa[k], sb[k]) for k in ego)
    assert all(torch.equal(merged[k], sa[k]) for k in ego)
    assert all(torch.equal(merged[k], sb[k]) for k in heads)


def test_errors_are_one_line(two, tmp_path, capsys):
    a, b, _ = two
    assert swap_perception.main(["--planner", str(tmp_path / "nope"), "--perception", str(b),
                                 "--out", str(tmp_path / "o")]) == 2
    assert "no checkpoint at" in capsys.readouterr().err
    # a perception of another shape
    sd = load_state_dict(b)
    key = next(k for k in sd if k.startswith("det_head.") and sd[k].ndim == 2)
    sd[key] = torch.zeros(sd[key].shape[0] + 1, sd[key].shape[1])
    (tmp_path / "odd").mkdir()
    save_file(sd, str(tmp_path / "odd" / "model.safetensors"))
    assert swap_perception.main(["--planner", str(a), "--perception", str(tmp_path / "odd"),
                                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "differ in shape" in err and key in err
    # a stage-3 checkpoint is no planner side to keep
    stage3 = save_checkpoint(PrismAD(get_config("xs")), tmp_path / "s3", meta={"stage": 3})
    assert swap_perception.main(["--planner", str(stage3), "--perception", str(b),
                                 "--out", str(tmp_path / "o")]) == 2
    assert "stage" in capsys.readouterr().err
    # --keep names something that is not a perception module
    assert swap_perception.main(["--planner", str(a), "--perception", str(b), "--out", str(tmp_path / "o"),
                                 "--keep", "base_planner"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "'base_planner' is not a perception module" in err
