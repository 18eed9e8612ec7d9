"""nuScenes loading, checked with hand-computed numbers on the tiny table-format fixture."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import fixture
from prismad.config import DET_CLASSES, MAP_CLASSES, get_config

REPO = Path(__file__).resolve().parents[2]


# -- frames and splits -------------------------------------------------------------------

def test_splits_and_turning_rule(converter):
    from prismad.data.nuscenes import turning_scenes

    assert converter.split_scene_names("train") == ["scene-0061"]
    assert converter.split_scene_names("val") == ["scene-0103", "scene-0916"]
    assert converter.split_scene_names("turning") == ["scene-0916"]
    # left turn on a 10 m radius at 5 m/s for 4.5 s: 0.5 rad/s * 4.5 s = 129 deg
    assert converter.heading_span_deg("scene-0916") == pytest.approx(math.degrees(2.25), abs=1e-6)
    assert converter.heading_span_deg("scene-0103") == pytest.approx(0.0, abs=1e-6)
    t = turning_scenes(converter)
    assert (t["val_scenes"], t["turning_scenes"], t["turning_samples"]) == (2, 1, 10)
    with pytest.raises(ValueError):
        converter.split_scene_names("test")


def test_box_global_to_ego(converter):
    g = converter.frame("scene-0103", 0)
    # ego at (600, 1000) heading +y: ego x = global dy, ego y = -global dx
    assert len(g["boxes"]) == 2  # the car without lidar/radar points and the animal are dropped
    car, ped = g["boxes"]
    assert DET_CLASSES[g["labels"][0]] == "car" and DET_CLASSES[g["labels"][1]] == "pedestrian"
    np.testing.assert_allclose(car[:3], [10.0, 3.0, 1.0], atol=1e-5)  # global (597, 1010, 1)
    np.testing.assert_allclose(car[3:6], [4.5, 1.9, 1.6], atol=1e-6)  # l, w, h from size (w, l, h)
    assert car[6] == pytest.approx(math.radians(30), abs=1e-6)  # global yaw 120 deg - ego 90 deg
    np.testing.assert_allclose(car[7:9], [0.0, 0.0], atol=1e-6)  # static
    np.testing.assert_allclose(ped[:3], [0.0, -5.0, 0.9], atol=1e-5)  # global (605, 1000, 0.9)
    np.testing.assert_allclose(ped[7:9], [2.0, 0.0], atol=1e-5)  # 1 m per 0.5 s along global +y
    # instance ids are stable across frames
    g1 = converter.frame("scene-0103", 1)
    assert list(g1["instance_ids"]) == list(g["instance_ids"])
    np.testing.assert_allclose(g1["boxes"][0, :2], [7.5, 3.0], atol=1e-5)  # ego moved 2.5 m


def test_box_projects_into_expected_pixel(converter):
    g = converter.frame("scene-0103", 0)
    # CAM_FRONT at (1.5, 0, 1.5), looking along ego x; the car centre (10, 3, 1) is at camera
    # (x right, y down, z forward) = (-3, 0.5, 8.5): u = 100 * -3 / 8.5 + 80, v = 100 * 0.5 / 8.5 + 45
    u0, v0 = 100 * -3 / 8.5 + 80, 100 * 0.5 / 8.5 + 45
    k = g["intrinsics"][0]
    p_cam = np.linalg.inv(g["cam2ego"][0]) @ np.array([10.0, 3.0, 1.0, 1.0])
    uvw = k @ p_cam[:3]
    np.testing.assert_allclose(uvw[:2] / uvw[2], [u0, v0], atol=1e-6)
    # after preprocess_frame to 64x32: scale 64/160 = 0.4 (160x90 -> 64x36), crop 4 rows at the top
    images, ego2img = converter.frame_images(g, 32, 64)
    q = ego2img[0].astype(np.float64) @ np.array([10.0, 3.0, 1.0, 1.0])
    np.testing.assert_allclose(q[:2] / q[2], [0.4 * u0, 0.4 * v0 - 4], atol=1e-3)
    assert q[2] == pytest.approx(8.5, abs=1e-4)
    # the cameras come in docs/ARCHITECTURE.md §2 order (one flat colour per camera in the fixture)
    assert images.shape == (6, 32, 64, 3) and images.dtype == np.uint8
    for cam, colour in enumerate(fixture.CAM_COLOURS):
        np.testing.assert_allclose(images[cam].reshape(-1, 3).mean(0), colour, atol=3)
    # behind the front camera: negative depth
    assert (ego2img[0].astype(np.float64) @ np.array([-10.0, 0.0, 1.0, 1.0]))[2] < 0


def test_ego_future_and_command(converter):
    g = converter.frame("scene-0103", 0)
    np.testing.assert_allclose(g["ego_future"], [[2.5 * k, 0.0] for k in range(1, 7)], atol=1e-5)
    assert g["ego_future_mask"].all() and int(g["command"]) == 2  # STRAIGHT
    # left turn, R = 10 m, 0.5 rad/s: at 3 s (1.5 rad) x = R sin 1.5, y = R (1 - cos 1.5) = 9.29 m
    g = converter.frame("scene-0916", 0)
    np.testing.assert_allclose(g["ego_future"][-1], [10 * math.sin(1.5), 10 * (1 - math.cos(1.5))], atol=1e-4)
    assert g["ego_future_yaw"][-1] == pytest.approx(1.5, abs=1e-6)
    assert int(g["command"]) == 1  # LEFT (y left, +9.3 m >= 2 m)
    g = converter.frame("scene-0061", 0)  # the mirror image: a right turn
    assert g["ego_future"][-1][1] == pytest.approx(-10 * (1 - math.cos(1.5)), abs=1e-4)
    assert int(g["command"]) == 0  # RIGHT


def test_missing_future_frames_are_masked(converter):
    from prismad.data.dataset import frame_targets

    g = converter.frame("scene-0103", 0)
    # the pedestrian is annotated in samples 0..2 only
    np.testing.assert_array_equal(g["agent_future_mask"][1], [1, 1] + [0] * 10)
    np.testing.assert_allclose(g["agent_future"][1, :2], [[1.0, -5.0], [2.0, -5.0]], atol=1e-5)
    np.testing.assert_allclose(g["agent_future"][1, 2:], 0.0)
    # the static car is seen to the end of the 10-sample scene: 9 future steps of 12
    np.testing.assert_array_equal(g["agent_future_mask"][0], [1] * 9 + [0] * 3)
    np.testing.assert_allclose(g["agent_future"][0, :9], [[10.0, 3.0]] * 9, atol=1e-5)
    # the ego future runs out at the scene end: frame 6 has 3 of 6 steps
    g6 = converter.frame("scene-0103", 6)
    np.testing.assert_array_equal(g6["ego_future_mask"], [1, 1, 1, 0, 0, 0])
    assert int(g6["command"]) == 2
    # padded targets keep the masks and pad the rest with -1 / False
    t = frame_targets(g)
    np.testing.assert_array_equal(t["gt_agent_future_mask"][:2].sum(1), [2, 9])  # nearest first: ped (5 m), car (10.4 m)
    assert not t["gt_agent_future_mask"][2:].any() and (t["gt_labels"][2:] == -1).all()
    last = converter.frame("scene-0103", 9)
    assert not last["ego_future_mask"].any() and not last["agent_future_mask"].any()


def test_ego_status_from_can_bus_and_from_poses(converter):
    status, src = converter.ego_status("scene-0916", converter.scene_samples("scene-0916")[3])
    assert src == "can_bus"
    np.testing.assert_allclose(status, [*fixture.CAN_ACC, *fixture.CAN_ROT, *fixture.CAN_VEL, fixture.CAN_STEER],
                               atol=1e-6)
    status, src = converter.ego_status("scene-0103", converter.scene_samples("scene-0103")[3])
    assert src == "poses"
    np.testing.assert_allclose(status, [0, 0, 0, 0, 0, 0, 5.0, 0, 0, 0], atol=1e-5)
    # backward differences on the left-turn arc (R = 10 m, w = 0.5 rad/s), sweeps 0.5 s apart:
    # velocity = the last 0.5 s chord over 0.5 s (in the body frame at the step's midpoint);
    # acceleration = difference of the last two 0.5 s chords, centred at the previous sweep
    s = converter.ego_status_from_poses(converter.scene_samples("scene-0916")[3])
    v_half = 2 * 10 * math.sin(0.125) / 0.5
    np.testing.assert_allclose(s[6:9], [v_half, 0, 0], atol=1e-5)
    np.testing.assert_allclose(s[3:6], [0, 0, 0.5], atol=1e-6)
    np.testing.assert_allclose(s[0:3], [0, 2 * v_half * math.sin(0.125) / 0.5, 0], atol=1e-5)  # ~ v^2 / R
    assert s[9] == pytest.approx(math.atan(2.588 * 0.5 / v_half), abs=1e-6)
    # a scene's first sweep knows nothing yet; the second has a velocity but no acceleration
    assert not converter.ego_status_from_poses(converter.scene_samples("scene-0916")[0]).any()
    s1 = converter.ego_status_from_poses(converter.scene_samples("scene-0916")[1])
    np.testing.assert_allclose(s1[6], v_half, atol=1e-5)
    assert not s1[0:3].any()


@pytest.mark.parametrize("index", [1, 3, 6])
def test_ego_status_is_causal(converter, tmp_path, index):
    """A recording truncated right after sample ``index`` gives a bit-identical ego status
    (pose fallback and CAN bus alike)."""
    from prismad.data.nuscenes import NuScenesConverter

    cut = NuScenesConverter(fixture.build(tmp_path / "cut", n_samples=index + 1), "v1.0-mini")
    assert len(cut.scene_samples("scene-0916")) == index + 1
    for scene in ("scene-0103", "scene-0916", "scene-0061"):
        full_sample, cut_sample = converter.scene_samples(scene)[index], cut.scene_samples(scene)[index]
        a, b = converter.ego_status_from_poses(full_sample), cut.ego_status_from_poses(cut_sample)
        assert a.tobytes() == b.tobytes(), scene
        (a, sa), (b, sb) = converter.ego_status(scene, full_sample), cut.ego_status(scene, cut_sample)
        assert sa == sb and a.tobytes() == b.tobytes(), scene
        assert converter.frame(scene, index)["ego_status"].tobytes() == cut.frame(scene, index)["ego_status"].tobytes()


def test_map_ground_truth(converter):
    g = converter.frame("scene-0103", 0)
    polys, labels = g["map_polylines"], g["map_labels"]
    assert polys.shape[1:] == (20, 2)
    names = [MAP_CLASSES[i] for i in labels]
    assert sorted(names) == ["boundary", "boundary", "divider", "ped_crossing"]
    div = polys[names.index("divider")]
    np.testing.assert_allclose(div[:, 1], 2.0, atol=1e-5)  # global x = 598 -> ego y = +2
    np.testing.assert_allclose(div[:, 0], np.linspace(-10, 30, 20), atol=1e-4)  # clipped at x = 30
    cross = polys[names.index("ped_crossing")]
    assert cross[:, 0].min() == pytest.approx(15, abs=1e-4) and cross[:, 0].max() == pytest.approx(19, abs=1e-4)
    assert np.abs(cross[:, 1]).max() == pytest.approx(5, abs=1e-4)
    bounds = [polys[i] for i, n in enumerate(names) if n == "boundary"]
    assert sorted(round(float(b[0, 1]), 4) for b in bounds) == [-8.0, 8.0]  # road x 592..608
    for b in bounds:
        np.testing.assert_allclose(np.abs(b[:, 1]), 8.0, atol=1e-4)
        assert sorted([b[0, 0], b[-1, 0]]) == pytest.approx([-30, 30], abs=1e-4)
    # far from every map element
    assert len(converter.frame("scene-0916", 0)["map_labels"]) == 0


def test_parse_data_arg(tmp_path, monkeypatch):
    from prismad.data.nuscenes import parse_data_arg

    monkeypatch.delenv("PRISMAD_NUSCENES_VERSION", raising=False)
    assert parse_data_arg(f"{tmp_path}@v1.0-trainval") == (tmp_path, "v1.0-trainval")
    assert parse_data_arg(str(tmp_path)) == (tmp_path, "v1.0-mini")
    (tmp_path / "v1.0-trainval").mkdir()
    assert parse_data_arg(str(tmp_path))[1] == "v1.0-trainval"
    monkeypatch.setenv("PRISMAD_NUSCENES_VERSION", "v1.0-mini")
    assert parse_data_arg(str(tmp_path))[1] == "v1.0-mini"
    with pytest.raises(ValueError):
        parse_data_arg(f"{tmp_path}@v1.0-test")


# -- the cache, the model and the CLI -----------------------------------------------------

def _open(root, split="val"):
    from prismad.commands.data_access import open_split

    return open_split(f"nuscenes:{root}@v1.0-mini", split, get_config("xs"), progress=False)


def test_cache_has_the_synthetic_sample_structure(nusc_root, nusc_cache_env, converter):
    from prismad.data.dataset import CachedWorldDataset, WorldDataset

    ds = _open(nusc_root)
    assert isinstance(ds, CachedWorldDataset)
    assert (ds.num_scenes, ds.frames_per_scene, len(ds)) == (2, 10, 20)
    assert ds.meta["scene_names"] == ["scene-0103", "scene-0916"]
    assert ds.meta["ego_status_sources"] == {"can_bus": 10, "poses": 10}
    ref = WorldDataset("val", 1, 32, 64).numpy_item(0)
    item = ds.numpy_item(1)
    assert sorted(item) == sorted(ref)
    for k, v in ref.items():
        assert np.asarray(item[k]).shape == np.asarray(v).shape, k
        assert np.asarray(item[k]).dtype == np.asarray(v).dtype, k
    # the cached item equals the converter's item (images included)
    direct = converter.sample_item("scene-0103", 1, 32, 64, scene_index=0)
    for k, v in direct.items():
        np.testing.assert_array_equal(np.asarray(item[k]), np.asarray(v), err_msg=k)
    assert item["dt"] == pytest.approx(0.5) and ds.numpy_item(0)["dt"] == 0 and ds.numpy_item(0)["is_first"]
    assert ds.numpy_item(10)["turning"] and not item["turning"]
    turning = _open(nusc_root, "turning")
    assert turning.num_scenes == 1 and turning.all_targets()["turning"].all()
    assert (nusc_cache_env / next(os.walk(nusc_cache_env))[1][0] / "64x32" / "val" / "meta.json").is_file()


def test_sample_goes_through_the_model(nusc_root, nusc_cache_env):
    from prismad.model.prismad import PrismAD
    from prismad.sequences import collate

    ds = _open(nusc_root)
    cfg = get_config("xs")
    torch.manual_seed(0)
    model = PrismAD(cfg).eval()
    state = model.initial_state(2)
    for f in range(2):  # two consecutive frames of both scenes, state carried
        batch = collate([ds[f], ds[10 + f]])
        inputs = {k: batch[k] for k in ("images", "ego2img", "command", "ego_status", "ego2world", "dt")}
        inputs["top_k"] = torch.full((2,), 3, dtype=torch.long)
        inputs["expert_mask"] = torch.ones(2, 3, dtype=torch.bool)
        state["valid"] = ~batch["is_first"]
        with torch.no_grad():
            out, state, _ = model(inputs, state)
    assert out["plan"].shape == (2, 6, 2) and torch.isfinite(out["plan"]).all()
    assert out["agent_boxes"].shape[0] == 2


def test_prismad_eval_end_to_end(nusc_root, cache_dir, tmp_path):
    from prismad.checkpoint import save_checkpoint
    from prismad.model.prismad import PrismAD

    torch.manual_seed(0)
    ckpt = save_checkpoint(PrismAD(get_config("xs")), tmp_path / "ckpt")
    env = {**os.environ, "PRISMAD_NUSCENES_CACHE": str(tmp_path / "cache")}
    out = tmp_path / "eval.json"
    cmd = [sys.executable, "-m", "prismad.cli", "eval", "--checkpoint", str(ckpt),
           "--data", f"nuscenes:{nusc_root}@v1.0-mini", "--split", "val", "--json", str(out)]
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["frames"] == 20 and res["turning_frames"] == 10
    assert res["prismad"]["all"]["num_samples"] == 2 * 4  # frames 0..3 of each scene have 3 s futures
    assert math.isfinite(res["prismad"]["all"]["l2_avg"])


def test_convert_cli_prints_turning_counts(nusc_root, tmp_path):
    out = tmp_path / "turning"
    cmd = [sys.executable, "-m", "prismad.cli", "data", "convert-nuscenes", "--root", str(nusc_root),
           "--version", "v1.0-mini", "--split", "turning", "--out", str(out), "--config", "xs",
           "--json", str(tmp_path / "meta.json")]
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "1 of 2 val scenes, 10 samples" in r.stdout
    assert "convert nuScenes v1.0-mini turning" in r.stderr  # the progress bar
    meta = json.loads((tmp_path / "meta.json").read_text())
    assert meta["scene_names"] == ["scene-0916"] and (out / "images.npy").is_file()
    bad = subprocess.run(cmd[:-2] + ["--split", "test"], cwd=REPO, capture_output=True, text=True)
    assert bad.returncode == 2


def test_prismad_train_runs_on_the_cache(nusc_root, tmp_path):
    env = {**os.environ, "PRISMAD_NUSCENES_CACHE": str(tmp_path / "cache")}
    cmd = [sys.executable, "-m", "prismad.cli", "train", "--config", "xs", "--data",
           f"nuscenes:{nusc_root}@v1.0-mini", "--stage", "1", "--out", str(tmp_path / "run"),
           "--epochs", "1", "--lanes", "1", "--max-steps", "1", "--json", str(tmp_path / "train.json")]
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert (tmp_path / "run" / "stage1" / "model.safetensors").is_file()
