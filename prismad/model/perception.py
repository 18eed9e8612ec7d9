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
from prismad.model.layers import FFN, Attention, BoxEncoder, PolylineEncoder, exporting, gather_rows, mlp

# Fixed key points of a box, as fractions of its size (SparseDrive's seven: centre + faces).
_BOX_FIX_POINTS = torch.tensor(
    [[0, 0, 0], [0.45, 0, 0], [-0.45, 0, 0], [0, 0.45, 0], [0, -0.45, 0], [0, 0, 0.45], [0, 0, -0.45]],
    dtype=torch.float32,
)


DEFORMABLE_IMPLS = ("fast", "fast_grid", "reference")


def feature_table(feature_maps) -> tuple[torch.Tensor, tuple[tuple[int, int], ...]]:
    """The image features as one channels-last table for :class:`DeformableAggregation`'s
    fast path: rows ``((b * Ncam + cam) * S + level offset + y * w + x)``, ``S`` the pixels of
    all levels of one camera, columns the channels; and the ``(h, w)`` of each level.

    The encoder's features are channels-last in memory already (the uint8 NHWC frames make
    every convolution run and return NHWC), so each level is a view and the one copy is the
    concatenation; the model builds the table once per frame for both sparse heads."""
    b, ncam, c = feature_maps[0].shape[:3]
    parts = [f.permute(0, 1, 3, 4, 2).reshape(b, ncam, -1, c) for f in feature_maps]
    table = torch.cat(parts, 2) if len(parts) > 1 else parts[0]
    return table.reshape(-1, c), tuple((int(f.shape[-2]), int(f.shape[-1])) for f in feature_maps)


def aggregation_table(feature_maps):
    """What the fast aggregation reads, built once per frame for both heads:
    :func:`feature_table` eagerly, :func:`feature_planes` while exporting to ONNX."""
    return feature_planes(feature_maps) if exporting() else feature_table(feature_maps)


def feature_planes(feature_maps) -> tuple[list[torch.Tensor], tuple[tuple[int, int], ...]]:
    """The image features as one image per level for the ONNX form of
    :class:`DeformableAggregation`'s fast path: ``[1, C, 1 + B * Ncam * (h + 1), w]``, the
    (batch, camera) maps stacked top to bottom, each followed by a zero row, below one leading
    zero row (so a bilinear corner just outside a camera reads zero, as zero padding would);
    and the ``(h, w)`` of each level."""
    planes = []
    for f in feature_maps:
        b, ncam, c, h, w = f.shape
        p = F.pad(f, (0, 0, 0, 1)).permute(2, 0, 1, 3, 4).reshape(1, c, b * ncam * (h + 1), w)
        planes.append(F.pad(p, (0, 0, 1, 0)))
    return planes, tuple((int(f.shape[-2]), int(f.shape[-1])) for f in feature_maps)


