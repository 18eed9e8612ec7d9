"""Planners that never look at the cameras, to show what the images add.

- constant velocity: :func:`prismad.eval.evaluate.constant_velocity_plans`;
- blind: an MLP on (command, ego status) trained on the same training split (L1 to the GT).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from prismad.config import EGO_STATUS_DIM


class BlindPlanner(nn.Module):
    """``inputs``: the width of the per-frame vector beside the command (the ego status's 10;
    the ego-motion probe feeds other vectors)."""

    def __init__(self, hidden: int = 128, steps: int = 6, inputs: int = EGO_STATUS_DIM):
        super().__init__()
        self.steps = steps
        self.net = nn.Sequential(
            nn.Linear(3 + inputs, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(),
            nn.Linear(hidden, steps * 2),
        )

    def forward(self, command: torch.Tensor, ego_status: torch.Tensor) -> torch.Tensor:
        x = torch.cat([nn.functional.one_hot(command, 3).float(), ego_status], -1)
        return self.net(x).view(-1, self.steps, 2)


def fit_minibatch(model: nn.Module, inputs: tuple[torch.Tensor, ...], future: torch.Tensor,
                  mask: torch.Tensor, steps: int, seed: int = 0, batch: int = 256) -> nn.Module:
    """``model(*inputs)`` fitted to ``future`` by masked L1 (``mask`` [N, S, 1]): AdamW (weight
    decay 1e-2), one-cycle to 1e-3, ``steps`` minibatches of ``batch`` random frames."""
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-2)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, 1e-3, total_steps=steps)
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        i = torch.randint(0, len(future), (batch,), generator=g)
        w = mask[i]
        loss = ((model(*(x[i] for x in inputs)) - future[i]).abs() * w).sum() / w.sum().clamp(min=1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    return model.eval()


def train_blind_planner(command, ego_status, future, mask, epochs: int = 400, seed: int = 0,
                        schedule: str = "full-batch", hidden: int = 128) -> BlindPlanner:
    """L1 to the GT; inputs are numpy arrays of the training split (``ego_status`` [N, F], any F).

    ``schedule``: ``full-batch`` (``prismad eval --baselines``: Adam at 3e-3, ``epochs`` steps
    over the whole split) or ``minibatch`` (:func:`fit_minibatch`, ``epochs`` steps)."""
    if schedule not in ("full-batch", "minibatch"):
        raise ValueError("schedule must be 'full-batch' or 'minibatch'")
    torch.manual_seed(seed)
    cmd = torch.as_tensor(np.asarray(command), dtype=torch.long)
    status = torch.as_tensor(np.asarray(ego_status), dtype=torch.float32)
    fut = torch.as_tensor(np.asarray(future), dtype=torch.float32)
    m = torch.as_tensor(np.asarray(mask), dtype=torch.float32)[..., None]
    model = BlindPlanner(hidden=hidden, steps=fut.shape[1], inputs=status.shape[1])
    if schedule == "minibatch":
        return fit_minibatch(model, (cmd, status), fut, m, epochs, seed)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(epochs):
        loss = ((model(cmd, status) - fut).abs() * m).sum() / m.sum().clamp(min=1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model.eval()


@torch.no_grad()
def blind_plans(model: BlindPlanner, command, ego_status) -> np.ndarray:
    return model(torch.as_tensor(np.asarray(command), dtype=torch.long),
                 torch.as_tensor(np.asarray(ego_status), dtype=torch.float32)).numpy()
