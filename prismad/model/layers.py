"""Reusable building blocks: attention, FFN, MLP heads, anchor encoders."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def mlp(in_dims: int, hidden: int, out_dims: int, num_hidden: int = 2, norm: bool = True) -> nn.Sequential:
    """Linear-ReLU(-LayerNorm) x num_hidden, then a linear output (SparseDrive's branch shape)."""
    layers: list[nn.Module] = []
    d = in_dims
    for _ in range(num_hidden):
        layers += [nn.Linear(d, hidden), nn.ReLU(inplace=True)]
        if norm:
            layers.append(nn.LayerNorm(hidden))
        d = hidden
    layers.append(nn.Linear(d, out_dims))
    return nn.Sequential(*layers)


class Attention(nn.Module):
    """Multi-head attention with positional embeddings for queries and keys.

    ``decoupled`` (Sparse4Dv3 / SparseDrive): positions are concatenated to the features
    instead of added, attention runs at twice the width, and values are projected in and out.
    ``query``/``key``/``value`` are [N, L, D]; ``key_mask`` [N, S] is True where a key is real.
    Every row must have at least one real key (callers guarantee it), so no softmax is empty.
    """

    def __init__(self, dims: int, num_heads: int, decoupled: bool = False):
        super().__init__()
        self.num_heads = num_heads
        self.decoupled = decoupled
        inner = 2 * dims if decoupled else dims
        self.inner = inner
        self.q_proj = nn.Linear(inner, inner)
        self.k_proj = nn.Linear(inner, inner)
        self.v_proj = nn.Linear(inner, inner)
        self.out_proj = nn.Linear(inner, inner)
        if decoupled:
            self.value_in = nn.Linear(dims, inner)
            self.value_out = nn.Linear(inner, dims)

    def forward(self, query, key, value=None, query_pos=None, key_pos=None, key_mask=None):
        value = key if value is None else value
        if self.decoupled:
            q = torch.cat([query, torch.zeros_like(query) if query_pos is None else query_pos], -1)
            k = torch.cat([key, torch.zeros_like(key) if key_pos is None else key_pos], -1)
            value = self.value_in(value)
        else:
            q = query if query_pos is None else query + query_pos
            k = key if key_pos is None else key + key_pos
        n, lq, _ = q.shape
        ls = k.shape[1]
        h, dh = self.num_heads, self.inner // self.num_heads
        q = self.q_proj(q).view(n, lq, h, dh).transpose(1, 2)
        k = self.k_proj(k).view(n, ls, h, dh).transpose(1, 2)
        v = self.v_proj(value).view(n, ls, h, dh).transpose(1, 2)
        mask = None if key_mask is None else key_mask[:, None, None, :]
        out = _attend(q, k, v, mask)
        out = self.out_proj(out.transpose(1, 2).reshape(n, lq, self.inner))
        return self.value_out(out) if self.decoupled else out


def exporting() -> bool:
    """Whether the model is being traced for ONNX (TorchScript or dynamo): the forms written
    for the export apply."""
    return torch.onnx.is_in_onnx_export() or torch.compiler.is_exporting()


def _attend(q, k, v, mask):
    """softmax(q k^T / sqrt(d), masked) v. ONNX exports write it out: the exporter's
    ``scaled_dot_product_attention`` transposes the keys through ~10 shape ops (reshape to 3-d
    and back, for any rank), one ``Transpose`` here; PyTorch keeps its fused kernel."""
    if not exporting():
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    scores = (q * q.shape[-1] ** -0.5) @ k.transpose(-2, -1)
    if mask is not None:  # every row has a real key (Attention's contract): no empty softmax
        scores = scores.masked_fill(~mask, float("-inf"))
    return scores.softmax(-1) @ v


class FFN(nn.Module):
    """Pre-norm feed-forward block with a residual (SparseDrive's AsymmetricFFN, in = out)."""

    def __init__(self, dims: int, hidden: int, in_dims: int | None = None):
        super().__init__()
        in_dims = in_dims or dims
        self.pre_norm = nn.LayerNorm(in_dims)
        self.fc1 = nn.Linear(in_dims, hidden)
        self.fc2 = nn.Linear(hidden, dims)
        self.identity = nn.Identity() if in_dims == dims else nn.Linear(in_dims, dims)

    def forward(self, x):
        y = self.pre_norm(x)
        return self.identity(x) + self.fc2(F.relu(self.fc1(y)))


class BoxEncoder(nn.Module):
    """Embeds an 11-d box anchor (x, y, z, log lwh, sin/cos yaw, vx, vy, vz) to ``dims``.

    Concatenates position, size, yaw and velocity embeddings of widths D/2, D/8, D/8, D/4
    (SparseDrive: 128, 32, 32, 64 at D = 256), each four Linear-ReLU-LN deep.
    """

    def __init__(self, dims: int):
        super().__init__()
        widths = [dims // 2, dims // 8, dims // 8]
        widths.append(dims - sum(widths))
        self.pos = mlp(3, widths[0], widths[0], num_hidden=3)
        self.size = mlp(3, widths[1], widths[1], num_hidden=3)
        self.yaw = mlp(2, widths[2], widths[2], num_hidden=3)
        self.vel = mlp(3, widths[3], widths[3], num_hidden=3)

    def forward(self, anchor):
        return torch.cat(
            [self.pos(anchor[..., 0:3]), self.size(anchor[..., 3:6]),
             self.yaw(anchor[..., 6:8]), self.vel(anchor[..., 8:11])], dim=-1)


class PolylineEncoder(nn.Module):
    """Embeds a flattened polyline anchor (P points x 2) to ``dims``."""

    def __init__(self, num_points: int, dims: int):
        super().__init__()
        self.net = mlp(num_points * 2, dims, dims, num_hidden=1)

    def forward(self, anchor):
        return self.net(anchor)


def gather_rows(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``x`` [B, N, ...], ``index`` [B, K] -> [B, K, ...] (per-row gather along dim 1)."""
    shape = index.shape + x.shape[2:]
    idx = index.reshape(index.shape + (1,) * (x.dim() - 2)).expand(shape)
    return torch.gather(x, 1, idx)


def inverse_4x4(m: torch.Tensor) -> torch.Tensor:
    """Inverse of [..., 4, 4] matrices by 2x2 minors (Cramer's rule): elementwise ops only, so
    it exports to ONNX (which has no matrix inverse or solve)."""
    a = [[m[..., i, j] for j in range(4)] for i in range(4)]
    s0 = a[0][0] * a[1][1] - a[1][0] * a[0][1]
    s1 = a[0][0] * a[1][2] - a[1][0] * a[0][2]
    s2 = a[0][0] * a[1][3] - a[1][0] * a[0][3]
    s3 = a[0][1] * a[1][2] - a[1][1] * a[0][2]
    s4 = a[0][1] * a[1][3] - a[1][1] * a[0][3]
    s5 = a[0][2] * a[1][3] - a[1][2] * a[0][3]
    c5 = a[2][2] * a[3][3] - a[3][2] * a[2][3]
    c4 = a[2][1] * a[3][3] - a[3][1] * a[2][3]
    c3 = a[2][1] * a[3][2] - a[3][1] * a[2][2]
    c2 = a[2][0] * a[3][3] - a[3][0] * a[2][3]
    c1 = a[2][0] * a[3][2] - a[3][0] * a[2][2]
    c0 = a[2][0] * a[3][1] - a[3][0] * a[2][1]
    inv_det = 1.0 / (s0 * c5 - s1 * c4 + s2 * c3 + s3 * c2 - s4 * c1 + s5 * c0)
    rows = [
        [a[1][1] * c5 - a[1][2] * c4 + a[1][3] * c3, -a[0][1] * c5 + a[0][2] * c4 - a[0][3] * c3,
         a[3][1] * s5 - a[3][2] * s4 + a[3][3] * s3, -a[2][1] * s5 + a[2][2] * s4 - a[2][3] * s3],
        [-a[1][0] * c5 + a[1][2] * c2 - a[1][3] * c1, a[0][0] * c5 - a[0][2] * c2 + a[0][3] * c1,
         -a[3][0] * s5 + a[3][2] * s2 - a[3][3] * s1, a[2][0] * s5 - a[2][2] * s2 + a[2][3] * s1],
        [a[1][0] * c4 - a[1][1] * c2 + a[1][3] * c0, -a[0][0] * c4 + a[0][1] * c2 - a[0][3] * c0,
         a[3][0] * s4 - a[3][1] * s2 + a[3][3] * s0, -a[2][0] * s4 + a[2][1] * s2 - a[2][3] * s0],
        [-a[1][0] * c3 + a[1][1] * c1 - a[1][2] * c0, a[0][0] * c3 - a[0][1] * c1 + a[0][2] * c0,
         -a[3][0] * s3 + a[3][1] * s1 - a[3][2] * s0, a[2][0] * s3 - a[2][1] * s1 + a[2][2] * s0],
    ]
    return torch.stack([torch.stack(r, -1) for r in rows], -2) * inv_det[..., None, None]