class DeformableAggregation(nn.Module):
    """Samples multi-view, multi-level image features at projected 3D key points.

    Each instance predicts softmax weights over (camera, level, point) per channel group from
    its feature, its anchor embedding and a camera embedding; features are sampled bilinearly
    (``grid_sample``'s zero padding, ``align_corners=False``) and summed with those weights.
    Pure PyTorch (no custom kernel).

    ``impl``:

    - ``"reference"``: the original formulation, kept for the parity tests: ``grid_sample`` of
      every key point in every camera at every level, then an ``einsum`` with the weights
      (which copies the whole sampled tensor [B, Ncam, C, N, P] per level).
    - ``"fast"`` (default), the same sums: a key point that projects behind a camera or
      outside it (beyond the bilinear footprint of the coarsest level) contributes exactly zero
      there, and most points are seen by one or two of the six cameras, so only the visible
      (point, camera) pairs are sampled. Their bilinear corners (``grid_sample``'s own
      arithmetic: ``ix = (gx + 1) * w / 2 - 0.5``, corners outside a level weigh 0) and the
      softmax weights become per-row weights of one ``embedding_bag`` over the channels-last
      feature table (:func:`feature_table`), one bag per (channel group, instance): gather,
      weight and sum in one kernel, nothing [B, Ncam, C, N, P]-sized is materialised. The
      weight logits use the linearity of ``weights_fc`` (``W (f + a + cam) = W (f + a) + W cam``):
      one [B, N, D] and one [B, Ncam, D] product instead of [B, N, Ncam, D]; and the softmax
      is never formed over all (camera, level, point) logits ``wf[n, q] + wc[cam, q]``: its
      normaliser factorises as ``sum_q exp(wf[n, q] + m[q]) * sum_cam exp(wc[cam, q] - m[q])``
      (``m[q] = max_cam wc[cam, q]``, so ``max_q wf[n, q] + m[q]`` is the largest logit and the
      stabiliser of the plain softmax), ``Ncam`` times fewer exponentials, and only the
      visible samples' weights are computed from it. While exporting
      to ONNX (``embedding_bag`` has no fused ONNX form), or with ``"fast_grid"`` (the
      export's formulation run eagerly, for its tests), the same visible samples go through
      one ``GridSample`` per level on :func:`feature_planes` (every (batch, camera) map
      stacked into one image with zero rows between them, so each sample is one bilinear
      lookup of C channels, nothing per corner materialised) ``-> Mul`` (softmax weights per
      group) ``-> Add`` (over the levels, into one running sum: no [L, C, K] stack) ``->
      ScatterND(add)`` (into the instances). Both paths gather each sample's logits as two
      rows of (level, group) values (one per instance and point, one per camera and point),
      not element by element.
    """

    def __init__(self, dims: int, num_groups: int, num_cams: int, num_levels: int, num_points: int,
                 impl: str = "fast"):
        super().__init__()
        self.dims, self.num_groups = dims, num_groups
        self.num_cams, self.num_levels, self.num_points = num_cams, num_levels, num_points
        self.camera_encoder = mlp(12, dims, dims, num_hidden=1)
        self.weights_fc = nn.Linear(dims, num_groups * num_levels * num_points)
        self.output_proj = nn.Linear(dims, dims)
        self.impl = impl

    @property
    def impl(self) -> str:
        return self._impl

    @impl.setter
    def impl(self, value: str) -> None:
        if value not in DEFORMABLE_IMPLS:
            raise ValueError(f"impl must be one of {DEFORMABLE_IMPLS}, got {value!r}")
        self._impl = value

    def forward(self, feature, anchor_embed, key_points, feature_maps, ego2img, image_wh, table=None):
        """feature/anchor_embed [B, N, D]; key_points [B, N, P, 3] (ego frame);
        feature_maps: list over levels of [B, Ncam, C, h, w]; ego2img [B, Ncam, 4, 4];
        ``table``: :func:`feature_table` of ``feature_maps`` if the caller has it (fast path)."""
        if self._impl == "reference":
            return self._forward_reference(feature, anchor_embed, key_points, feature_maps, ego2img, image_wh)
        planes = self._impl == "fast_grid" or exporting()
        if table is None or planes != isinstance(table[0], (list, tuple)):
            table = feature_planes(feature_maps) if planes else feature_table(feature_maps)
        return self._forward_fast(feature, anchor_embed, key_points, table, ego2img, image_wh)

    def _camera_embed(self, ego2img, image_wh):
        b = ego2img.shape[0]
        w_img, h_img = image_wh
        # Camera embedding from the resolution-normalised projection (first 3 rows).
        scale = torch.tensor([1.0 / w_img, 1.0 / h_img, 1.0, 1.0], dtype=ego2img.dtype, device=ego2img.device)
        proj = (ego2img * scale[:, None])[:, :, :3, :].reshape(b, self.num_cams, 12)
        return self.camera_encoder(proj)  # [B, Ncam, D]

    def _grid(self, key_points, ego2img, image_wh, with_front: bool = False):
        """Key points in every camera, normalised to [-1, 1] (``grid_sample``'s convention),
        [B, Ncam, N * P, 2]; points behind (or on) the image plane are put at -2 (outside).
        ``with_front``: instead the grid as projected and the mask [B, Ncam, N * P] of the
        points in front (for a caller that drops the others)."""
        b, n, npts, _ = key_points.shape
        ncam = self.num_cams
        w_img, h_img = image_wh
        pts = key_points.reshape(b, 1, n * npts, 3)
        pts_h = torch.cat([pts, torch.ones_like(pts[..., :1])], -1)
        # one broadcast MatMul with the projections' first three rows (u, v, depth)
        cam_pts = pts_h @ ego2img[:, :, :3].transpose(-1, -2)  # [B, Ncam, N * P, 3]
        depth = cam_pts[..., 2]
        uv = cam_pts[..., :2] / depth.clamp(min=1e-5)[..., None]
        grid = torch.stack([uv[..., 0] / w_img * 2 - 1, uv[..., 1] / h_img * 2 - 1], -1)
        front = depth > 0.1
        if with_front:  # the caller keeps only points in front: no need to move the others
            return grid, front
        # Points behind (or on) the image plane must not sample anything: push them outside.
        return torch.where(front[..., None], grid, torch.full_like(grid, -2.0))

    def _forward_reference(self, feature, anchor_embed, key_points, feature_maps, ego2img, image_wh):
        b, n, _ = feature.shape
        ncam, nlev, npts, g = self.num_cams, self.num_levels, self.num_points, self.num_groups
        cam_embed = self._camera_embed(ego2img, image_wh)  # [B, Ncam, D]
        query = (feature + anchor_embed)[:, :, None] + cam_embed[:, None]  # [B, N, Ncam, D]
        weights = self.weights_fc(query).view(b, n, ncam, g, nlev, npts)
        weights = weights.permute(0, 1, 3, 2, 4, 5).reshape(b, n, g, ncam * nlev * npts)
        weights = weights.softmax(-1).view(b, n, g, ncam, nlev, npts)

        # Project key points into every camera: [B, Ncam, N * P, 2] in [-1, 1].
        grid = self._grid(key_points, ego2img, image_wh).reshape(b * ncam, n * npts, 1, 2)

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

    def _forward_fast(self, feature, anchor_embed, key_points, table, ego2img, image_wh):
        data, level_hw = table
        planes = data if isinstance(data, (list, tuple)) else None  # feature_planes
        b, n, npts, _ = key_points.shape
        ncam, nlev, g, c = self.num_cams, self.num_levels, self.num_groups, self.dims
        cg, lp = c // g, nlev * npts
        dev = feature.device
        # softmax weights over (camera, level, point) per group of the logits wf + wc, without
        # forming the [B, N, G, Ncam * L * P] tensor: only the visible samples' weights are
        # needed, and the normaliser factorises over the cameras (see the docstring)
        cam_embed = self._camera_embed(ego2img, image_wh)
        wf = self.weights_fc(feature + anchor_embed).view(b, n, g, lp)
        wc = F.linear(cam_embed, self.weights_fc.weight).view(b, ncam, g, lp)
        m2 = wc.detach().amax(1)  # [B, G, LP]; the stabilisers are constants (as in softmax)
        e2 = (wc - m2[:, None]).exp().sum(1)  # [B, G, LP]
        t = wf + m2[:, None]  # [B, N, G, LP]; max over LP = the max logit over (camera, LP)
        lmax = t.detach().amax(-1, keepdim=True)
        den = ((t - lmax).exp() * e2[:, None]).sum(-1)  # [B, N, G]

        grid, front = self._grid(key_points, ego2img, image_wh, with_front=True)  # [B, Ncam, N * P, 2]
        gx, gy = grid[..., 0], grid[..., 1]
        # a sample touches some level iff it touches the coarsest one: |g| < 1 + 1 / size
        # (bilinear footprint with align_corners=False); a margin keeps borderline points in
        # (their corners outside a level weigh 0 below)
        h_min, w_min = min(h for h, _ in level_hw), min(w for _, w in level_hw)
        mx, my = 1.0 + 1.5 / w_min, 1.0 + 1.5 / h_min
        vis = front & (gx > -mx) & (gx < mx) & (gy > -my) & (gy < my)
        # the visible (b, n, p, cam) in that order: the samples of each instance are adjacent
        vis = vis.view(b, ncam, n, npts).permute(0, 2, 3, 1)
        idx = vis.nonzero()
        kb, kn, kp, kc = idx.unbind(1)
        k = idx.shape[0]
        sg = grid.reshape(-1, 2).index_select(0, (kb * ncam + kc) * (n * npts) + kn * npts + kp)
        sgx, sgy = sg[:, 0], sg[:, 1]
        # each sample's weights [K, L, G]: exp(wf + wc - max) / normaliser of its instance; the
        # logits laid out with one row of (level, group) per (instance, point) and per
        # (camera, point), so each sample gathers two rows (not L * G single elements)
        inst = kb * n + kn
        wf_rows = wf.view(b, n, g, nlev, npts).permute(0, 1, 4, 3, 2).reshape(b * n * npts, nlev * g)
        wc_rows = wc.view(b, ncam, g, nlev, npts).permute(0, 1, 4, 3, 2).reshape(b * ncam * npts, nlev * g)
        lf = wf_rows.index_select(0, inst * npts + kp).view(k, nlev, g)
        lc = wc_rows.index_select(0, (kb * ncam + kc) * npts + kp).view(k, nlev, g)
        inst_max = lmax.reshape(b * n, g).index_select(0, inst)[:, None]  # [K, 1, G]
        inst_den = den.reshape(b * n, g).index_select(0, inst)[:, None]
        satt = (lf + lc - inst_max).exp() / inst_den

        if planes is not None:
            # ONNX: per level one GridSample of the visible samples on the cameras' maps stacked
            # into one image (feature_planes) -> weights per group, summed over the levels ->
            # ScatterND(add) into the instances
            cam_index = (kb * ncam + kc).to(sgy.dtype)
            wts = satt.reshape(k, nlev * g).transpose(0, 1).reshape(nlev, g, 1, k).to(planes[0].dtype)
            acc = None  # sum over the levels of the samples weighted per group, [G, C / G, K]
            for lev, ((h, w), plane) in enumerate(zip(level_hw, planes)):
                iy = (sgy + 1) * (h / 2) - 0.5
                # a sample whose two corner rows both lie outside its camera weighs 0; one
                # corner row outside reads a zero separator row, as zero padding would
                tall = (iy + 1.5 + cam_index * (h + 1)) * (2.0 / plane.shape[2]) - 1
                gy = torch.where((iy > -1) & (iy < h), tall, torch.full_like(tall, -2.0))
                grid = torch.stack([sgx, gy], -1).view(1, k, 1, 2).to(plane.dtype)
                sampled = F.grid_sample(plane, grid, mode="bilinear", padding_mode="zeros",
                                        align_corners=False)  # [1, C, K, 1]
                term = sampled.view(g, cg, k) * wts[lev]
                acc = term if acc is None else acc + term
            per_sample = acc.reshape(c, k).transpose(0, 1)
            out = per_sample.new_zeros(b * n, c).index_add(0, inst, per_sample).view(b, n, c)
        else:
            # bilinear corners per level, as grid_sample computes them (zero padding)
            s_tot = sum(h * w for h, w in level_hw)
            cam_row = (kb * ncam + kc) * s_tot
            rows, bws, off = [], [], 0
            for h, w in level_hw:
                ix = (sgx + 1) * (w / 2) - 0.5
                iy = (sgy + 1) * (h / 2) - 0.5
                x0f, y0f = ix.floor(), iy.floor()
                wx1, wy1 = ix - x0f, iy - y0f
                wx0, wy0 = 1 - wx1, 1 - wy1
                x0, y0 = x0f.long(), y0f.long()
                xs = torch.stack([x0, x0 + 1, x0, x0 + 1], 1)
                ys = torch.stack([y0, y0, y0 + 1, y0 + 1], 1)
                bw = torch.stack([wy0 * wx0, wy0 * wx1, wy1 * wx0, wy1 * wx1], 1)
                inside = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
                bws.append(torch.where(inside, bw, torch.zeros_like(bw)))
                rows.append(cam_row[:, None] + off + ys.clamp(0, h - 1) * w + xs.clamp(0, w - 1))
                off += h * w
            rows = torch.stack(rows, 1)  # [K, L, 4] table rows
            bw = torch.stack(bws, 1)  # [K, L, 4] bilinear weights (0 outside a level)
            # one bag per (group, instance), bags in (group, b, n) order; rows of C/G channels
            groups = torch.arange(g, device=dev)
            ind = rows[None] * g + groups[:, None, None, None]  # [G, K, L, 4]
            psw = satt.permute(2, 0, 1)[..., None] * bw[None]  # [G, K, L, 4]
            counts = vis.sum((2, 3)).reshape(-1)  # samples per instance
            starts = counts.cumsum(0) - counts
            bags = (groups[:, None] * (k * nlev * 4) + starts[None] * (nlev * 4)).reshape(-1)
            out = F.embedding_bag(ind.reshape(-1), data.reshape(-1, cg), bags, mode="sum",
                                  per_sample_weights=psw.reshape(-1).to(data.dtype))
            out = out.view(g, b, n, cg).permute(1, 2, 0, 3).reshape(b, n, c)
        return self.output_proj(out.to(feature.dtype))


