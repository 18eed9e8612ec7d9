"""The ego-agent clearance hinge (``prismad.train.losses.plan_collision_loss``): its box test
agrees with the open-loop metric's, its values with a hand-computed case, and it only acts
where a plan comes closer to an agent than the driver did."""

import numpy as np
import pytest
import torch

from prismad.metrics import EGO_CENTER_OFFSET, EGO_LENGTH, EGO_WIDTH, trajectory_collisions
from prismad.train.losses import _headings, box_clearance, plan_collision_loss


def test_clearance_sign_is_the_metrics_collision_test():
    rng = np.random.default_rng(0)
    n, a = 300, 4
    traj = np.cumsum(rng.normal([1.5, 0.0], [0.8, 0.6], (n, 6, 2)), 1).astype(np.float32)
    centres = rng.uniform(-3, 12, (n, a, 6, 2)).astype(np.float32)
    yaws = rng.uniform(-3, 3, (n, a, 6)).astype(np.float32)
    sizes = np.stack([rng.uniform(0.5, 6, (n, a)), rng.uniform(0.5, 2.5, (n, a))], -1).astype(np.float32)
    hit = np.stack([trajectory_collisions(traj, centres[:, i:i + 1], yaws[:, i:i + 1], sizes[:, i:i + 1],
                                          np.ones((n, 1, 6), bool)) for i in range(a)], 1)
    t = torch.from_numpy
    yaw = t(yaws)
    clear = box_clearance(t(traj)[:, None], _headings(t(traj))[:, None], t(centres),
                          torch.stack([yaw.cos(), yaw.sin()], -1), t(sizes)[:, :, None].expand(n, a, 6, 2))
    assert 0.05 < hit.mean() < 0.5  # both outcomes well represented
    np.testing.assert_array_equal((clear <= 0).numpy(), hit)


def test_clearance_hand_computed():
    ahead = torch.tensor([1.0, 0.0])
    # an agent 4 m x 2 m, 10 m straight ahead of the rear axle, aligned with the ego
    gap = box_clearance(torch.zeros(2), ahead, torch.tensor([10.0, 0.0]), ahead, torch.tensor([4.0, 2.0]))
    assert gap.item() == pytest.approx(10.0 - EGO_CENTER_OFFSET - EGO_LENGTH / 2 - 2.0, abs=1e-5)
    # beside it, 3 m to the left: the lateral gap separates the boxes
    gap = box_clearance(torch.zeros(2), ahead, torch.tensor([EGO_CENTER_OFFSET, 3.0]), ahead,
                        torch.tensor([4.0, 2.0]))
    assert gap.item() == pytest.approx(3.0 - EGO_WIDTH / 2 - 1.0, abs=1e-5)
    # turned by 90 degrees its width lies along x: overlapping by 0.5 m along x
    x = EGO_CENTER_OFFSET + EGO_LENGTH / 2 + 1.0 - 0.5
    gap = box_clearance(torch.zeros(2), ahead, torch.tensor([x, 0.0]), torch.tensor([0.0, 1.0]),
                        torch.tensor([4.0, 2.0]))
    assert gap.item() == pytest.approx(-0.5, abs=1e-5)


def _scene(plan_xy: torch.Tensor, gt_xy: torch.Tensor, agents: list[tuple[float, float]]):
    """One frame, one command (0), one mode; static agents 4 x 2 m heading +x."""
    s = gt_xy.shape[0]
    plan = plan_xy.reshape(1, 1, 1, s, 2)
    a = len(agents)
    centres = torch.tensor(agents, dtype=torch.float32)[None, :, None].expand(1, a, 12, 2).clone()
    boxes = torch.zeros(1, a, 11)
    boxes[..., 0:2] = torch.tensor(agents)
    boxes[..., 3] = float(np.log(4.0))
    boxes[..., 4] = float(np.log(2.0))
    boxes[..., 7] = 1.0  # cos yaw
    return (plan, torch.zeros(1, dtype=torch.long), gt_xy[None], torch.ones(1, s), centres,
            torch.ones(1, a, 12, dtype=torch.bool), boxes, torch.zeros(1, a, dtype=torch.long))


