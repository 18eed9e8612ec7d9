"""Expert aggregation (paper Eq. 10): M = sum_e w^m_e M_e, P = sum_e w^p_e P_e, mode by mode.

Trajectories are averaged mode by mode (the shared anchors make mode i mean the same in every
expert); mode scores fuse as sum_e w_e softmax(score_e). Fusion is linear and has no
parameters, so selecting the command's plan modes before or after it gives the same result.
"""

from __future__ import annotations

import torch

FUSED_KEYS = ("motion", "motion_prob", "plan", "plan_prob")


def expert_contribution(out: dict, w_motion: torch.Tensor, w_plan: torch.Tensor) -> dict:
    """One expert's weighted share of the fused outputs; ``w_*`` are [R] weights of its rows."""
    wm = w_motion.view(-1, 1, 1)
    wp = w_plan.view(-1, 1, 1)
    return {
        "motion": out["motion"] * wm[..., None, None],  # [R, A, M, S, 2]
        "motion_prob": out["motion_score"].softmax(-1) * wm,  # [R, A, M]
        "plan": out["plan"] * wp[..., None, None],  # [R, C, M, S, 2]
        # softmax within each command's modes, so choosing the command before or after the
        # (linear) fusion gives the same probabilities
        "plan_prob": out["plan_score"].softmax(-1) * wp,
    }


def empty_fused(batch: int, ref: dict) -> dict:
    """Zeros shaped like the fused outputs for ``batch`` rows, from one expert's output ``ref``."""
    shapes = {
        "motion": ref["motion"].shape[1:],
        "motion_prob": ref["motion_score"].shape[1:],
        "plan": ref["plan"].shape[1:],
        "plan_prob": ref["plan_score"].shape[1:],
    }
    dev, dt = ref["motion"].device, ref["motion"].dtype
    return {k: torch.zeros((batch, *s), device=dev, dtype=dt) for k, s in shapes.items()}


def select_command(plan: torch.Tensor, plan_prob: torch.Tensor, command: torch.Tensor):
    """Pick the command's modes and scores, and the best mode's trajectory."""
    b = plan.shape[0]
    rows = torch.arange(b, device=plan.device)
    modes = plan[rows, command]  # [B, M, S, 2]
    prob = plan_prob[rows, command]  # sums to 1: softmax per command, weights sum to 1
    best = prob.argmax(-1)
    return modes[rows, best], modes, prob
