"""A motion-planning expert (paper Eq. 3-4): H_e = Phi_e(X_e, X_e^hist), (M_e, P_e) = Psi_e(H_e).

All three experts are instances of :class:`PlanningExpert` with separate parameters. They share
their queries (motion queries for the top-A agents, the plan query for the ego) and the
perception-level history; they differ only in the group ``X_e`` their intra-branch attention
reads. Nothing attends across experts.
"""

from __future__ import annotations

import torch
from torch import nn

from prismad.config import EGO_STATUS_DIM, ModelConfig
from prismad.model.diffusion import DiffusionPlanDecoder
from prismad.model.layers import FFN, Attention, mlp


class ExpertLayer(nn.Module):
    """temporal attention -> intra-branch attention -> norm -> FFN -> norm."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d, p = cfg.embed_dims, cfg.planner
        self.temp_attn = Attention(d, cfg.num_heads, p.decouple_attn)
        self.intra_attn = Attention(d, cfg.num_heads, p.decouple_attn)
        self.norm1 = nn.LayerNorm(d)
        self.ffn = FFN(d, p.ffn_dims)
        self.norm2 = nn.LayerNorm(d)

    def forward(self, query, query_pos, hist, hist_mask, tokens, token_pos):
        """query/query_pos [B, Q, D]; hist [B, Q, T, D] with mask [B, Q, T];
        tokens/token_pos [B, K, D] (the expert's group X_e)."""
        b, nq, d = query.shape
        # Each query attends over its own history plus itself (so no key set is empty).
        q = query.reshape(b * nq, 1, d)
        keys = torch.cat([hist, query[:, :, None]], 2).reshape(b * nq, -1, d)
        mask = torch.cat([hist_mask, hist_mask.new_ones(b, nq, 1)], 2).reshape(b * nq, -1)
        qpos = query_pos.reshape(b * nq, 1, d)
        kpos = qpos.expand(-1, keys.shape[1], -1)  # the same instance: the same position
        query = query + self.temp_attn(q, keys, query_pos=qpos, key_pos=kpos, key_mask=mask).view(b, nq, d)
        query = query + self.intra_attn(query, tokens, query_pos=query_pos, key_pos=token_pos)
        query = self.norm1(query)
        return self.norm2(self.ffn(query))


class PlanningExpert(nn.Module):
    """One complete motion-planning branch: its layers and its motion/plan decoders."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d, p = cfg.embed_dims, cfg.planner
        self.p = p
        self.layers = nn.ModuleList(ExpertLayer(cfg) for _ in range(p.num_layers))
        self.ego_pos = nn.Parameter(torch.zeros(d))  # the ego query's position embedding
        self.motion_anchor_encoder = mlp(p.motion_steps * 2, d, d, num_hidden=1)
        # (modules are created in the same order as before the diffusion kind existed, so an
        # anchor planner's initial weights from a seed are unchanged)
        if p.kind == "anchor":
            self.plan_anchor_encoder = mlp(p.plan_steps * 2, d, d, num_hidden=1)
        self.motion_reg = mlp(d, d, p.motion_steps * 2, num_hidden=2, norm=False)
        self.motion_cls = mlp(d, d, 1, num_hidden=2)
        if p.kind == "anchor":
            self.plan_reg = mlp(d, d, p.plan_steps * 2, num_hidden=2, norm=False)
            self.plan_cls = mlp(d, d, 1, num_hidden=2)
        self.status_reg = mlp(d, d, EGO_STATUS_DIM, num_hidden=2)
        if p.kind == "diffusion":  # truncated diffusion from the same anchors (DiffusionDrive)
            self.plan_decoder = DiffusionPlanDecoder(cfg)

    def forward(self, inputs: dict) -> dict:
        """inputs (all rows of this expert): agent_feat/agent_pos [B, A, D], ego_feat [B, 1, D],
        agent_hist [B, T, A, D] + mask, ego_hist [B, T, 1, D] + mask, tokens/token_pos [B, K, D],
        motion_anchor [B, A, M, S, 2] (agent frame), agent_yaw [B, A] (sin, cos in [..., 2]),
        agent_center [B, A, 2], plan_anchor [C, M, S, 2]; diffusion planners also plan_noise
        [B, C, M, S, 2] and, in training, plan_t [B] (prismad/model/diffusion.py)."""
        agent, ego = inputs["agent_feat"], inputs["ego_feat"]
        b, a, _ = agent.shape
        query = torch.cat([agent, ego], 1)
        query_pos = torch.cat([inputs["agent_pos"], self.ego_pos.expand_as(ego)], 1)
        hist = torch.cat([inputs["agent_hist"], inputs["ego_hist"]], 2).transpose(1, 2)
        hist_mask = torch.cat([inputs["agent_hist_mask"], inputs["ego_hist_mask"]], 2).transpose(1, 2)
        for layer in self.layers:
            query = layer(query, query_pos, hist, hist_mask, inputs["tokens"], inputs["token_pos"])
        agent_q, ego_q = query[:, :a], query[:, a:]

        # Motion decoder: one query per (agent, mode) = agent feature + mode anchor embedding.
        m_anchor = inputs["motion_anchor"]  # [B, A, M, S, 2]
        mq = agent_q[:, :, None] + self.motion_anchor_encoder(m_anchor.flatten(-2))
        offsets = self.motion_reg(mq).view(m_anchor.shape)
        local = m_anchor + offsets
        sincos = inputs["agent_yaw"]  # [B, A, 2]
        s, c = sincos[..., 0, None, None], sincos[..., 1, None, None]
        x = local[..., 0] * c - local[..., 1] * s
        y = local[..., 0] * s + local[..., 1] * c
        motion = torch.stack([x, y], -1) + inputs["agent_center"][:, :, None, None]
        motion_score = self.motion_cls(mq).squeeze(-1)  # [B, A, M]

        p_anchor = inputs["plan_anchor"]  # [C, M, S, 2]
        extra = {}
        if self.p.kind == "diffusion":
            # Diffusion decoder: the anchors noised with the frame's noise sample, denoised by
            # the cascade cross-attending to this expert's own group X_e.
            dec = self.plan_decoder(ego_q, inputs["tokens"], inputs["token_pos"], p_anchor,
                                    inputs["plan_noise"], inputs.get("plan_t"))
            plan, plan_score = dec["plan"], dec["plan_score"]
            extra["plan_cascade"] = dec["plan_cascade"]
        else:
            # Plan decoder: ego query + plan anchor embedding for every (command, mode).
            pq = ego_q[:, :, None] + self.plan_anchor_encoder(p_anchor.flatten(-2)).flatten(0, 1)[None, None]
            pq = pq.view(b, *p_anchor.shape[:2], -1)
            plan = p_anchor[None] + self.plan_reg(pq).view(b, *p_anchor.shape)
            plan_score = self.plan_cls(pq).squeeze(-1)  # [B, C, M]
        return {
            "motion": motion,
            "motion_score": motion_score,
            "plan": plan,
            "plan_score": plan_score,
            "ego_status": self.status_reg(ego_q[:, 0]),
            "ego_feat": ego_q[:, 0],
            **extra,
        }
