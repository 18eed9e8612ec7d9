"""Fixtures of the nuScenes tests (run in .venv-nuscenes: ``make test-nuscenes``)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

if importlib.util.find_spec("nuscenes") is None:  # needs the nuscenes extra: make test-nuscenes
    collect_ignore_glob = ["test_*.py"]
sys.path.insert(0, str(Path(__file__).parent))


@pytest.fixture(scope="session")
def nusc_root(tmp_path_factory) -> Path:
    import fixture

    return fixture.build(tmp_path_factory.mktemp("nuscenes"))


@pytest.fixture(scope="session")
def converter(nusc_root):
    from prismad.data.nuscenes import NuScenesConverter

    return NuScenesConverter(nusc_root, "v1.0-mini")


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("nuscenes-cache")


@pytest.fixture()
def nusc_cache_env(monkeypatch, cache_dir):
    monkeypatch.setenv("PRISMAD_NUSCENES_CACHE", str(cache_dir))
    return cache_dir
