"""benchmarks/scene_information.py: the GT agent features, the set encoder, the CLI errors, and
a tiny run end to end (the simulated GT is the rendered dataset's)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from benchmarks.scene_information import ScenePlanner, agent_features, main, run, simulate_targets


def test_agent_features_of_a_hand_made_frame():
    boxes = np.zeros((1, 3, 11), np.float32)
    boxes[0, 0, [0, 1, 3, 6, 7, 8, 9]] = [15.0, -2.0, np.log(4.5), 0.0, 1.0, 5.0, 0.0]
    labels = np.array([[2, -1, -1]])
    f = agent_features({"gt_boxes": boxes, "gt_labels": labels}, 2)
    assert f.shape == (1, 2, 9)
    np.testing.assert_allclose(f[0, 0], [0.5, -0.2, 0.5, 0.0, 0.0, 1.0, 0.9, 0.2, 1.0], rtol=1e-6)
    np.testing.assert_array_equal(f[0, 1], np.zeros(9))


def test_the_set_encoder_ignores_absent_agents_and_their_order():
    torch.manual_seed(0)
    net = ScenePlanner(10, agents=True)
    c, s = torch.tensor([1]), torch.randn(1, 10)
    a = torch.randn(1, 4, 9)
    a[..., -1] = torch.tensor([1.0, 1.0, 0.0, 0.0])
    out = net(c, s, a)
    b = a.clone()
    b[0, 2:, :-1] = 99.0  # the absent ones' values do not count
    b[0, :2] = a[0, [1, 0]]  # nor the order
    torch.testing.assert_close(net(c, s, b), out)
    none = torch.zeros(1, 4, 9)
    assert torch.isfinite(net(c, s, none)).all()


def test_simulated_targets_equal_the_rendered_datasets():
    from prismad.config import get_config
    from prismad.data.dataset import WorldDataset
    from prismad.eval.evaluate import ground_truth

    sim = simulate_targets("val", range(1))
    ds = WorldDataset.for_config("val", 1, get_config("xs"))
    gt = ground_truth(ds, np.arange(3))
    for k in ("gt_ego_future", "gt_boxes", "gt_labels", "command", "ego_status", "hazard"):
        np.testing.assert_array_equal(sim[k][:3], gt[k], err_msg=k)


def test_a_tiny_run_reports_both_planners_per_size():
    report = run([1, 2], val_scenes=1, agents=4, steps=5)
    assert [(r["train_scenes"], r["planner"]) for r in report["rows"]] == [
        (1, "blind"), (1, "agents"), (2, "blind"), (2, "agents")]
    assert all(r["l2_avg"] > 0 for r in report["rows"])


@pytest.mark.parametrize("argv", [["--train-scenes", "a,b"], ["--train-scenes", "0"], ["--steps", "0"]])
def test_bad_arguments_are_one_line_errors(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    assert "error:" in capsys.readouterr().err


def test_lead_features_take_the_nearest_box_in_the_ego_lane_ahead():
    from benchmarks.scene_information import lead_features

    boxes = np.zeros((2, 4, 11), np.float32)
    boxes[0, :, 0] = [30.0, 12.0, -5.0, 6.0]  # ahead far, ahead near, behind, near but beside
    boxes[0, :, 1] = [0.5, -1.0, 0.0, 3.0]
    boxes[0, :, 8] = [10.0, 4.0, 9.0, 9.0]
    labels = np.array([[0, 0, 0, 0], [0, -1, -1, -1]])
    boxes[1, 0, 0] = -3.0  # the second frame: only a box behind
    f = lead_features({"gt_boxes": boxes, "gt_labels": labels})
    np.testing.assert_allclose(f[0], [0.4, 0.4, 0.0, 1.0], rtol=1e-6)
    np.testing.assert_array_equal(f[1], np.zeros(4))


def test_planners_and_ego_reaction_reach_the_run():
    report = run([1], val_scenes=1, agents=4, steps=5, ego_reaction=1.0, planners=("blind", "lead"))
    assert report["ego_reaction"] == 1.0
    assert [r["planner"] for r in report["rows"]] == ["blind", "lead"]


@pytest.mark.parametrize("argv", [["--planners", "blind,nope"], ["--ego-reaction", "-1"]])
def test_bad_planner_or_reaction_is_a_one_line_error(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "error:" in err and argv[0] in err
