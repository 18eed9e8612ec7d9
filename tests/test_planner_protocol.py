"""Both backends satisfy ``prismad.interface.Planner``, the one interface the serving engine,
the closed loop and the benchmarks use (the ONNX Runtime one: tests/test_export.py); a frame's
optional inputs default in one place."""

import numpy as np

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
