"""Image encoder: ResNet backbone + FPN neck, with torchvision-compatible weights.

``ResNet`` reproduces torchvision's ResNet (v1.5: the stride sits on the 3x3 conv of a
bottleneck) with identical state-dict names, so ImageNet weights saved from torchvision load
directly with :func:`load_torchvision_resnet` / :func:`load_torchvision_resnet_file`.
``base_width`` scales every channel (64 = torchvision). The classification head (``fc``) is
not part of the backbone.

``FPN`` is mmdet's FPN without extra levels (lateral 1x1, nearest top-down, 3x3 outputs; the
same ``lateral_convs.{i}.conv.*`` / ``fpn_convs.{i}.conv.*`` names). It always uses the *last*
``num_levels`` backbone outputs: strides (4, 8, 16, 32) for 4 levels, (8, 16, 32) for 3,
(16, 32) for 2 and (32,) for 1.

``build_image_encoder`` wires them together for multi-camera uint8 frames::

    images [B, Ncam, H, W, 3] uint8 RGB -> [ [B, Ncam, C, H/s, W/s] for s in encoder.strides ]
"""

from __future__ import annotations

import os
from typing import Mapping

import torch
import torch.nn as nn
import torch.nn.functional as F

from prismad.config import BackboneConfig, ModelConfig

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
BACKBONE_STRIDES = (4, 8, 16, 32)


def conv3x3(in_ch: int, out_ch: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False)


def conv1x1(in_ch: int, out_ch: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False)


# ----------------------------------------------------------------------------------------
# ResNet
# ----------------------------------------------------------------------------------------


