"""Shared fixtures: the extra-small model and realistic random inputs for it."""

from __future__ import annotations

import math

import pytest
import torch

from prismad.config import get_config
from prismad.model.prismad import PrismAD

# tests/nuscenes need the nuscenes extra and run in their own venv (make test-nuscenes sets this)
collect_ignore = [] if __import__("os").environ.get("PRISMAD_NUSCENES_TESTS") == "1" else ["nuscenes"]

# `make test` runs the suite on two pytest-xdist workers (--dist loadgroup): each module stays on
# one worker (its module-scoped servers and models are built once), and the modules that read
# the session's sparse ONNX export (``xs_onnx_sparse``, minutes to trace) share a worker.
_SHARED_EXPORT = {"test_export", "test_bench_peer"}


def pytest_collection_modifyitems(config, items):
    if not config.pluginmanager.hasplugin("xdist"):  # the nuScenes venv runs without it
        return
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1]
        group = "xs-onnx-sparse" if module in _SHARED_EXPORT else module
        item.add_marker(pytest.mark.xdist_group(group))


def simple_rig_ego2img(height: int, width: int) -> torch.Tensor:
    """A six-camera ring (docs/ARCHITECTURE.md §2 order) at 1.5 m height, 70° horizontal FOV: [6, 4, 4]."""
    yaws = [0.0, -55.0, 55.0, 180.0, 110.0, -110.0]
    f = width / 2 / math.tan(math.radians(35))
    k = torch.tensor([[f, 0, width / 2, 0], [0, f, height / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    mats = []
    for yaw in yaws:
        c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
        # camera axes in the ego frame: z forward (c, s, 0), x right (s, -c, 0), y down (0, 0, -1)
        cam2ego = torch.eye(4)
        cam2ego[:3, 0] = torch.tensor([s, -c, 0.0])
        cam2ego[:3, 1] = torch.tensor([0.0, 0.0, -1.0])
        cam2ego[:3, 2] = torch.tensor([c, s, 0.0])
        cam2ego[:3, 3] = torch.tensor([1.0 * c + 1.0, 1.0 * s, 1.5])
        mats.append(k @ torch.linalg.inv(cam2ego))
    return torch.stack(mats)


def make_inputs(cfg, batch: int, seed: int = 0, top_k=None, expert_mask=None) -> dict:
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.image_height, cfg.image_width
    return {
        "images": torch.randint(0, 256, (batch, 6, h, w, 3), dtype=torch.uint8, generator=g),
        "ego2img": simple_rig_ego2img(h, w).expand(batch, 6, 4, 4).clone(),
        "command": torch.randint(0, 3, (batch,), generator=g),
        "ego_status": torch.randn(batch, 10, generator=g),
        "ego2world": torch.eye(4).expand(batch, 4, 4).clone(),
        "dt": torch.full((batch,), 0.5),
        "top_k": torch.full((batch,), 3, dtype=torch.long) if top_k is None else torch.as_tensor(top_k),
        "expert_mask": (torch.ones(batch, 3, dtype=torch.bool) if expert_mask is None
                        else torch.as_tensor(expert_mask, dtype=torch.bool)),
    }


@pytest.fixture(scope="session")
def xs_cfg():
    return get_config("xs")


@pytest.fixture(scope="session")
def xs_model(xs_cfg):
    torch.manual_seed(0)
    model = PrismAD(xs_cfg).eval()
    # Random router weights large enough that the routing differs between rows.
    with torch.no_grad():
        for p in model.router.logits.parameters():
            p.mul_(8.0)
    return model


@pytest.fixture(scope="session")
def xs_checkpoint(xs_model, tmp_path_factory):
    """``xs_model`` saved once for every module that loads or exports it."""
    from prismad.checkpoint import save_checkpoint

    return save_checkpoint(xs_model, tmp_path_factory.mktemp("ckpt") / "xs")


@pytest.fixture(scope="session")
def xs_planner(xs_checkpoint):
    """The PyTorch planner of ``xs_checkpoint`` (the reference the served answers are checked
    against; nothing changes it)."""
    from prismad.planner import TorchPlanner

    return TorchPlanner.from_checkpoint(xs_checkpoint)


@pytest.fixture(scope="session")
def xs_onnx_sparse(xs_checkpoint, tmp_path_factory):
    """The sparse ONNX export of ``xs_checkpoint`` (its ``export_checkpoint`` info), exported
    once per session: the export tests and the peer benchmark's tests read it, none writes it."""
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from export.onnx_export import export_checkpoint

    return export_checkpoint(xs_checkpoint, tmp_path_factory.mktemp("onnx") / "xs_sparse.onnx",
                             execution="sparse")



@pytest.fixture()
def pool_jobs(monkeypatch):
    """``watch(service)`` -> the list of names of the jobs ``service`` runs in its decode pool
    from then on (the one-hop tests of every protocol)."""
    def watch(service) -> list[str]:
        jobs: list[str] = []
        real = service.run_blocking

        async def counting(fn, *args, **kwargs):
            jobs.append(getattr(fn, "__name__", repr(fn)))
            return await real(fn, *args, **kwargs)

        monkeypatch.setattr(service, "run_blocking", counting)
        return jobs

    return watch
