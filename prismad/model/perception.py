"""SparseDrive-style sparse perception: detection and map heads with a temporal instance bank.

Each head keeps N learned anchors. The first decoder layer refines them from the current
images alone; then the instance bank merges the best N - Nt of them with the Nt instances it
carried from the previous frame (anchors warped by ego motion), and the remaining layers add
temporal attention to those carried instances. After the last layer the bank keeps the Nt most
confident instances (confidence decayed over time) for the next frame.

Layer order (plain calls instead of SparseDrive's ``operation_order`` strings):
    single-frame layer: deformable aggregation -> FFN -> norm -> refine
    temporal layers:    temporal attention -> self-attention -> norm ->
                        deformable aggregation -> FFN -> norm -> refine
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from prismad.config import BOX_DIM, ModelConfig
from prismad.model.layers import FFN, Attention, BoxEncoder, PolylineEncoder, gather_rows, mlp

# Fixed key points of a box, as fractions of its size (SparseDrive's seven: centre + faces).
_BOX_FIX_POINTS = torch.tensor(
    [[0, 0, 0], [0.45, 0, 0], [-0.45, 0, 0], [0, 0.45, 0], [0, -0.45, 0], [0, 0, 0.45], [0, 0, -0.45]],
    dtype=torch.float32,
)


class DeformableAggregation(nn.Module):
    """Samples multi-view, multi-level image features at projected 3D key points.

    Each instance predicts softmax weights over (camera, level, point) per channel group from
    its feature, its anchor embedding and a camera embedding; features are sampled with
    ``grid_sample`` and summed with those weights. Pure PyTorch (no custom kernel).
    """

    def __init__(self, dims: int, num_groups: int, num_cams: int, num_levels: int, num_points: int):
        super().__init__()
        self.dims, self.num_groups = dims, num_groups
        self.num_cams, self.num_levels, self.num_points = num_cams, num_levels, num_points
        self.camera_encoder = mlp(12, dims, dims, num_hidden=1)
        self.weights_fc = nn.Linear(dims, num_groups * num_levels * num_points)
        self.output_proj = nn.Linear(dims, dims)

    def forward(self, feature, anchor_embed, key_points, feature_maps, ego2img, image_wh):
        """feature/anchor_embed [B, N, D]; key_points [B, N, P, 3] (ego frame);
        feature_maps: list over levels of [B, Ncam, C, h, w]; ego2img [B, Ncam, 4, 4]."""
        b, n, _ = feature.shape
        ncam, nlev, npts, g = self.num_cams, self.num_levels, self.num_points, self.num_groups
        w_img, h_img = image_wh
        # Camera embedding from the resolution-normalised projection (first 3 rows).
        scale = torch.tensor([1.0 / w_img, 1.0 / h_img, 1.0, 1.0], dtype=ego2img.dtype, device=ego2img.device)
        proj = (ego2img * scale[:, None])[:, :, :3, :].reshape(b, ncam, 12)
        cam_embed = self.camera_encoder(proj)  # [B, Ncam, D]
        query = (feature + anchor_embed)[:, :, None] + cam_embed[:, None]  # [B, N, Ncam, D]
        weights = self.weights_fc(query).view(b, n, ncam, g, nlev, npts)
        weights = weights.permute(0, 1, 3, 2, 4, 5).reshape(b, n, g, ncam * nlev * npts)
        weights = weights.softmax(-1).view(b, n, g, ncam, nlev, npts)

        # Project key points into every camera: [B, Ncam, N * P, 2] in [-1, 1].
        pts = key_points.reshape(b, 1, n * npts, 3)
        pts_h = torch.cat([pts, torch.ones_like(pts[..., :1])], -1)
        cam_pts = torch.einsum("bcij,bcpj->bcpi", ego2img, pts_h.expand(b, ncam, n * npts, 4))
        depth = cam_pts[..., 2]
        uv = cam_pts[..., :2] / depth.clamp(min=1e-5)[..., None]
        grid = torch.stack([uv[..., 0] / w_img * 2 - 1, uv[..., 1] / h_img * 2 - 1], -1)
        # Points behind (or on) the image plane must not sample anything: push them outside.
        grid = torch.where((depth > 0.1)[..., None], grid, torch.full_like(grid, -2.0))
        grid = grid.reshape(b * ncam, n * npts, 1, 2)

        c = self.dims
        out = feature.new_zeros(b, g, c // g, n)
        for lev, fmap in enumerate(feature_maps):
            h, w = fmap.shape[-2:]
            sampled = F.grid_sample(fmap.reshape(b * ncam, c, h, w), grid, mode="bilinear",
                                    padding_mode="zeros", align_corners=False)
            sampled = sampled.view(b, ncam, g, c // g, n, npts)
            wl = weights[..., lev, :].permute(0, 3, 2, 1, 4)  # [B, Ncam, G, N, P]
            out = out + torch.einsum("bkgcnp,bkgnp->bgcn", sampled, wl)
        out = out.reshape(b, c, n).transpose(1, 2)
        return self.output_proj(out)


@dataclass
class _Kind:
    """What differs between the detection and the map head."""

    anchor_dim: int
    num_classes: int
    with_quality: bool


class BoxKeyPoints(nn.Module):
    """7 fixed + L learnable key points per box, in the ego frame."""

    def __init__(self, dims: int, num_learnable: int):
        super().__init__()
        self.num_learnable = num_learnable
        self.register_buffer("fix", _BOX_FIX_POINTS.clone(), persistent=False)
        self.learnable_fc = nn.Linear(dims, num_learnable * 3) if num_learnable else None

    @property
    def num_points(self) -> int:
        return 7 + self.num_learnable

    def forward(self, anchor, feature):
        b, n, _ = anchor.shape
        size = anchor[..., 3:6].exp()
        scale = self.fix.expand(b, n, -1, -1)
        if self.learnable_fc is not None:
            learn = self.learnable_fc(feature).view(b, n, self.num_learnable, 3).sigmoid() - 0.5
            scale = torch.cat([scale, learn], dim=2)
        local = scale * size[:, :, None]  # box-aligned offsets
        sin, cos = anchor[..., 6:7], anchor[..., 7:8]
        norm = torch.sqrt(sin * sin + cos * cos).clamp(min=1e-6)
        sin, cos = sin / norm, cos / norm
        x = local[..., 0] * cos - local[..., 1] * sin
        y = local[..., 0] * sin + local[..., 1] * cos
        return torch.stack([x, y, local[..., 2]], -1) + anchor[:, :, None, 0:3]


class PolylineKeyPoints(nn.Module):
    """Key points of a ground polyline (SparseDrive): every point at every fixed height, moved
    by ``num_learnable`` learned xy offsets each (or the fixed points alone when 0)."""

    def __init__(self, dims: int, num_points: int, fix_heights, num_learnable: int):
        super().__init__()
        self.n_poly, self.num_learnable = num_points, num_learnable
        self.register_buffer("heights", torch.tensor(fix_heights, dtype=torch.float32), persistent=False)
        self.n_heights = len(fix_heights)
        self.learnable_fc = (nn.Linear(dims, self.num_points * 2) if num_learnable else None)

    @property
    def num_points(self) -> int:
        return self.n_poly * self.n_heights * max(self.num_learnable, 1)

    def forward(self, anchor, feature):
        b, n, _ = anchor.shape
        nl = max(self.num_learnable, 1)
        xy = anchor.view(b, n, self.n_poly, 1, 1, 2).expand(b, n, self.n_poly, self.n_heights, nl, 2)
        if self.learnable_fc is not None:
            xy = xy + self.learnable_fc(feature).view(b, n, self.n_poly, self.n_heights, nl, 2)
        z = self.heights.view(1, 1, 1, -1, 1, 1).expand(b, n, self.n_poly, self.n_heights, nl, 1)
        return torch.cat([xy, z], -1).reshape(b, n, -1, 3)


class DecoderLayer(nn.Module):
    """One refinement step of a sparse head.

    ``temporal``: temporal attention to the carried instances, then self-attention, norm.
    ``self_attn`` without ``temporal``: self-attention and norm only (the map head's first layer).
    Then deformable aggregation (its output concatenated to the input, SparseDrive's "cat"
    residual), FFN back to D, norm, and the refinement/classification branches.
    """

    def __init__(self, cfg: ModelConfig, kind: _Kind, key_points: nn.Module, head_cfg,
                 temporal: bool, self_attn: bool):
        super().__init__()
        d = cfg.embed_dims
        self.temporal = temporal
        self.temp_attn = Attention(d, cfg.num_heads, head_cfg.decouple_attn) if temporal else None
        self.self_attn = Attention(d, cfg.num_heads, head_cfg.decouple_attn) if (self_attn or temporal) else None
        self.norm_attn = nn.LayerNorm(d) if self.self_attn is not None else None
        self.key_points = key_points
        self.deformable = DeformableAggregation(d, cfg.num_heads, cfg.num_cameras, cfg.neck.num_levels,
                                                key_points.num_points)
        self.ffn = FFN(d, head_cfg.ffn_dims, in_dims=2 * d)
        self.norm_ffn = nn.LayerNorm(d)
        self.reg = mlp(d, d, kind.anchor_dim, num_hidden=4)
        self.cls = mlp(d, d, kind.num_classes, num_hidden=2)
        # box quality (centerness, yawness), as SparseDrive's detection refinement
        self.quality = mlp(d, d, 2, num_hidden=2) if kind.with_quality else None

    def forward(self, feature, anchor, anchor_embed, feature_maps, ego2img, image_wh,
                temp_feature=None, temp_embed=None, temp_valid=None, self_mask=None):
        if self.temporal:
            t = self.temp_attn(feature, temp_feature, query_pos=anchor_embed, key_pos=temp_embed)
            # rows without a previous frame ignore the (zeroed) temporal instances
            feature = feature + torch.where(temp_valid[:, None, None], t, torch.zeros_like(t))
        if self.self_attn is not None:
            feature = feature + self.self_attn(feature, feature, query_pos=anchor_embed, key_pos=anchor_embed,
                                               key_mask=self_mask)
            feature = self.norm_attn(feature)
        kp = self.key_points(anchor, feature)
        agg = self.deformable(feature, anchor_embed, kp, feature_maps, ego2img, image_wh)
        feature = self.norm_ffn(self.ffn(torch.cat([feature, agg], -1)))
        anchor = anchor + self.reg(feature + anchor_embed)
        logits = self.cls(feature)
        quality = self.quality(feature + anchor_embed) if self.quality is not None else None
        return feature, anchor, logits, quality


def warp_boxes(anchor, prev2cur, dt):
    """Move 11-d box anchors of the previous frame into the current ego frame.

    The box first moves by its own velocity for ``dt`` seconds (previous frame's axes),
    then the rigid ego motion ``prev2cur`` [B, 4, 4] maps position, yaw and velocity.
    """
    rot = prev2cur[:, None, :3, :3]
    centre = anchor[..., 0:3] + anchor[..., 8:11] * dt[:, None, None]
    centre = (rot @ centre[..., None]).squeeze(-1) + prev2cur[:, None, :3, 3]
    c, s = prev2cur[:, None, 0, 0], prev2cur[:, None, 1, 0]  # planar rotation of the ego
    sin, cos = anchor[..., 6], anchor[..., 7]
    new_sin = s * cos + c * sin
    new_cos = c * cos - s * sin
    vel = (rot @ anchor[..., 8:11, None]).squeeze(-1)
    return torch.cat([centre, anchor[..., 3:6], new_sin[..., None], new_cos[..., None], vel], -1)


def warp_polylines(anchor, prev2cur):
    """Map flattened ground polylines [B, N, P*2] of the previous frame into the current one."""
    b, n, _ = anchor.shape
    pts = anchor.view(b, n, -1, 2)
    rot = prev2cur[:, None, None, :2, :2]
    out = (rot @ pts[..., None]).squeeze(-1) + prev2cur[:, None, None, :2, 3]
    return out.reshape(b, n, -1)


class SparseHead(nn.Module):
    """Detection (``kind='box'``) or map (``kind='polyline'``) head with its instance bank."""

    def __init__(self, cfg: ModelConfig, kind: str):
        super().__init__()
        d = cfg.embed_dims
        self.kind_name = kind
        if kind == "box":
            hc = cfg.detection
            self.kind = _Kind(BOX_DIM, cfg.num_det_classes, with_quality=True)
            first_self_attn = False  # SparseDrive's detection head starts at "deformable"
            self.anchor_encoder = BoxEncoder(d)
            make_kp = lambda: BoxKeyPoints(d, hc.num_learnable_points)  # noqa: E731
            init = _init_box_anchors(hc.num_anchors, hc.range_xy)
        else:
            hc = cfg.map
            self.kind = _Kind(hc.num_points * 2, cfg.num_map_classes, with_quality=False)
            first_self_attn = True
            self.anchor_encoder = PolylineEncoder(hc.num_points, d)
            make_kp = lambda: PolylineKeyPoints(d, hc.num_points, hc.fix_heights, hc.num_learnable_points)  # noqa: E731
            init = _init_polyline_anchors(hc.num_anchors, hc.num_points, hc.range_x, hc.range_y)
        self.num_anchors, self.num_temporal = hc.num_anchors, hc.num_temporal
        self.confidence_decay = hc.confidence_decay
        self.anchor = nn.Parameter(init)  # learned anchors (SparseDrive: k-means initialised)
        self.register_buffer("init_feature", torch.zeros(hc.num_anchors, d), persistent=False)
        self.layers = nn.ModuleList(
            DecoderLayer(cfg, self.kind, make_kp(), hc, temporal=i > 0, self_attn=i > 0 or first_self_attn)
            for i in range(hc.num_layers)
        )

    def _warp(self, anchor, prev2cur, dt):
        return warp_boxes(anchor, prev2cur, dt) if self.kind_name == "box" else warp_polylines(anchor, prev2cur)

    def forward(self, feature_maps, ego2img, image_wh, bank, prev2cur, dt, valid):
        """bank: dict(feat [B, Nt, D], anchor [B, Nt, A], conf [B, Nt]) already sanitised.

        Returns per-layer (logits, anchor, quality) for the losses, the final instances, and the new bank.
        """
        b = ego2img.shape[0]
        n, nt = self.num_anchors, self.num_temporal
        anchor = self.anchor[None].expand(b, -1, -1)
        feature = self.init_feature[None].expand(b, -1, -1)
        temp_anchor = self._warp(bank["anchor"], prev2cur, dt)
        temp_feature = bank["feat"]
        temp_embed = self.anchor_encoder(temp_anchor)

        outputs = []
        slot = None
        for i, layer in enumerate(self.layers):
            embed = self.anchor_encoder(anchor)
            if i == 0:
                feature, anchor, logits, quality = layer(feature, anchor, embed, feature_maps, ego2img, image_wh)
                outputs.append((logits, anchor, quality))
                # Merge: carried instances first (if any), then the best current ones.
                conf = logits.sigmoid().amax(-1)
                order = conf.topk(n, dim=1).indices
                best, rest = order[:, : n - nt], order[:, n - nt:]
                v3 = valid[:, None, None]
                feature = torch.cat([torch.where(v3, temp_feature, gather_rows(feature, rest)),
                                     gather_rows(feature, best)], 1)
                anchor = torch.cat([torch.where(v3, temp_anchor, gather_rows(anchor, rest)),
                                    gather_rows(anchor, best)], 1)
                ar = torch.arange(n, device=anchor.device)[None].expand(b, -1)
                slot = torch.where((ar < nt) & valid[:, None], ar, torch.full_like(ar, -1))
                continue
            feature, anchor, logits, quality = layer(feature, anchor, embed, feature_maps, ego2img, image_wh,
                                                     temp_feature, temp_embed, valid)
            outputs.append((logits, anchor, quality))

        if len(self.layers) == 1:  # no temporal layer: order is the first layer's
            slot = torch.full((b, n), -1, dtype=torch.long, device=anchor.device)
        # Instance bank update: decayed confidence for carried instances, keep the top Nt.
        conf = logits.sigmoid().amax(-1)
        prev_conf = torch.cat([torch.where(valid[:, None], bank["conf"], torch.zeros_like(bank["conf"])),
                               conf.new_zeros(b, n - nt)], 1)
        bank_conf = torch.maximum(conf, prev_conf * self.confidence_decay)
        keep = bank_conf.topk(nt, dim=1).indices
        new_bank = {
            "feat": gather_rows(feature, keep),
            "anchor": gather_rows(anchor, keep),
            "conf": torch.gather(bank_conf, 1, keep),
        }
        return {
            "layers": outputs,
            "feature": feature,
            "anchor": anchor,
            "embed": self.anchor_encoder(anchor),
            "logits": logits,
            "conf": conf,
            "slot": slot,  # [B, N]: bank slot of a carried instance, -1 for new ones
            "bank_keep": keep,  # [B, Nt]: which instances the new bank holds
            "bank": new_bank,
        }


    def denoise(self, feature_maps, ego2img, image_wh, dn_anchor, dn_valid):
        """Training only (query denoising, Sparse4Dv3 / SparseDrive): the decoder layers refine
        noisy copies of the ground truth ``dn_anchor`` [B, Q, A], attending only to each other
        (``dn_valid`` [B, Q] marks real queries; never to the learned anchors or the carried
        instances, so the ordinary queries' outputs do not change). Returns per-layer
        (logits, anchor, quality) like ``forward``'s ``layers``."""
        b, q = dn_valid.shape
        feature = dn_anchor.new_zeros(b, q, self.init_feature.shape[-1])
        # every row of an attention needs one real key: rows without a query see all of them
        mask = dn_valid | ~dn_valid.any(1, keepdim=True)
        no_temp = torch.zeros(b, dtype=torch.bool, device=dn_valid.device)
        temp = feature.new_zeros(b, 1, feature.shape[-1])
        anchor, outputs = dn_anchor, []
        for i, layer in enumerate(self.layers):
            embed = self.anchor_encoder(anchor)
            extra = () if i == 0 else (temp, temp, no_temp)
            feature, anchor, logits, quality = layer(feature, anchor, embed, feature_maps, ego2img, image_wh,
                                                     *extra, self_mask=mask)
            outputs.append((logits, anchor, quality))
        return outputs


def _init_box_anchors(n: int, range_xy: float) -> torch.Tensor:
    """Deterministic anchors spread over the perception range (until data k-means replace them)."""
    g = torch.Generator().manual_seed(0)
    a = torch.zeros(n, BOX_DIM)
    r = range_xy * torch.sqrt(torch.rand(n, generator=g)) * 0.9
    phi = torch.rand(n, generator=g) * 2 * torch.pi
    a[:, 0], a[:, 1] = r * torch.cos(phi), r * torch.sin(phi)
    a[:, 2] = 0.8
    a[:, 3:6] = torch.log(torch.tensor([4.5, 1.9, 1.6]))
    a[:, 7] = 1.0  # yaw 0
    return a


def _init_polyline_anchors(n: int, p: int, rx: float, ry: float) -> torch.Tensor:
    """Straight polylines of random heading spread over the map range."""
    g = torch.Generator().manual_seed(1)
    t = torch.linspace(-0.5, 0.5, p)
    cx = (torch.rand(n, generator=g) * 2 - 1) * rx
    cy = (torch.rand(n, generator=g) * 2 - 1) * ry
    phi = torch.rand(n, generator=g) * torch.pi
    length = 10 + 20 * torch.rand(n, generator=g)
    x = cx[:, None] + length[:, None] * t * torch.cos(phi)[:, None]
    y = cy[:, None] + length[:, None] * t * torch.sin(phi)[:, None]
    return torch.stack([x, y], -1).reshape(n, p * 2)
