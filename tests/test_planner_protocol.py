"""Both backends satisfy ``prismad.interface.Planner``, the one interface the serving engine,
the closed loop and the benchmarks use (the ONNX Runtime one: tests/test_export.py)."""

from prismad.interface import Planner
from prismad.planner import TorchPlanner


def test_torch_planner_is_a_planner(xs_model):
    assert isinstance(TorchPlanner(xs_model), Planner)
