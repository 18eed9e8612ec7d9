"""ResNet/FPN image encoder: torchvision key compatibility, loading, shapes, freezing."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from prismad.config import BackboneConfig, get_config
from prismad.model.backbone import (
    FPN,
    ResNet,
    build_image_encoder,
    load_torchvision_resnet,
    load_torchvision_resnet_file,
)


def _bn(prefix: str, ch: int) -> dict[str, list[int]]:
    return {f"{prefix}.weight": [ch], f"{prefix}.bias": [ch], f"{prefix}.running_mean": [ch],
            f"{prefix}.running_var": [ch], f"{prefix}.num_batches_tracked": []}


def torchvision_resnet_keys(layers, bottleneck: bool) -> dict[str, list[int]]:
    """Key -> shape of torchvision's resnet{18,34,50,...}().state_dict(), without ``fc``.

    Written from torchvision's structure: 7x7 stem of 64 channels; stage i has planes
    64 * 2**i; bottleneck (expansion 4) = conv1 1x1, conv2 3x3, conv3 1x1; basic = two 3x3;
    the first block of a stage has a ``downsample`` (1x1 conv, BN) when the stride or the
    width changes.
    """
    keys = {"conv1.weight": [64, 3, 7, 7], **_bn("bn1", 64)}
    expansion = 4 if bottleneck else 1
    in_ch = 64
    for i, depth in enumerate(layers):
        planes = 64 * 2**i
        out_ch = planes * expansion
        for j in range(depth):
            p = f"layer{i + 1}.{j}"
            if bottleneck:
                convs = [[planes, in_ch, 1, 1], [planes, planes, 3, 3], [out_ch, planes, 1, 1]]
            else:
                convs = [[planes, in_ch, 3, 3], [planes, planes, 3, 3]]
            for k, shape in enumerate(convs, start=1):
                keys[f"{p}.conv{k}.weight"] = shape
                keys.update(_bn(f"{p}.bn{k}", shape[0]))
            if j == 0 and (i > 0 or in_ch != out_ch):
                keys[f"{p}.downsample.0.weight"] = [out_ch, in_ch, 1, 1]
                keys.update(_bn(f"{p}.downsample.1", out_ch))
            in_ch = out_ch
    return keys


def _shapes(model) -> dict[str, list[int]]:
    return {k: list(v.shape) for k, v in model.state_dict().items()}


def _resnet50(device="meta") -> ResNet:
    with torch.device(device):
        return ResNet(BackboneConfig(block="bottleneck", layers=(3, 4, 6, 3), base_width=64))


def _resnet18() -> ResNet:
    return ResNet(BackboneConfig(block="basic", layers=(2, 2, 2, 2), base_width=64))


def _random_state(keys: dict[str, list[int]], seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    out = {}
    for k, shape in keys.items():
        if k.endswith("num_batches_tracked"):
            out[k] = torch.tensor(7, dtype=torch.long)
        else:
            out[k] = torch.randn(shape, generator=g)
    return out


# -- (a), (b) torchvision key compatibility --------------------------------------------------


def test_resnet50_keys_match_torchvision():
    model = _resnet50()
    assert _shapes(model) == torchvision_resnet_keys((3, 4, 6, 3), bottleneck=True)
    sd = model.state_dict()
    assert list(sd["layer4.2.bn3.running_var"].shape) == [2048]
    assert list(sd["layer1.0.downsample.0.weight"].shape) == [256, 64, 1, 1]
    assert list(sd["layer1.0.downsample.1.running_var"].shape) == [256]
    assert list(sd["conv1.weight"].shape) == [64, 3, 7, 7]
    assert list(sd["layer3.5.conv2.weight"].shape) == [256, 256, 3, 3]
    assert not any(k.startswith("fc.") for k in sd)
    assert len(sd) == 318  # 53 convs + 53 BNs x 5 entries; torchvision adds fc.weight, fc.bias
    assert model.out_channels == [256, 512, 1024, 2048]
    n_params = sum(p.numel() for p in model.parameters())
    assert n_params == 25_557_032 - 2048 * 1000 - 1000  # resnet50 minus fc


def test_resnet18_keys_match_torchvision():
    model = _resnet18()
    assert _shapes(model) == torchvision_resnet_keys((2, 2, 2, 2), bottleneck=False)
    sd = model.state_dict()
    assert "layer1.0.downsample.0.weight" not in sd  # 64 -> 64, stride 1: no projection
    assert list(sd["layer2.0.downsample.0.weight"].shape) == [128, 64, 1, 1]
    assert list(sd["layer4.1.bn2.running_var"].shape) == [512]
    assert model.out_channels == [64, 128, 256, 512]
    assert sum(p.numel() for p in model.parameters()) == 11_689_512 - 512 * 1000 - 1000


def test_base_width_scales_channels():
    model = ResNet(BackboneConfig(block="bottleneck", layers=(1, 1, 1, 1), base_width=16))
    assert model.out_channels == [64, 128, 256, 512]
    assert list(model.conv1.weight.shape) == [16, 3, 7, 7]


# -- (c), (d) the loader ------------------------------------------------------------------


def test_loader_accepts_torchvision_names_and_ignores_fc():
    model = _resnet18()
    state = _random_state(torchvision_resnet_keys((2, 2, 2, 2), bottleneck=False))
    state["fc.weight"] = torch.randn(1000, 512)
    state["fc.bias"] = torch.randn(1000)
    load_torchvision_resnet(model, state)
    sd = model.state_dict()
    for k, v in sd.items():
        assert torch.equal(v, state[k]), k
    assert not hasattr(model, "fc")


def test_loader_tolerates_missing_num_batches_tracked():
    model = _resnet18()
    state = _random_state(torchvision_resnet_keys((2, 2, 2, 2), bottleneck=False))
    state = {k: v for k, v in state.items() if not k.endswith("num_batches_tracked")}
    load_torchvision_resnet(model, state)
    assert torch.equal(model.layer1[0].conv1.weight, state["layer1.0.conv1.weight"])
    assert int(model.bn1.num_batches_tracked) == 0  # the model's own counter is kept


def test_loader_rejects_renamed_key():
    model = _resnet18()
    state = _random_state(torchvision_resnet_keys((2, 2, 2, 2), bottleneck=False))
    state["layer1.0.convX.weight"] = state.pop("layer1.0.conv1.weight")
    with pytest.raises(ValueError) as err:
        load_torchvision_resnet(model, state)
    msg = str(err.value)
    assert "unexpected key(s): layer1.0.convX.weight" in msg
    assert "missing key(s): layer1.0.conv1.weight" in msg


def test_loader_rejects_shape_mismatch():
    model = _resnet18()
    state = _random_state(torchvision_resnet_keys((2, 2, 2, 2), bottleneck=False))
    state["layer2.0.conv1.weight"] = torch.randn(128, 64, 1, 1)
    before = model.layer2[0].conv1.weight.clone()
    with pytest.raises(ValueError, match=r"shape mismatch: layer2\.0\.conv1\.weight"):
        load_torchvision_resnet(model, state)
    assert torch.equal(model.layer2[0].conv1.weight, before)  # nothing half-loaded


def test_loader_rejects_other_architecture():
    with pytest.raises(ValueError, match="layer1.0.conv3.weight"):
        load_torchvision_resnet(_resnet18(),
                                _random_state(torchvision_resnet_keys((3, 4, 6, 3), True)))


# -- (g) files -------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".pt", ".pth", ".safetensors"])
def test_file_loader_round_trip(tmp_path, suffix):
    cfg = BackboneConfig(block="basic", layers=(1, 1, 1, 1), base_width=8)
    src, dst = ResNet(cfg), ResNet(cfg)
    state = dict(src.state_dict())
    state["fc.weight"], state["fc.bias"] = torch.randn(10, 64), torch.randn(10)
    path = tmp_path / f"resnet{suffix}"
    if suffix == ".safetensors":
        from safetensors.torch import save_file

        save_file({k: v.contiguous() for k, v in state.items()}, str(path))
    else:
        torch.save(state, path)
    load_torchvision_resnet_file(dst, path)
    for k, v in src.state_dict().items():
        assert torch.equal(v, dst.state_dict()[k]), k


def test_file_loader_rejects_unknown_suffix(tmp_path):
    with pytest.raises(ValueError, match="safetensors"):
        load_torchvision_resnet_file(_resnet18(), tmp_path / "weights.bin")


# -- (e) shapes and strides ------------------------------------------------------------------


@pytest.mark.parametrize("name, strides", [("xs", [16, 32]), ("tiny", [8, 16, 32])])
def test_encoder_output_shapes(name, strides):
    cfg = get_config(name)
    enc = build_image_encoder(cfg).eval()
    assert isinstance(enc.backbone, ResNet) and isinstance(enc.neck, FPN)
    assert enc.strides == strides
    b, n, h, w = 2, 3, 64, 96
    images = torch.randint(0, 256, (b, n, h, w, 3), dtype=torch.uint8)
    with torch.no_grad():
        feats = enc(images)
    assert len(feats) == cfg.neck.num_levels
    for f, s in zip(feats, strides):
        assert list(f.shape) == [b, n, cfg.neck.out_channels, h // s, w // s]
        assert f.dtype == torch.float32 and torch.isfinite(f).all()
    # per-camera independence: camera 1 alone gives the same features
    with torch.no_grad():
        single = enc(images[:, 1:2])
    torch.testing.assert_close(single[0][:, 0], feats[0][:, 1], rtol=1e-4, atol=1e-5)
    assert not any(k in ("mean", "std") for k in enc.state_dict())


def test_backbone_strides_and_fpn_levels():
    backbone = ResNet(BackboneConfig(block="basic", layers=(1, 1, 1, 1), base_width=8))
    x = torch.randn(1, 3, 64, 128)
    feats = backbone(x)
    assert [list(f.shape) for f in feats] == [
        [1, 8, 16, 32], [1, 16, 8, 16], [1, 32, 4, 8], [1, 64, 2, 4]]
    for levels, strides in [(4, [4, 8, 16, 32]), (3, [8, 16, 32]), (2, [16, 32]), (1, [32])]:
        fpn = FPN(backbone.out_channels, 16, levels)
        assert fpn.strides == strides
        outs = fpn(feats)
        assert [list(o.shape) for o in outs] == [[1, 16, 64 // s, 128 // s] for s in strides]
    assert "lateral_convs.0.conv.weight" in FPN(backbone.out_channels, 16, 2).state_dict()
    with pytest.raises(ValueError):
        FPN(backbone.out_channels, 16, 5)


def test_encoder_normalises_inside():
    enc = build_image_encoder(get_config("xs")).eval()
    captured = {}
    enc.backbone.register_forward_pre_hook(lambda m, args: captured.setdefault("x", args[0]))
    img = torch.zeros(1, 1, 32, 32, 3, dtype=torch.uint8)
    img[..., 0] = 124  # ~ ImageNet red mean * 255
    img[..., 1] = 255
    with torch.no_grad():
        enc(img)
    x = captured["x"]
    assert list(x.shape) == [1, 3, 32, 32]
    torch.testing.assert_close(x[0, 0, 0, 0], torch.tensor((124 / 255 - 0.485) / 0.229))
    torch.testing.assert_close(x[0, 1, 0, 0], torch.tensor((1 - 0.456) / 0.224))
    torch.testing.assert_close(x[0, 2, 0, 0], torch.tensor((0 - 0.406) / 0.225))


# -- (f) frozen stages --------------------------------------------------------------------------


def test_frozen_stages_no_grad_and_fixed_bn_stats():
    cfg = BackboneConfig(block="basic", layers=(1, 1, 1, 1), base_width=8, frozen_stages=1)
    model = ResNet(cfg)
    model.train()
    frozen = [model.conv1, model.bn1, model.layer1]
    assert not model.bn1.training and not model.layer1[0].bn1.training
    assert model.layer2[0].bn1.training
    before = {k: v.clone() for k, v in model.state_dict().items()}
    out = model(torch.randn(2, 3, 32, 32))
    sum(o.square().mean() for o in out).backward()
    for m in frozen:
        for p in m.parameters():
            assert not p.requires_grad and p.grad is None
    assert model.layer2[0].conv1.weight.grad is not None
    after = model.state_dict()
    for k in ("bn1.running_mean", "bn1.running_var", "layer1.0.bn2.running_var"):
        assert torch.equal(before[k], after[k]), k
    assert not torch.equal(before["layer2.0.bn1.running_mean"], after["layer2.0.bn1.running_mean"])
    # eval() -> train() keeps the frozen part in eval mode
    model.eval().train()
    assert not model.layer1[0].bn2.training and model.layer3[0].bn2.training


def test_frozen_stem_only_and_none():
    stem = ResNet(BackboneConfig(block="basic", layers=(1, 1, 1, 1), base_width=8,
                                 frozen_stages=0)).train()
    assert not stem.conv1.weight.requires_grad and not stem.bn1.training
    assert stem.layer1[0].conv1.weight.requires_grad and stem.layer1[0].bn1.training
    free = ResNet(BackboneConfig(block="basic", layers=(1, 1, 1, 1), base_width=8)).train()
    assert all(p.requires_grad for p in free.parameters())
    assert all(m.training for m in free.modules())
    with pytest.raises(ValueError):
        ResNet(BackboneConfig(frozen_stages=5))


def test_zero_init_residual_option():
    cfg = BackboneConfig(block="bottleneck", layers=(1, 1, 1, 1), base_width=8)
    assert torch.all(ResNet(cfg).layer1[0].bn3.weight == 1)
    assert torch.all(ResNet(cfg, zero_init_residual=True).layer1[0].bn3.weight == 0)


def _randomise_batchnorms(module, seed: int = 0) -> None:
    g = torch.Generator().manual_seed(seed)
    for m in module.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            c = m.num_features
            m.running_mean.copy_(torch.randn(c, generator=g) * 0.2)
            m.running_var.copy_(torch.rand(c, generator=g) * 1.5 + 0.25)
            m.weight.data.copy_(torch.rand(c, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(c, generator=g) * 0.1)


@pytest.mark.parametrize("name", ["xs", "paper"])
def test_fold_batchnorm_keeps_the_function(name):
    """Folded BatchNorms (eval statistics) give the encoder's outputs, and the folded
    backbone refuses to train."""
    from prismad.model.backbone import fold_batchnorm

    cfg = get_config(name)
    torch.manual_seed(0)
    enc = build_image_encoder(cfg).eval()
    _randomise_batchnorms(enc)
    import copy

    folded = copy.deepcopy(enc)
    n = fold_batchnorm(folded.backbone)
    bns = sum(isinstance(m, torch.nn.BatchNorm2d) for m in enc.backbone.modules())
    assert n == bns and not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    h, w = (32, 64) if name == "xs" else (64, 128)
    x = torch.randint(0, 256, (1, 2, h, w, 3), dtype=torch.uint8)
    with torch.no_grad():
        ref, out = enc(x), folded(x)
    for r, o in zip(ref, out):
        assert torch.allclose(o, r, rtol=1e-4, atol=1e-4 * float(r.abs().max()))
    with pytest.raises(RuntimeError, match="inference only"):
        folded.train()


def test_torch_planner_folds_a_copy(xs_model):
    """TorchPlanner runs a folded copy: the caller's model keeps its BatchNorms, and the plans
    and boxes agree with the unfolded planner's."""
    import copy

    from prismad.interface import empty_state
    from prismad.planner import TorchPlanner
    from tests.conftest import make_inputs

    model = copy.deepcopy(xs_model)
    _randomise_batchnorms(model, seed=1)
    folded = TorchPlanner(model)
    plain = TorchPlanner(model, fold_batchnorm=False)
    assert plain.model is model and any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.model.modules())
    inputs = {k: v.numpy() for k, v in make_inputs(model.cfg, 2, seed=3).items()}
    state = empty_state(model.cfg, 2)
    a, _ = folded.plan(inputs, state)
    b, _ = plain.plan(inputs, state)
    for key in ("plan", "agent_boxes"):
        assert np.abs(a[key] - b[key]).max() <= 1e-4, key
