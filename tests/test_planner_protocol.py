"""Both backends satisfy ``prismad.interface.Planner``, the one interface the serving engine,
the closed loop and the benchmarks use (the ONNX Runtime one: tests/test_export.py); a frame's
optional inputs default in one place; the routing rules are checked in one place."""

import numpy as np
import pytest

from prismad.config import ModelConfig, RoutingError, check_routing

from prismad.interface import OPTIONAL_INPUTS, Planner, input_defaults
from prismad.planner import TorchPlanner
from serving.frames import assemble_frame


def test_torch_planner_is_a_planner(xs_model):
    assert isinstance(TorchPlanner(xs_model), Planner)


def test_assemble_frame_fills_the_interface_defaults(xs_cfg):
    inputs = {"images": np.zeros((6, xs_cfg.image_height, xs_cfg.image_width, 3), np.uint8),
              "ego2img": np.zeros((6, 4, 4), np.float32), "command": np.int64(2)}
    req = assemble_frame(xs_cfg, inputs, sequence_id="s", owner="o", timestamp_us=5)
    assert set(req.inputs) == set(inputs) | set(OPTIONAL_INPUTS)
    for name, value in input_defaults(xs_cfg).items():
        np.testing.assert_array_equal(req.inputs[name], value)
        assert np.asarray(req.inputs[name]).dtype == np.asarray(value).dtype
    assert int(req.inputs["top_k"]) == xs_cfg.default_top_k
    assert (req.sequence_id, req.owner, req.timestamp_us) == ("s", "o", 5)
    given = dict(inputs, top_k=np.int64(1))
    assert int(assemble_frame(xs_cfg, given).inputs["top_k"]) == 1


def test_one_routing_validator_names_the_field_and_the_row():
    check_routing(np.array([1, 2, 3]), np.ones((3, 3), bool))
    check_routing(2, [True, False, False])
    with pytest.raises(RoutingError, match=r"^top_k must be 1, 2 or 3 \(row 1: 4\)$"):
        check_routing([1, 4])
    with pytest.raises(RoutingError, match=r"^top_k must be 1, 2 or 3 \(got 0\)$"):
        check_routing(np.int64(0))
    with pytest.raises(RoutingError, match=r"^expert_mask allows no expert$"):
        check_routing(expert_mask=[False] * 3)
    with pytest.raises(RoutingError, match=r"^expert_mask must keep the interaction expert \(row 1\)$"):
        check_routing(expert_mask=[[1, 1, 1], [0, 1, 1]])
    with pytest.raises(ValueError, match="^default_top_k must be 1, 2 or 3"):
        ModelConfig(default_top_k=4).validate()