def set_deformable_impl(module: nn.Module, impl: str) -> int:
    """Switch every :class:`DeformableAggregation` under ``module`` to ``impl``; returns how many."""
    count = 0
    for m in module.modules():
        if isinstance(m, DeformableAggregation):
            m.impl = impl
            count += 1
    return count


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
                temp_feature=None, temp_embed=None, temp_valid=None, self_mask=None, table=None):
        if self.temporal:
            t = self.temp_attn(feature, temp_feature, query_pos=anchor_embed, key_pos=temp_embed)
            # rows without a previous frame ignore the (zeroed) temporal instances
            feature = feature + torch.where(temp_valid[:, None, None], t, torch.zeros_like(t))
        if self.self_attn is not None:
            feature = feature + self.self_attn(feature, feature, query_pos=anchor_embed, key_pos=anchor_embed,
                                               key_mask=self_mask)
            feature = self.norm_attn(feature)
        kp = self.key_points(anchor, feature)
        agg = self.deformable(feature, anchor_embed, kp, feature_maps, ego2img, image_wh, table=table)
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

    @property
    def needs_table(self) -> bool:
        """Whether some layer's deformable aggregation reads :func:`feature_table`."""
        return any(layer.deformable.impl != "reference" for layer in self.layers)

    def _warp(self, anchor, prev2cur, dt):
        return warp_boxes(anchor, prev2cur, dt) if self.kind_name == "box" else warp_polylines(anchor, prev2cur)

    def forward(self, feature_maps, ego2img, image_wh, bank, prev2cur, dt, valid, table=None):
        """bank: dict(feat [B, Nt, D], anchor [B, Nt, A], conf [B, Nt]) already sanitised;
        ``table``: :func:`feature_table` of ``feature_maps`` (built here when not given).

        Returns per-layer (logits, anchor, quality) for the losses, the final instances, and the new bank.
        """
        b = ego2img.shape[0]
        n, nt = self.num_anchors, self.num_temporal
        anchor = self.anchor[None].expand(b, -1, -1)
        feature = self.init_feature[None].expand(b, -1, -1)
        temp_anchor = self._warp(bank["anchor"], prev2cur, dt)
        temp_feature = bank["feat"]
        temp_embed = self.anchor_encoder(temp_anchor)

        if table is None and self.needs_table:
            table = aggregation_table(feature_maps)
        outputs = []
        slot = None
        for i, layer in enumerate(self.layers):
            embed = self.anchor_encoder(anchor)
            if i == 0:
                feature, anchor, logits, quality = layer(feature, anchor, embed, feature_maps, ego2img, image_wh,
                                                         table=table)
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
                                                     temp_feature, temp_embed, valid, table=table)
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
        table = aggregation_table(feature_maps) if self.needs_table else None
        for i, layer in enumerate(self.layers):
            embed = self.anchor_encoder(anchor)
            extra = () if i == 0 else (temp, temp, no_temp)
            feature, anchor, logits, quality = layer(feature, anchor, embed, feature_maps, ego2img, image_wh,
                                                     *extra, self_mask=mask, table=table)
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
