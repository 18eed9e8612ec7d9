"""Parameter counts per component and active parameters per top-K (``prismad params``,
``prismad eval``'s report and the fps benchmark read it)."""

from __future__ import annotations

import torch

from prismad.config import EXPERT_NAMES, ModelConfig

# The paper's Table (efficiency): total parameters at top-1/2/3.
PAPER_PARAMS_M = {1: 89.0, 2: 101.0, 3: 112.0}


def parameter_report(cfg: ModelConfig) -> dict:
    """Counts on the ``meta`` device (no memory, instant even for the paper config)."""
    from prismad.model.prismad import PrismAD, count_parameters

    with torch.device("meta"):
        model = PrismAD(cfg)
    components = {
        "backbone": count_parameters(model.encoder.backbone),
        "neck": count_parameters(model.encoder.neck),
        "detection_head": count_parameters(model.det_head),
        "map_head": count_parameters(model.map_head),
        "ego_and_intent_tokens": count_parameters(model.ego_encoder) + count_parameters(model.partition),
        "router": count_parameters(model.router),
    }
    for name, expert in zip(EXPERT_NAMES, model.experts):
        components[f"expert_{name}"] = count_parameters(expert)
    total = count_parameters(model)
    assert total == sum(components.values()), "every parameter belongs to one component"
    per_expert = components["expert_interaction"]
    shared = total - 3 * per_expert
    active = {k: shared + k * per_expert for k in (1, 2, 3)}
    return {
        "config": cfg.name,
        "components": components,
        "total": total,
        "shared": shared,
        "per_expert": per_expert,
        # Top-K executes K experts when both heads pick the same ones; at K = 2 the two heads
        # may pick different second experts, so the worst case runs all three.
        "active_by_top_k": {str(k): v for k, v in active.items()},
        "max_executed_by_top_k": {"1": shared + per_expert, "2": total, "3": total},
        "paper_by_top_k_millions": {str(k): v for k, v in PAPER_PARAMS_M.items()},
    }