class BasicBlock(nn.Module):
    """Two 3x3 convs (ResNet-18/34)."""

    expansion = 1

    def __init__(self, in_ch: int, planes: int, stride: int = 1,
                 downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = conv3x3(in_ch, planes, stride)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = conv3x3(planes, planes)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """1x1 reduce, 3x3 (strided), 1x1 expand x4 (ResNet-50/101/152, torchvision v1.5)."""

    expansion = 4

    def __init__(self, in_ch: int, planes: int, stride: int = 1,
                 downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = conv1x1(in_ch, planes)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = conv3x3(planes, planes, stride)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = conv1x1(planes, planes * self.expansion)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


BLOCKS = {"basic": BasicBlock, "bottleneck": Bottleneck}


class ResNet(nn.Module):
    """torchvision-named ResNet trunk returning C2..C5 (strides 4, 8, 16, 32).

    ``cfg.frozen_stages`` follows mmdet: -1 freezes nothing, 0 the stem (conv1/bn1),
    i >= 1 the stem and layer1..layer{i}. Frozen parameters have ``requires_grad=False`` and
    their BatchNorms stay in eval mode (running statistics untouched) even under ``train()``.
    """

    def __init__(self, cfg: BackboneConfig, zero_init_residual: bool = False):
        super().__init__()
        if cfg.block not in BLOCKS:
            raise ValueError(f"backbone.block must be one of {sorted(BLOCKS)}, got {cfg.block!r}")
        if len(cfg.layers) != 4:
            raise ValueError(f"backbone.layers must have 4 entries, got {tuple(cfg.layers)}")
        if not -1 <= cfg.frozen_stages <= 4:
            raise ValueError(f"backbone.frozen_stages must be in -1..4, got {cfg.frozen_stages}")
        block = BLOCKS[cfg.block]
        width = cfg.base_width
        self.frozen_stages = cfg.frozen_stages
        self.folded = False  # BatchNorms folded into the convolutions (fold_batchnorm)

        self.conv1 = nn.Conv2d(3, width, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)

        self.in_ch = width
        self.out_channels: list[int] = []
        for i, depth in enumerate(cfg.layers):
            planes = width * 2**i
            layer = self._make_layer(block, planes, depth, stride=1 if i == 0 else 2)
            setattr(self, f"layer{i + 1}", layer)
            self.out_channels.append(planes * block.expansion)
        del self.in_ch
        self.strides = list(BACKBONE_STRIDES)

        self._init_weights(zero_init_residual)
        self._freeze_stages()

    def _make_layer(self, block, planes: int, depth: int, stride: int) -> nn.Sequential:
        downsample = None
        if stride != 1 or self.in_ch != planes * block.expansion:
            downsample = nn.Sequential(
                conv1x1(self.in_ch, planes * block.expansion, stride),
                nn.BatchNorm2d(planes * block.expansion),
            )
        blocks = [block(self.in_ch, planes, stride, downsample)]
        self.in_ch = planes * block.expansion
        blocks += [block(self.in_ch, planes) for _ in range(1, depth)]
        return nn.Sequential(*blocks)

    def _init_weights(self, zero_init_residual: bool) -> None:
        # torchvision's initialisation
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        if zero_init_residual:  # each residual branch starts as zero, the block as identity
            for m in self.modules():
                if isinstance(m, Bottleneck):
                    nn.init.zeros_(m.bn3.weight)
                elif isinstance(m, BasicBlock):
                    nn.init.zeros_(m.bn2.weight)

    def _frozen_modules(self) -> list[nn.Module]:
        if self.frozen_stages < 0:
            return []
        return [self.conv1, self.bn1] + [
            getattr(self, f"layer{i}") for i in range(1, self.frozen_stages + 1)
        ]

    def _freeze_stages(self) -> None:
        for m in self._frozen_modules():
            m.eval()
            for p in m.parameters():
                p.requires_grad_(False)

    def train(self, mode: bool = True) -> "ResNet":
        if mode and self.folded:
            raise RuntimeError("this ResNet's BatchNorms are folded into its convolutions "
                               "(fold_batchnorm): it is for inference only")
        super().train(mode)
        self._freeze_stages()  # frozen BatchNorms stay in eval mode
        return self

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        outs = []
        for layer in (self.layer1, self.layer2, self.layer3, self.layer4):
            x = layer(x)
            outs.append(x)
        return outs


def _folded_conv(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> nn.Conv2d:
    """``conv`` followed by ``bn`` (eval mode: running statistics) as one conv with a bias."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    out = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride,
                    conv.padding, conv.dilation, conv.groups, bias=True,
                    padding_mode=conv.padding_mode).to(conv.weight.device, conv.weight.dtype)
    bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
    with torch.no_grad():
        out.weight.copy_(conv.weight * scale.view(-1, 1, 1, 1))
        out.bias.copy_((bias - bn.running_mean) * scale + bn.bias)
    return out


@torch.no_grad()
def fold_batchnorm(backbone: ResNet) -> int:
    """Fold every BatchNorm of ``backbone`` into the convolution before it, in place; returns
    how many were folded. Inference only: the running statistics become part of the weights,
    and ``train()`` raises afterwards. The same function, computed with one operation fewer
    per conv (the paper backbone's BatchNorms were ~5 % of its time here: ``prismad bench
    fps``, docs/ARCHITECTURE.md "Inference speed")."""
    n = 0
    for module in backbone.modules():
        for conv_name, bn_name in (("conv1", "bn1"), ("conv2", "bn2"), ("conv3", "bn3")):
            conv, bn = getattr(module, conv_name, None), getattr(module, bn_name, None)
            if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                setattr(module, conv_name, _folded_conv(conv, bn))
                setattr(module, bn_name, nn.Identity())
                n += 1
        if (isinstance(module, nn.Sequential) and len(module) == 2
                and isinstance(module[0], nn.Conv2d) and isinstance(module[1], nn.BatchNorm2d)):
            module[0] = _folded_conv(module[0], module[1])  # a downsample branch
            module[1] = nn.Identity()
            n += 1
    backbone.folded = True
    return n


# ----------------------------------------------------------------------------------------
# Loading torchvision weights
# ----------------------------------------------------------------------------------------


def _format_keys(keys: list[str], limit: int = 10) -> str:
    shown = ", ".join(keys[:limit])
    return shown + (f", ... ({len(keys) - limit} more)" if len(keys) > limit else "")


def load_torchvision_resnet(model: ResNet, state_dict: Mapping[str, torch.Tensor]) -> None:
    """Load a torchvision-named ResNet state dict into ``model`` (in place).

    ``fc.*`` keys (the ImageNet classifier) are ignored. Anything else must match exactly:
    an unexpected key, a missing key or a shape mismatch raises ``ValueError`` naming the
    key(s). The one exception is BatchNorm's ``num_batches_tracked`` counter, which older
    checkpoints (e.g. torchvision's original ``resnet50-19c8e357.pth``) lack; a missing one
    keeps the model's current value, as ``nn.BatchNorm2d`` itself does.
    """
    own = model.state_dict()
    given = {k: v for k, v in state_dict.items() if not k.startswith("fc.")}

    unexpected = sorted(set(given) - set(own))
    missing = sorted(k for k in set(own) - set(given) if not k.endswith("num_batches_tracked"))
    mismatched = sorted(
        f"{k} (checkpoint {list(given[k].shape)}, model {list(own[k].shape)})"
        for k in set(given) & set(own)
        if tuple(given[k].shape) != tuple(own[k].shape)
    )
    problems = []
    if unexpected:
        problems.append(f"unexpected key(s): {_format_keys(unexpected)}")
    if missing:
        problems.append(f"missing key(s): {_format_keys(missing)}")
    if mismatched:
        problems.append(f"shape mismatch: {_format_keys(mismatched)}")
    if problems:
        raise ValueError("cannot load torchvision ResNet weights: " + "; ".join(problems))

    full = {k: given.get(k, own[k]) for k in own}
    model.load_state_dict(full, strict=True)


def load_torchvision_resnet_file(model: ResNet, path: str | os.PathLike) -> None:
    """Load torchvision ResNet weights from a ``.pth``/``.pt`` or ``.safetensors`` file."""
    path = os.fspath(path)
    if path.endswith(".safetensors"):
        from safetensors.torch import load_file

        state_dict = load_file(path, device="cpu")
    elif path.endswith((".pth", ".pt")):
        state_dict = torch.load(path, map_location="cpu", weights_only=True)
    else:
        raise ValueError(f"{path}: expected a .pth, .pt or .safetensors file")
    if not isinstance(state_dict, Mapping):
        raise ValueError(f"{path}: expected a state dict, got {type(state_dict).__name__}")
    load_torchvision_resnet(model, state_dict)


# ----------------------------------------------------------------------------------------
# FPN
# ----------------------------------------------------------------------------------------


class ConvModule(nn.Module):
    """A conv with bias, wrapped so the keys read ``<name>.conv.*`` like mmcv's ConvModule."""

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int):
        super().__init__()
        self.conv = nn.Conv2d(in_ch, out_ch, kernel_size, padding=kernel_size // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class FPN(nn.Module):
    """Feature pyramid over the last ``num_levels`` of the given backbone levels.

    ``in_channels`` lists *all* backbone outputs (finest first, e.g. C2..C5) and ``forward``
    takes all of them; only the last ``num_levels`` are used. ``strides`` holds the output
    strides given the backbone's ``in_strides``.
    """

    def __init__(self, in_channels: list[int], out_channels: int, num_levels: int,
                 in_strides: tuple[int, ...] = BACKBONE_STRIDES):
        super().__init__()
        if not 1 <= num_levels <= len(in_channels):
            raise ValueError(f"num_levels must be in 1..{len(in_channels)}, got {num_levels}")
        if len(in_strides) != len(in_channels):
            raise ValueError("in_strides and in_channels must have the same length")
        self.num_inputs = len(in_channels)
        self.num_levels = num_levels
        self.start = self.num_inputs - num_levels
        self.in_channels = list(in_channels)
        self.out_channels = out_channels
        self.strides = list(in_strides[self.start:])
        used = in_channels[self.start:]
        self.lateral_convs = nn.ModuleList(ConvModule(c, out_channels, 1) for c in used)
        self.fpn_convs = nn.ModuleList(ConvModule(out_channels, out_channels, 3) for _ in used)
        for m in self.modules():  # mmdet's FPN init
            if isinstance(m, nn.Conv2d):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, feats: list[torch.Tensor]) -> list[torch.Tensor]:
        if len(feats) != self.num_inputs:
            raise ValueError(f"FPN expects {self.num_inputs} feature maps, got {len(feats)}")
        feats = feats[self.start:]
        laterals = [conv(f) for conv, f in zip(self.lateral_convs, feats)]
        for i in range(len(laterals) - 1, 0, -1):  # top-down
            laterals[i - 1] = laterals[i - 1] + F.interpolate(
                laterals[i], size=laterals[i - 1].shape[-2:], mode="nearest")
        return [conv(x) for conv, x in zip(self.fpn_convs, laterals)]


# ----------------------------------------------------------------------------------------
# Multi-camera image encoder
# ----------------------------------------------------------------------------------------


class ImageEncoder(nn.Module):
    """uint8 RGB frames [B, Ncam, H, W, 3] -> FPN features, a list of [B, Ncam, C, h, w].

    Normalisation (ImageNet mean/std on 0..255 values) happens inside, so raw camera frames
    go straight in. ``strides`` and ``out_channels`` describe the returned levels.
    """

    def __init__(self, backbone: ResNet, neck: FPN):
        super().__init__()
        self.backbone = backbone
        self.neck = neck
        mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32).view(1, 3, 1, 1) * 255.0
        std = torch.tensor(IMAGENET_STD, dtype=torch.float32).view(1, 3, 1, 1) * 255.0
        self.register_buffer("mean", mean, persistent=False)
        self.register_buffer("std", std, persistent=False)

    @property
    def strides(self) -> list[int]:
        return self.neck.strides

    @property
    def out_channels(self) -> int:
        return self.neck.out_channels

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        if images.dim() != 5 or images.shape[-1] != 3:
            raise ValueError(f"images: expected [B, Ncam, H, W, 3], got {list(images.shape)}")
        b, n = images.shape[:2]
        x = images.flatten(0, 1).permute(0, 3, 1, 2).to(torch.float32)  # [B*N, 3, H, W]
        x = (x - self.mean) / self.std
        feats = self.neck(self.backbone(x))
        return [f.unflatten(0, (b, n)) for f in feats]


def build_image_encoder(cfg: ModelConfig) -> ImageEncoder:
    backbone = ResNet(cfg.backbone)
    neck = FPN(backbone.out_channels, cfg.neck.out_channels, cfg.neck.num_levels)
    return ImageEncoder(backbone, neck)
