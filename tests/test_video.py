"""``prismad demo --video``: a playable MP4 of the viewer's panels, one video frame per frame."""

from __future__ import annotations

import json

import numpy as np
import pytest

from prismad.checkpoint import save_checkpoint
from prismad.cli import main
from prismad.eval.panels import answer_from_outputs, frame_panel
from prismad.planner import TorchPlanner


@pytest.fixture(scope="module")
def ckpt(xs_model, tmp_path_factory):
    return save_checkpoint(xs_model, tmp_path_factory.mktemp("xs_ckpt_video"))


def test_demo_video_has_one_frame_per_scene_frame(ckpt, tmp_path, capsys):
    iio = pytest.importorskip("imageio.v3", reason="the video extra")
    out = tmp_path / "scene.mp4"
    rc = main(["demo", "--checkpoint", str(ckpt), "--video", str(out), "--video-scene", "2",
               "--video-start", "10", "--video-frames", "5", "--top-k", "1"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["frames"] == 5 and summary["codec"] == "h264" and summary["top_k"] == 1
    # read it back with the ffmpeg reader: five frames of the panel's size, not blank
    frames = list(iio.imiter(out, plugin="FFMPEG"))
    assert len(frames) == 5
    w, h = summary["size"]
    assert all(f.shape == (h, w, 3) for f in frames)
    assert w % 16 == 0 and h % 16 == 0
    assert all(f.std() > 20 for f in frames)
    assert not np.array_equal(frames[0], frames[-1])  # the scene moves
    meta = iio.immeta(out, plugin="FFMPEG")
    assert meta["codec"] == "h264" and abs(meta["fps"] - 2.0) < 1e-6


def test_the_panel_shows_the_answer(ckpt):
    """Top-K 1: the geometry and intent bars stay empty; the plan is drawn in the BEV."""
    from prismad.data.playback import SceneFrames
    from prismad.preprocess import preprocess_frame
    from prismad.eval.panels import EXPERT_RGB, PLAN, STRIP_H, TILE

    planner = TorchPlanner.from_checkpoint(ckpt)
    cfg = planner.cfg
    src = SceneFrames("val", 0, 320)
    f = src.frame(0)
    pix, ego2img = preprocess_frame(f.images, src.intrinsics, src.cam2ego, cfg.image_height,
                                    cfg.image_width)
    inputs = {"images": pix[None], "ego2img": ego2img[None], "command": np.array([2]),
              "ego_status": np.array([f.meta["ego_status"]], np.float32),
              "ego2world": np.eye(4, dtype=np.float32)[None], "dt": np.zeros(1, np.float32),
              "top_k": np.array([1]), "expert_mask": np.ones((1, 3), bool)}
    out, _ = planner.plan(inputs, planner.initial_state(1))
    answer = answer_from_outputs({k: v[0] for k, v in out.items()}, 2)
    assert answer["active_experts"] == ["interaction"]
    assert answer["routing"]["planning"] == {"interaction": 1.0, "geometry": 0.0, "intent": 0.0}
    pic = frame_panel(f.images, answer, f.ground_truth, "test")
    grid_h = 2 * TILE[1]
    strip = pic[grid_h:grid_h + STRIP_H]
    for name, colour in EXPERT_RGB.items():
        present = (np.abs(strip.astype(int) - colour).sum(-1) < 10).sum()
        assert (present > 50) == (name == "interaction"), name
    bev = pic[:grid_h, 3 * TILE[0]:3 * TILE[0] + grid_h]
    assert (np.abs(bev.astype(int) - PLAN).sum(-1) < 10).sum() > 30
