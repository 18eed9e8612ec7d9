"""GPU readiness without a GPU: the model, its inputs and a training step on the ``meta``
device (a tensor the model creates on the CPU fails there, as it would on CUDA), the stage
switches there, the device options, and the execution-provider choice of the ONNX planner."""

from __future__ import annotations

import logging

import pytest
import torch

from prismad.config import get_config
from prismad.devices import autocast, resolve_device, to_device
from prismad.model.prismad import PrismAD
from tests.conftest import make_inputs

META = torch.device("meta")


@pytest.fixture
def meta_nonzero():
    """``nonzero`` on meta tensors (sparse experts, visible deformable samples) has no data to
    count: PyTorch's switch makes it assume every element is non-zero (shapes only)."""
    import torch.fx.experimental._config as fx_config

    with fx_config.patch(meta_nonzero_assume_all_nonzero=True):
        yield


def _meta_inputs(cfg, batch: int) -> dict:
    return to_device(make_inputs(cfg, batch), META)


def _assert_on(tree, device_type: str, where: str):
    if isinstance(tree, torch.Tensor):
        assert tree.device.type == device_type, f"{where}: on {tree.device}"
    elif isinstance(tree, dict):
        for k, v in tree.items():
            _assert_on(v, device_type, f"{where}.{k}")
    elif isinstance(tree, (list, tuple)):
        for i, v in enumerate(tree):
            _assert_on(v, device_type, f"{where}[{i}]")


@pytest.mark.parametrize("config", ["xs", "tiny"])
@pytest.mark.parametrize("execution", ["sparse", "dense"])
def test_full_forward_on_meta(meta_nonzero, config, execution):
    cfg = get_config(config)
    torch.manual_seed(0)
    cpu_model = PrismAD(cfg).eval()
    with torch.inference_mode():
        want, want_state, _ = cpu_model(make_inputs(cfg, 2), cpu_model.initial_state(2), execution=execution)
    model = cpu_model.to(META)
    state = model.initial_state(2)
    _assert_on(state, "meta", "initial_state")
    with torch.inference_mode():
        out, new_state, aux = model(_meta_inputs(cfg, 2), state, execution=execution)
        # and a second frame from that state (the temporal path)
        out2, _, _ = model(_meta_inputs(cfg, 2), new_state, execution=execution)
    for got in (out, out2):
        _assert_on(got, "meta", "outputs")
        assert {k: tuple(v.shape) for k, v in got.items()} == {k: tuple(v.shape) for k, v in want.items()}
    _assert_on(new_state, "meta", "state")
    assert {k: tuple(v.shape) for k, v in new_state.items()} == {k: tuple(v.shape) for k, v in want_state.items()}
    _assert_on(aux["det"], "meta", "aux.det")


def _surrogate_loss(out: dict, aux: dict) -> torch.Tensor:
    """Every trained output in one scalar (the real losses match boxes on the host with scipy,
    which has no meta kernels; this checks the model's own tensors and gradients)."""
    terms = [v.float().mean() for v in out.values() if v.is_floating_point()]
    for head in ("det", "map"):
        for logits, anchor, quality in aux[head]["layers"]:
            terms += [logits.mean(), anchor.mean()] + ([quality.mean()] if quality is not None else [])
    for e in aux["experts"]:
        if e is not None:
            terms += [e["plan"].mean(), e["motion"].mean(), e["ego_status"].mean()]
    return torch.stack(terms).sum()


def _train_step(model, cfg, batch: int = 2) -> None:
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-3)
    model.train()
    out, state, aux = model(_meta_inputs(cfg, batch), model.initial_state(batch))
    loss = _surrogate_loss(out, aux)
    opt.zero_grad()
    loss.backward()
    assert all(p.grad is not None and p.grad.device.type == "meta" for p in params if p.grad is not None)
    assert any(p.grad is not None for p in params)
    torch.nn.utils.clip_grad_norm_(params, 10.0)
    opt.step()
    _assert_on(state, "meta", "state")


def test_training_step_and_stage_switches_on_meta(meta_nonzero):
    cfg = get_config("xs")
    torch.manual_seed(0)
    model = PrismAD(cfg, with_base_planner=True).to(META)
    model.set_stage(1)  # perception + the base planner
    _train_step(model, cfg)
    model.init_experts_from_base()  # stage 2 starts every expert from the base planner
    model.set_stage(2)
    _train_step(model, cfg)
    for p in model.experts[0].parameters():
        assert p.device.type == "meta" and p.requires_grad
    model.set_stage(3)  # only the router trains, everything else frozen (batch norm too)
    assert not model.encoder.training
    _train_step(model, cfg)
    assert all(not p.requires_grad for p in model.encoder.parameters())


def test_trainer_puts_model_batches_and_lanes_on_its_device(tmp_path):
    from prismad.data.dataset import WorldDataset
    from prismad.train.trainer import StageConfig, Trainer

    cfg = get_config("xs")
    data = WorldDataset("train", 1, cfg.image_height, cfg.image_width, keep_scenes=1)
    sc = StageConfig(stage=1, epochs=1, lanes=2, max_steps=1, checkpoint_every=10)
    trainer = Trainer(cfg, data, tmp_path, sc, device="cpu", precision="bf16", progress=False)
    assert trainer.device == torch.device("cpu")
    trainer.total_steps = 1  # (fit() sets it)
    logs = trainer.train_step(trainer.epoch_schedule(0)[0])  # the forward under bf16 autocast
    assert torch.isfinite(torch.tensor(logs["loss"]))
    assert all(v.dtype in (torch.float32, torch.bool, torch.int64) for v in trainer.lane_state.values())
    with pytest.raises(ValueError, match="precision"):
        Trainer(cfg, data, tmp_path, sc, precision="fp8", progress=False)


def test_device_names():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("meta") == torch.device("meta")
    assert resolve_device(None).type == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            resolve_device("cuda")
    with pytest.raises(ValueError, match="--device must be"):
        resolve_device("tpu")
    with autocast("cpu", "fp32"):
        pass
    with pytest.raises(ValueError):
        autocast("cpu", "fp8")


def test_torch_planner_device_and_provider_name():
    from prismad.planner import TorchPlanner

    cfg = get_config("xs")
    planner = TorchPlanner(PrismAD(cfg), device="cpu")
    assert planner.execution_provider == "torch-cpu" and planner.device.type == "cpu"


def test_provider_choice_falls_back_to_the_cpu_with_a_log_line(caplog):
    from export.ort_planner import choose_providers

    cpu_only = ["AzureExecutionProvider", "CPUExecutionProvider"]
    with caplog.at_level(logging.WARNING, logger="prismad.onnx"):
        got = choose_providers(["tensorrt", "cuda", "cpu"], available=cpu_only)
    assert got == ["CPUExecutionProvider"]
    assert "TensorrtExecutionProvider, CUDAExecutionProvider" in caplog.text
    assert "running on CPUExecutionProvider" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="prismad.onnx"):  # auto: quiet on a CPU build
        assert choose_providers(None, available=cpu_only) == ["CPUExecutionProvider"]
    assert not caplog.text
    gpu = ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"]
    assert choose_providers("auto", available=gpu) == ["CUDAExecutionProvider", "CPUExecutionProvider"]
    assert choose_providers("tensorrt,cuda", available=gpu) == gpu
    assert choose_providers(["CUDAExecutionProvider"], available=gpu) == gpu[1:]
