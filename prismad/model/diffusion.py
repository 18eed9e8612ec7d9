"""The truncated-diffusion plan decoder (``planner.kind = "diffusion"``; DiffusionDrive, Liao et
al. 2025, at our scale).

Plan modes are the shared k-means plan anchors, one per (command, mode), in normalised
coordinates ``(xy - norm_center) / norm_scale``. Training noises them with *truncated* noise
(a timestep below ``trunc_steps``, a small share of the ``train_timesteps`` schedule, so the
noisy modes stay near their anchors) and the cascade decoder predicts the clean plan from
the noisy one (DDIM's ``prediction_type = "sample"``); the loss is the anchor planner's
(winner-takes-all over the modes + mode classification), on every cascade layer. Inference
noises the anchors to ``infer_timesteps[0]`` with the model's one fixed noise sample and takes
one deterministic DDIM step (eta = 0) per entry of ``infer_timesteps``; the last step's
prediction is the plan. Each step runs the whole cascade: every layer embeds the noisy modes,
cross-attends from the mode queries to the expert's own tokens ``X_e``, is modulated by the
timestep, and predicts the clean modes and a score per mode; a layer after the first refines
the previous layer's (detached) prediction, as in DiffusionDrive.

The clean-sample predictor is f(x_t, t, anchor_i, X_e) = anchor_i + offsets: the first layer's
offsets are taken from the mode's anchor (a constant of mode i, so the predictor is a function
of x_t and t and every DDIM step sees the same kind of input), not from the noisy modes as
DiffusionDrive's are. With offsets from the noisy modes the decoder has to learn to cancel the
noise exactly, which it did not within our CPU budget (fitting one target for 150 steps: 4 m
left over against 0.03 m, ``tests/test_diffusion.py``).

The schedule's constants are Python floats, so the steps unroll into the ONNX graph as
constants. The noise and (in training) the timesteps come from outside the decoder
(:meth:`PrismAD._expert_inputs`): every expert of a frame denoises the same anchors from the
same noise sample, so fusion stays mode by mode.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from prismad.config import DiffusionConfig, ModelConfig
from prismad.model.layers import FFN, Attention, mlp


class Schedule:
    """The scaled-linear DDPM schedule (Stable Diffusion's / DiffusionDrive's): its cumulative
    alphas in float64, read as Python floats."""

    def __init__(self, dc: DiffusionConfig):
        betas = torch.linspace(dc.beta_start ** 0.5, dc.beta_end ** 0.5, dc.train_timesteps,
                               dtype=torch.float64, device="cpu") ** 2  # (also under a meta device)
        self.alphas_cumprod = torch.cumprod(1.0 - betas, 0)
        self._alpha_bar = self.alphas_cumprod.tolist()  # Python floats: constants when traced
        self.trunc_steps = dc.trunc_steps
        self.train_timesteps = dc.train_timesteps

    def alpha_bar(self, t: int) -> float:
        """alpha_bar(t); 1 for t < 0 (the clean sample after the last step)."""
        return 1.0 if t < 0 else self._alpha_bar[t]

    def alpha_bar_of(self, t: torch.Tensor) -> torch.Tensor:
        """alpha_bar per element of an int64 tensor of timesteps, float32."""
        return self.alphas_cumprod.to(torch.float32).to(t.device)[t]

    def sample_timesteps(self, batch: int, device=None, generator=None) -> torch.Tensor:
        """Training timesteps: uniform over the truncated share 0 .. trunc_steps - 1."""
        return torch.randint(0, self.trunc_steps, (batch,), device=device, generator=generator)

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t) -> torch.Tensor:
        """q(x_t | x_0) = sqrt(ab_t) x_0 + sqrt(1 - ab_t) eps; ``t`` an int or [B] (first dim)."""
        if isinstance(t, int):
            ab = self.alpha_bar(t)
            return math.sqrt(ab) * x0 + math.sqrt(1.0 - ab) * noise
        ab = self.alpha_bar_of(t).view(-1, *([1] * (x0.dim() - 1)))
        return ab.sqrt() * x0 + (1.0 - ab).sqrt() * noise

    def ddim_step(self, x_t: torch.Tensor, x0_hat: torch.Tensor, t: int, t_next: int) -> torch.Tensor:
        """One deterministic DDIM step (eta = 0) from timestep ``t`` to ``t_next`` (< t; -1:
        the end) given the predicted clean sample: x_next = sqrt(ab') x0 + sqrt(1 - ab') eps,
        eps = (x_t - sqrt(ab) x0) / sqrt(1 - ab)."""
        ab, ab_next = self.alpha_bar(t), self.alpha_bar(t_next)
        if t_next < 0:
            return x0_hat
        eps = (x_t - math.sqrt(ab) * x0_hat) / math.sqrt(1.0 - ab)
        return math.sqrt(ab_next) * x0_hat + math.sqrt(1.0 - ab_next) * eps


def timestep_embedding(t: torch.Tensor, dims: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding [B, dims] of timesteps [B] (float)."""
    half = dims // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t.to(torch.float32)[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], -1)
    if dims % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], -1)
    return emb


