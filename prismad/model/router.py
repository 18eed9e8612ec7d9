"""Semantics-aware router (paper Eq. 5-9) and the top-K gating rules of docs/ARCHITECTURE.md §1."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from prismad.config import EGO_STATUS_DIM, ModelConfig, check_routing
from prismad.model.layers import Attention, mlp

INTERACTION, GEOMETRY, INTENT = 0, 1, 2


class Router(nn.Module):
    """r = RouterAttn([x_ego; x_cmd], [T_det; T_map]);  z = MLP_r(r) in R^6."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d, h = cfg.embed_dims, cfg.router.hidden_dims
        self.command_embed = nn.Embedding(cfg.planner.num_commands, d)
        self.status_fc = mlp(EGO_STATUS_DIM, d, d, num_hidden=1) if cfg.use_ego_status else None
        self.attn = nn.ModuleList(Attention(d, cfg.num_heads) for _ in range(cfg.router.num_layers))
        self.norm = nn.LayerNorm(d)
        self.feature_fc = nn.Linear(2 * d, d)
        self.logits = mlp(d, h, 6, num_hidden=1)
        self.noise = nn.Linear(d, 6) if cfg.router.noisy_gating else None
        self.use_noise = cfg.router.noisy_gating  # stage-3 "gating" ablation trains without it

    def forward(self, ego_token, det_tokens, map_tokens, command, ego_status):
        x_cmd = self.command_embed(command)[:, None]
        if self.status_fc is not None:
            x_cmd = x_cmd + self.status_fc(ego_status)[:, None]
        query = torch.cat([ego_token, x_cmd], 1)  # [B, 2, D]
        kv = torch.cat([det_tokens, map_tokens], 1)
        for attn in self.attn:
            query = self.norm(query + attn(query, kv))
        r = self.feature_fc(query.flatten(1))
        z = self.logits(r)
        if self.training and self.noise is not None and self.use_noise:
            # z~ = z + eps * softplus(W_noise r): exploration noise, training only (Eq. 8)
            z = z + torch.randn_like(z) * F.softplus(self.noise(r))
        return z, r


def check_routing_inputs(top_k: torch.Tensor, expert_mask: torch.Tensor) -> None:
    """Raise ``ValueError`` for the rules of docs/ARCHITECTURE.md §1: the shapes here, the
    values by :func:`prismad.config.check_routing` (not traced into exports)."""
    if top_k.dim() != 1 or expert_mask.dim() != 2 or expert_mask.shape[1] != 3:
        raise ValueError("top_k must be [B] and expert_mask [B, 3]")
    if top_k.shape[0] != expert_mask.shape[0]:
        raise ValueError("top_k and expert_mask must have the same batch size")
    if top_k.device.type == "meta" or expert_mask.device.type == "meta":
        return  # shapes only: meta tensors have no values (the meta-device tests)
    check_routing(top_k.detach().cpu().numpy(), expert_mask.detach().cpu().numpy())


def top_k_active(logits: torch.Tensor, top_k: torch.Tensor, expert_mask: torch.Tensor) -> torch.Tensor:
    """Active experts [B, 3] for one head, by comparisons only (same in PyTorch and ONNX).

    The interaction expert is always active. The other K - 1 are the highest-logit allowed
    experts among geometry and intent; a tie goes to the earlier expert. K is clamped to the
    number of allowed experts.
    """
    # (written for few exported ops: the head-independent parts are shared by both heads'
    # calls in the exported graph, and geometry and intent are decided together, as [B, 2])
    allowed = expert_mask | _FIRST.to(expert_mask.device)  # interaction always allowed (checked beforehand)
    n_others = torch.minimum(top_k[:, None], allowed.sum(1, keepdim=True)) - 1  # [B, 1]: 0, 1 or 2
    geo_first = logits[:, GEOMETRY:GEOMETRY + 1] >= logits[:, INTENT:INTENT + 1]  # tie: geometry
    # [geometry, intent]: an allowed rival ranks above it (its rank among the two, 0 or 1)
    allowed_others = allowed[:, GEOMETRY:]
    beaten = (geo_first == _BEATEN_IF_GEO_FIRST.to(geo_first.device)) & allowed_others.flip(1)
    others = allowed_others & (beaten.long() < n_others)  # its rank among the others < K - 1
    return torch.cat([allowed[:, :GEOMETRY], others], 1)


def gate(logits: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
    """Softmax over the active experts; inactive weights are exactly 0 (Eq. 9)."""
    return torch.where(active, logits, float("-inf")).softmax(-1)


_FIRST = torch.tensor([True, False, False])
_BEATEN_IF_GEO_FIRST = torch.tensor([[False, True]])  # geometry is beaten iff not geo_first
