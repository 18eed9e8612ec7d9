"""Dataset tensors against the interface specs, the cache, and the sequence samplers."""

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from prismad.config import get_config
from prismad.data.dataset import (CachedWorldDataset, SceneBatchSampler, SequenceSampler,
                                  WorldDataset, generate_split)
from prismad.interface import input_specs


@pytest.fixture(scope="module")
def cfg():
    return get_config("xs")


@pytest.fixture(scope="module")
def ds(cfg):
    return WorldDataset.for_config("val", 2, cfg)


def test_items_match_interface(ds, cfg):
    batch = next(iter(DataLoader(ds, batch_size=2)))
    specs = {s.name: s for s in input_specs(cfg)}
    for name in ("images", "ego2img", "command", "ego_status", "ego2world", "dt"):
        specs[name].check(batch[name], batch=2)
    assert batch["is_first"].dtype == torch.bool and batch["is_first"][0]
    assert batch["dt"][0] == 0 and batch["dt"][1] == pytest.approx(0.5)
    assert batch["gt_boxes"].shape[-1] == 11 and batch["gt_labels"].dtype == torch.int64
    n = batch["gt_labels"].shape[1]
    assert batch["gt_agent_future"].shape == (2, n, 12, 2)
    assert batch["gt_agent_future_yaw"].shape == (2, n, 12)
    assert batch["gt_map_polylines"].shape[2:] == (20, 2)
    assert batch["gt_ego_future"].shape == (2, 6, 2) and batch["gt_ego_future_mask"].all()
    valid = batch["gt_labels"] >= 0
    sincos = batch["gt_boxes"][..., 6] ** 2 + batch["gt_boxes"][..., 7] ** 2
    assert torch.allclose(sincos[valid], torch.ones(int(valid.sum())), atol=1e-5)


def test_cache_roundtrip(ds, cfg, tmp_path):
    meta = generate_split("val", 1, tmp_path, cfg.image_height, cfg.image_width, progress=False)
    assert meta["bytes_per_scene"] > 40 * 6 * cfg.image_height * cfg.image_width * 3
    cached = CachedWorldDataset(tmp_path)
    assert len(cached) == 40
    assert isinstance(cached.images, np.memmap)
    a, b = cached[7], ds[7]
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_sequence_sampler_order(ds):
    idx = list(SequenceSampler(ds, shuffle=True, seed=3))
    assert sorted(idx) == list(range(len(ds)))
    for start in range(0, len(idx), 40):
        chunk = idx[start:start + 40]
        scene = chunk[0] // 40
        assert chunk == [scene * 40 + f for f in range(40)]


def test_scene_batch_sampler_lanes(ds):
    batches = list(SceneBatchSampler(ds, batch_size=2, shuffle=True, seed=1))
    assert len(batches) == 40
    for f, b in enumerate(batches):
        assert [i % 40 for i in b] == [f, f]
        assert b[0] // 40 != b[1] // 40
    lanes = {tuple(i // 40 for i in b) for b in batches}
    assert len(lanes) == 1


def test_visible_pixels_in_the_targets_and_the_sidecar_of_an_older_cache(ds, cfg, tmp_path):
    """Every box of the targets carries its visible pixels (SceneCamera.box_pixels by instance
    id); a cache written without them gets the same counts from its sidecar file."""
    item = ds.numpy_item(5)
    scene, cam = ds.scene(0)
    px = cam.box_pixels(5)
    ids, vis = item["gt_instance_ids"], item["gt_visible_px"]
    assert [px[int(i)] for i in ids[ids >= 0]] == vis[ids >= 0].tolist()
    assert (vis[ids < 0] == 0).all() and (vis > 0).any()
    generate_split("val", 1, tmp_path, cfg.image_height, cfg.image_width, progress=False)
    with np.load(tmp_path / "targets.npz") as z:
        arrays = {k: z[k] for k in z.files}
    stored = arrays.pop("gt_visible_px")
    np.savez(tmp_path / "targets.npz", **arrays)  # as an older cache wrote it
    old = CachedWorldDataset(tmp_path)
    assert np.array_equal(old.arrays["gt_visible_px"], stored)
    assert (tmp_path / "visible_px.npy").is_file()
    assert np.array_equal(CachedWorldDataset(tmp_path).targets(5)["gt_visible_px"], stored[5])


def test_generate_records_the_ego_reaction_and_a_root_keeps_one_world(cfg, tmp_path, capsys):
    import json

    from prismad.cli import main
    from prismad.data.dataset import root_ego_reaction

    out = tmp_path / "root" / "128x48" / "val-1"
    assert main(["data", "generate", "--split", "val", "--num-scenes", "1", "--config", "xs",
                 "--scene-offset", "2", "--ego-reaction", "1.0", "--out", str(out), "--no-progress"]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["ego_reaction"] == 1.0
    late = CachedWorldDataset(out).all_targets()["gt_ego_future"]
    # val scene 2: the ego brakes for an agent (scene 0 has no interaction to be late for)
    now = generate_split("val", 1, tmp_path / "now", cfg.image_height, cfg.image_width, seed_base=2,
                         progress=False)
    assert now["ego_reaction"] == 0.0
    assert not np.array_equal(CachedWorldDataset(tmp_path / "now").all_targets()["gt_ego_future"], late)
    # a split rendered beside it takes its world; a cache from before the option counts as 0
    assert root_ego_reaction(out.parent / "test-1") == 1.0
    assert root_ego_reaction(out) is None
    old = out.parent / "train-1"
    old.mkdir()
    (old / "meta.json").write_text(json.dumps({"version": 3}))
    with pytest.raises(ValueError, match="different ego reaction times"):
        root_ego_reaction(out.parent / "test-1")
    assert main(["data", "generate", "--split", "val", "--num-scenes", "1", "--ego-reaction", "5",
                 "--out", str(tmp_path / "bad")]) != 0
    assert "--ego-reaction" in capsys.readouterr().err