def test_loss_only_where_the_plan_is_less_clear_than_the_driver():
    steps = torch.arange(1, 7, dtype=torch.float32)
    gt = torch.stack([steps * 2.0, torch.zeros(6)], -1)  # 2 m per step straight ahead
    agent_left = (6.0, 3.5)  # beside the GT path: 3.5 - 0.925 - 1 = 1.575 m clear
    # the plan equal to the GT: nothing to learn
    loss = plan_collision_loss(*_scene(gt.clone(), gt, [agent_left]))["plan_col"]
    assert loss.item() == 0.0
    # the plan drifts 2 m left: at x = 6 its box overlaps the agent's
    drift = gt + torch.tensor([0.0, 2.0])
    plan = drift.clone().requires_grad_(True)
    loss = plan_collision_loss(*_scene(plan, gt, [agent_left]))["plan_col"]
    assert loss.item() > 0.5
    loss.backward()
    # the gradient pushes the plan away from the agent (to the right, -y), not along the road
    assert (plan.grad[:, 1] >= 0).all() and plan.grad[:, 1].sum() > 0
    # the driver's own collision with an agent is not the plan's fault: that pair is left out
    on_path = (6.0, 0.0)
    loss = plan_collision_loss(*_scene(gt.clone(), gt, [on_path]))["plan_col"]
    assert loss.item() == 0.0
    # a padded (label -1) agent never counts
    args = list(_scene(drift.clone(), gt, [agent_left]))
    args[7] = torch.full_like(args[7], -1)
    assert plan_collision_loss(*args)["plan_col"].item() == 0.0


def test_margin_is_capped_by_the_drivers_clearance():
    steps = torch.arange(1, 7, dtype=torch.float32)
    gt = torch.stack([steps * 2.0, torch.zeros(6)], -1)
    # the driver passes it 0.2 m clear, inside the 0.5 m margin; it is beside the ego at steps
    # 1-4, where the plan's headings are straight ahead
    tight = (8.0, 1.925 + 0.2)
    assert plan_collision_loss(*_scene(gt.clone(), gt, [tight]))["plan_col"].item() == 0.0
    closer = gt + torch.tensor([0.0, 0.1])  # 0.1 m clear: 0.1 m short of the driver at each step beside it
    loss = plan_collision_loss(*_scene(closer, gt, [tight]))["plan_col"].item()
    assert loss == pytest.approx(0.1 * _steps_beside(gt, tight), abs=1e-4)


def _steps_beside(gt: torch.Tensor, agent) -> int:
    """Steps at which the agent's lateral gap is the boxes' separating one (they overlap in x)."""
    centre_x = gt[:, 0] + EGO_CENTER_OFFSET
    return int(((centre_x - agent[0]).abs() < EGO_LENGTH / 2 + 2.0).sum())


def test_planner_terms_add_plan_col_only_when_asked(tmp_path):
    from prismad.train.trainer import planner_terms

    steps = torch.arange(1, 7, dtype=torch.float32)
    gt = torch.stack([steps * 2.0, torch.zeros(6)], -1)
    plan, command, gt_future, gt_mask, centres, cmask, boxes, labels = _scene(
        gt + torch.tensor([0.0, 2.0]), gt, [(6.0, 3.5)])
    batch = {"command": command, "gt_ego_future": gt_future, "gt_ego_future_mask": gt_mask,
             "gt_agent_future": centres, "gt_agent_future_mask": cmask, "gt_boxes": boxes,
             "gt_labels": labels, "gt_ego_status": torch.zeros(1, 10)}
    expert = {"plan": plan.expand(1, 3, 1, 6, 2), "plan_score": torch.zeros(1, 3, 1),
              "motion": torch.zeros(1, 1, 1, 12, 2), "motion_score": torch.zeros(1, 1, 1),
              "ego_status": torch.zeros(1, 10)}
    args = (torch.zeros(1, 1, dtype=torch.long), torch.zeros(1, 1, 2), torch.full((1, 1), -1),
            [expert], None, batch, 1)
    assert not any("plan_col" in k for k in planner_terms(*args))
    once = planner_terms(*args, collision_weight=1.0)["base/plan_col"]
    twice = planner_terms(*args, collision_weight=2.0)["base/plan_col"]
    assert once.item() > 0 and twice.item() == pytest.approx(2 * once.item())


def test_cli_refuses_a_negative_collision_weight(tmp_path, capsys):
    from prismad.cli import main

    assert main(["train", "--config", "xs", "--out", str(tmp_path), "--collision-weight", "-1"]) == 2
    err = capsys.readouterr().err
    assert "--collision-weight" in err and "Traceback" not in err
