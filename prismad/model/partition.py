"""Semantic token partition (paper Eq. 1-2): T = {T_inter, T_geo, T_intent}, X_e = [T_e; x_ego]."""

from __future__ import annotations

import torch
from torch import nn

from prismad.config import EGO_STATUS_DIM, ModelConfig
from prismad.model.layers import gather_rows, mlp


class EgoEncoder(nn.Module):
    """The ego token: pooled front-camera features (SparseDrive), plus ego status if configured."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.embed_dims
        self.use_ego_status = cfg.use_ego_status
        self.image_fc = mlp(d, d, d, num_hidden=1)
        self.status_fc = mlp(EGO_STATUS_DIM, d, d, num_hidden=1) if cfg.use_ego_status else None

    def forward(self, feature_maps, ego_status):
        front = feature_maps[-1][:, 0]  # CAM_FRONT, coarsest level: [B, C, h, w]
        x = self.image_fc(front.mean(dim=(-2, -1)))
        if self.status_fc is not None:
            x = x + self.status_fc(ego_status)
        return x[:, None]  # [B, 1, D]


class IntentEncoder(nn.Module):
    """Intent tokens: the command embedding, and an ego-status token when configured."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.embed_dims
        self.command_embed = nn.Embedding(cfg.planner.num_commands, d)
        self.status_fc = mlp(EGO_STATUS_DIM, d, d, num_hidden=1) if cfg.use_ego_status else None

    @property
    def num_tokens(self) -> int:
        return 1 + (self.status_fc is not None)

    def forward(self, command, ego_status):
        tokens = [self.command_embed(command)[:, None]]
        if self.status_fc is not None:
            tokens.append(self.status_fc(ego_status)[:, None])
        return torch.cat(tokens, 1)  # [B, 1 or 2, D]


class SemanticPartition(nn.Module):
    """Splits the scene tokens into the three expert groups, each ending with the ego token."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.k_inter = cfg.planner.k_interaction
        self.k_geo = cfg.planner.k_geometry
        self.intent = IntentEncoder(cfg)

    def forward(self, det, map_, ego_token, command, ego_status):
        """det/map_: perception outputs (feature, embed, conf).

        Returns, per expert, ``(tokens, positions)`` of X_e = [T_e; x_ego] (the ego token and
        the intent tokens carry no position), and the det/map tokens the router reads.
        """
        di = det["conf"].topk(self.k_inter, dim=1).indices
        mi = map_["conf"].topk(self.k_geo, dim=1).indices
        inter, inter_pos = gather_rows(det["feature"], di), gather_rows(det["embed"], di)
        geo, geo_pos = gather_rows(map_["feature"], mi), gather_rows(map_["embed"], mi)
        intent = self.intent(command, ego_status)
        zero = torch.zeros_like(ego_token)
        return {
            "interaction": (torch.cat([inter, ego_token], 1), torch.cat([inter_pos, zero], 1)),
            "geometry": (torch.cat([geo, ego_token], 1), torch.cat([geo_pos, zero], 1)),
            "intent": (torch.cat([intent, ego_token], 1), torch.zeros_like(torch.cat([intent, ego_token], 1))),
            "det_tokens": inter + inter_pos,
            "map_tokens": geo + geo_pos,
        }