class CascadeLayer(nn.Module):
    """Mode queries (+ the embedded noisy modes and this layer's reference) -> cross-attention
    to X_e -> norm -> FFN -> norm -> timestep modulation -> the clean plan as offsets (metres)
    from the reference, and a score per mode."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d, p = cfg.embed_dims, cfg.planner
        self.traj_encoder = mlp(p.plan_steps * 2 * 2, d, d, num_hidden=1)
        self.cross_attn = Attention(d, cfg.num_heads, p.decouple_attn)
        self.norm1 = nn.LayerNorm(d)
        self.ffn = FFN(d, p.ffn_dims)
        self.norm2 = nn.LayerNorm(d)
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(d, 2 * d))
        self.reg = mlp(d, d, p.plan_steps * 2, num_hidden=2, norm=False)
        self.cls = mlp(d, d, 1, num_hidden=2)

    def forward(self, query, x_t, ref_norm, ref, time_emb, tokens, token_pos):
        """query [B, Q, D]; x_t [B, Q, S, 2] (noisy modes, normalised, clamped); ref_norm / ref
        [B, Q, S, 2] (the reference, normalised / metres); time_emb [B or 1, D]; tokens /
        token_pos [B, K, D]."""
        pos = self.traj_encoder(torch.cat([x_t, ref_norm], -1).flatten(-2))
        query = query + pos
        query = query + self.cross_attn(query, tokens, query_pos=pos, key_pos=token_pos)
        query = self.norm2(self.ffn(self.norm1(query)))
        scale, shift = self.modulation(time_emb)[:, None].chunk(2, -1)
        query = query * (1.0 + scale) + shift
        plan = ref + self.reg(query).view(ref.shape)
        return query, plan, self.cls(query).squeeze(-1)


class DiffusionPlanDecoder(nn.Module):
    """The plan decoder of a diffusion expert: the cascade, the schedule and the normalisation."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d, dc = cfg.embed_dims, cfg.planner.diffusion
        self.dc = dc
        self.schedule = Schedule(dc)
        self.dims = d
        self.time_mlp = mlp(d, d, d, num_hidden=1, norm=False)
        self.layers = nn.ModuleList(CascadeLayer(cfg) for _ in range(dc.cascade_layers))
        self.center = tuple(float(c) for c in dc.norm_center)
        self.scale = tuple(float(s) for s in dc.norm_scale)

    # -- coordinates (per axis with Python floats: no tensor constants, which torch.cond
    # branches cannot lift) ------------------------------------------------------------------
    def normalize(self, xy: torch.Tensor) -> torch.Tensor:
        (cx, cy), (sx, sy) = self.center, self.scale
        return torch.stack([(xy[..., 0] - cx) / sx, (xy[..., 1] - cy) / sy], -1)

    def denormalize(self, z: torch.Tensor) -> torch.Tensor:
        (cx, cy), (sx, sy) = self.center, self.scale
        return torch.stack([z[..., 0] * sx + cx, z[..., 1] * sy + cy], -1)

    # -- the cascade -------------------------------------------------------------------------
    def denoise(self, ego_q, x_t, t, anchor, tokens, token_pos):
        """One pass of the cascade: noisy modes x_t [B, C, M, S, 2] (normalised) at timesteps
        ``t`` (int, or [B]) and the modes' anchors [1, C, M, S, 2] (metres) -> the predicted
        clean modes (plan [B, C, M, S, 2], metres) and their scores [B, C, M] of every layer.
        The first layer predicts offsets from the anchors, each next one from the layer before
        (detached, as DiffusionDrive's cascade)."""
        b, c, m = x_t.shape[:3]
        if isinstance(t, int):
            t_emb = timestep_embedding(torch.full((1,), float(t), device=x_t.device), self.dims)
        else:
            t_emb = timestep_embedding(t, self.dims)
        t_emb = self.time_mlp(t_emb)
        q = c * m
        x_in = x_t.clamp(-1.0, 1.0).reshape(b, q, *x_t.shape[3:])  # [B, Q, S, 2]
        ref = anchor.expand(b, -1, -1, -1, -1).reshape(b, q, *x_t.shape[3:])
        ref_norm = self.normalize(ref)
        query = (ego_q + t_emb[:, None]).expand(b, q, -1)  # [B, 1, D] over the modes
        outs = []
        for i, layer in enumerate(self.layers):
            query, plan, score = layer(query, x_in, ref_norm, ref, t_emb, tokens, token_pos)
            outs.append((plan.reshape(b, c, m, *plan.shape[2:]), score.reshape(b, c, m)))
            if i + 1 < len(self.layers):  # the next layer refines this one's (fixed) plan
                ref = plan.detach()
                ref_norm = self.normalize(ref)
        return outs

    def forward(self, ego_q, tokens, token_pos, plan_anchor, noise, t=None) -> dict:
        """ego_q [B, 1, D]; plan_anchor [C, M, S, 2] (metres); noise [B, C, M, S, 2];
        t [B] (training: one pass of the cascade on the anchors noised to t) or None
        (inference: from the anchors noised to ``infer_timesteps[0]``, one DDIM step per
        timestep; the last step's clean estimate is the plan)."""
        anchor = plan_anchor[None]
        x0 = self.normalize(anchor)
        if t is not None:
            outs = self.denoise(ego_q, self.schedule.add_noise(x0, noise, t), t, anchor, tokens, token_pos)
        else:
            steps = list(self.dc.infer_timesteps)
            x = self.schedule.add_noise(x0, noise, steps[0])
            for i, step in enumerate(steps):
                outs = self.denoise(ego_q, x, step, anchor, tokens, token_pos)
                t_next = steps[i + 1] if i + 1 < len(steps) else -1
                if t_next >= 0:  # the last step's prediction is the plan itself
                    x = self.schedule.ddim_step(x, self.normalize(outs[-1][0]), step, t_next)
        plan, score = outs[-1]
        return {"plan": plan, "plan_score": score, "plan_cascade": outs[:-1] if t is not None else []}
