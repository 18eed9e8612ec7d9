"""Semantic token partition (paper Eq. 1-2): T = {T_inter, T_geo, T_intent}, X_e = [T_e; x_ego]."""

from __future__ import annotations

import torch
from torch import nn

from prismad.config import EGO_MOTION_DIM, EGO_STATUS_DIM, ModelConfig
from prismad.model.layers import gather_rows, mlp


class EgoEncoder(nn.Module):
    """The ego token: pooled front-camera features (SparseDrive) plus the ego's own motion
    since the previous frame, read from ``ego2world`` (SparseDrive's propagated ego instance
    knows it the same way). Never the ego status: that enters the intent tokens and the router
    only (docs/ARCHITECTURE.md, "Ego status")."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.embed_dims
        self.image_fc = mlp(d, d, d, num_hidden=1)
        self.motion_fc = mlp(EGO_MOTION_DIM, d, d, num_hidden=1)

    def forward(self, feature_maps, ego_motion):
        """ego_motion [B, 4]: :func:`ego_motion_from` of the previous-to-current transform."""
        front = feature_maps[-1][:, 0]  # CAM_FRONT, coarsest level: [B, C, h, w]
        x = self.image_fc(front.mean(dim=(-2, -1))) + self.motion_fc(ego_motion)
        return x[:, None]  # [B, 1, D]


def ego_motion_from(prev2cur, dt, valid):
    """[B, 4]: the ego's mean velocity over the last frame interval (x, y in m/s, sine of the
    yaw change per second, all in the previous frame's axes, a backward difference of poses: causal) and a
    flag that a previous frame exists. Zeros for rows without one.

    ``prev2cur`` maps the previous ego frame into the current one, so the ego moved by the
    inverse: its translation is ``-R^T t`` in the previous frame's axes."""
    rot, trans = prev2cur[:, :2, :2], prev2cur[:, :2, 3]
    moved = -(rot.transpose(1, 2) @ trans[..., None]).squeeze(-1)  # [B, 2]
    yaw = -prev2cur[:, 1, 0]  # sin of the ego's rotation prev -> cur (no atan2 in ONNX)
    has = valid & (dt > 1e-3)
    inv_dt = torch.where(has, 1.0 / dt.clamp(min=1e-3), torch.zeros_like(dt))
    out = torch.cat([moved * inv_dt[:, None], (yaw * inv_dt)[:, None], has.to(dt.dtype)[:, None]], -1)
    return out.clamp(-50.0, 50.0)


class IntentEncoder(nn.Module):
    """Intent tokens: the command embedding, and an ego-status token when configured.

    The status MLP has no LayerNorm: the status is dominated by the speed, and a norm after
    the first layer divides its magnitude out (with one, a planner on these tokens regressed
    its trajectory no better than from the command alone: docs/ARCHITECTURE.md, "Ego status")."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.embed_dims
        self.command_embed = nn.Embedding(cfg.planner.num_commands, d)
        self.status_fc = mlp(EGO_STATUS_DIM, d, d, num_hidden=2, norm=False) if cfg.use_ego_status else None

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
        # the ego's own motion over its last frame intervals (planner-side: stage 1 trains it)
        h, d = cfg.planner.ego_motion_history, cfg.embed_dims
        # no LayerNorm, as in the status MLP: the speeds' magnitude is the signal
        self.ego_motion_fc = mlp(EGO_MOTION_DIM * h, d, d, num_hidden=2, norm=False) if h else None

    def ego_query(self, ego_token, ego_motion):
        """The ego token the experts and the router read: perception's (images and the last
        interval's motion) plus, with ``planner.ego_motion_history`` = h > 0, an encoding of the
        ego's motion over its last h frame intervals (``ego_motion`` [B, h, 4], oldest first, the
        last row this frame's), from which a speed change can be read (docs/ARCHITECTURE.md,
        "Ego motion history"). h = 0: ``ego_token`` itself."""
        if self.ego_motion_fc is None:
            return ego_token
        return ego_token + self.ego_motion_fc(ego_motion.flatten(1))[:, None]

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
