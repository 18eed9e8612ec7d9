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
    def __init__(self, hidden: int = 128, steps: int = 6):
        super().__init__()
        self.steps = steps
        self.net = nn.Sequential(
            nn.Linear(3 + EGO_STATUS_DIM, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(),
            nn.Linear(hidden, steps * 2),
        )

    def forward(self, command: torch.Tensor, ego_status: torch.Tensor) -> torch.Tensor:
        x = torch.cat([nn.functional.one_hot(command, 3).float(), ego_status], -1)
        return self.net(x).view(-1, self.steps, 2)


def train_blind_planner(command, ego_status, future, mask, epochs: int = 400, seed: int = 0) -> BlindPlanner:
    """Full-batch Adam on L1; inputs are numpy arrays of the training split."""
    torch.manual_seed(seed)
    model = BlindPlanner()
    cmd = torch.as_tensor(np.asarray(command), dtype=torch.long)
    status = torch.as_tensor(np.asarray(ego_status), dtype=torch.float32)
    fut = torch.as_tensor(np.asarray(future), dtype=torch.float32)
    m = torch.as_tensor(np.asarray(mask), dtype=torch.float32)[..., None]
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
