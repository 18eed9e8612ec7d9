"""ONNX export and the ONNX Runtime planner: parity with PyTorch, sparse skipping inside the
graph, metadata and tamper checks, the optimised-graph cache (xs config, exported once)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

import onnx  # noqa: E402

from export.onnx_export import export_checkpoint, graph_digest, read_metadata  # noqa: E402
from export.ort_planner import OrtPlanner  # noqa: E402
from prismad.checkpoint import weights_hash  # noqa: E402
from prismad.config import EXPERT_NAMES, ModelConfig, get_config  # noqa: E402
from prismad.interface import INTERFACE_VERSION, Planner, input_names, output_names  # noqa: E402
from prismad.planner import TorchPlanner  # noqa: E402
from tests.conftest import make_inputs  # noqa: E402

FLOAT_TOL = {"agent_boxes": 1e-3, "agent_motion": 1e-3, "map_polylines": 1e-3}
DEFAULT_TOL = 1e-4


@pytest.fixture(scope="session")
def exported(xs_checkpoint, xs_onnx_sparse, tmp_path_factory):
    dense = export_checkpoint(xs_checkpoint, tmp_path_factory.mktemp("onnx") / "xs_dense.onnx",
                              execution="dense")
    return {"sparse": xs_onnx_sparse, "dense": dense}


@pytest.fixture(scope="session")
def ort_sparse(exported):
    return OrtPlanner(exported["sparse"]["path"], config="xs", cache=False, threads=1)


@pytest.fixture(scope="session")
def torch_sparse(xs_checkpoint):
    return TorchPlanner.from_checkpoint(xs_checkpoint, execution="sparse")


def test_both_backends_satisfy_the_planner_protocol(ort_sparse, torch_sparse):
    assert isinstance(ort_sparse, Planner) and isinstance(torch_sparse, Planner)
    assert (ort_sparse.backend, torch_sparse.backend) == ("onnx", "torch")


def test_with_threads_opens_another_session_on_the_same_model(ort_sparse):
    """The server's solo session: the same verified file and model id, its own threads and
    spin mode, the same answers."""
    solo = ort_sparse.with_threads(2, spin_wait="run")
    assert (solo.threads, solo.spin_wait, ort_sparse.threads) == (2, "run", 1)
    assert solo.model_id == ort_sparse.model_id and solo.graph_sha256 == ort_sparse.graph_sha256
    assert solo.cache_path is None  # as the planner it comes from (cache=False)
    batch = np_batch(ort_sparse.cfg, 2, seed=3)
    want, _ = ort_sparse.plan(batch, ort_sparse.initial_state(2))
    got, _ = solo.plan(batch, solo.initial_state(2))
    for k in want:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)


def np_batch(cfg, batch, seed=0, top_k=None, expert_mask=None):
    t = make_inputs(cfg, batch, seed=seed, top_k=top_k, expert_mask=expert_mask)
    return {k: v.numpy() for k, v in t.items()}


def assert_close(ref: dict, got: dict, what: str = ""):
    assert set(ref) == set(got)
    np.testing.assert_array_equal(got["expert_active"], ref["expert_active"], err_msg=what)
    for k in ref:
        if ref[k].dtype in (np.bool_, np.int64):
            np.testing.assert_array_equal(got[k], ref[k], err_msg=f"{what}{k}")
        else:
            tol = FLOAT_TOL.get(k, DEFAULT_TOL)
            diff = float(np.abs(got[k] - ref[k]).max()) if ref[k].size else 0.0
            assert diff <= tol, f"{what}{k}: max abs diff {diff:.3g} > {tol}"


MIXED_K = [1, 2, 3, 3, 2, 1, 3]
MIXED_MASK = [[1, 1, 1], [1, 1, 0], [1, 0, 1], [1, 1, 1], [1, 0, 1], [1, 1, 1], [1, 0, 0]]


def test_checker_names_and_metadata(exported, xs_cfg, xs_checkpoint):
    info = exported["sparse"]
    model = onnx.load(info["path"])
    onnx.checker.check_model(model, full_check=True)
    assert [i.name for i in model.graph.input] == input_names(xs_cfg)
    assert [o.name for o in model.graph.output] == output_names(xs_cfg) + ["expert_rows"]
    meta = {p.key: p.value for p in model.metadata_props}
    assert ModelConfig.from_json(meta["prismad.config"]).to_dict() == xs_cfg.to_dict()
    assert meta["prismad.interface_version"] == INTERFACE_VERSION
    assert json.loads(meta["prismad.interface"])["interface_version"] == INTERFACE_VERSION
    conv = json.loads(meta["prismad.input_conventions"])
    assert conv["camera_order"][0] == "CAM_FRONT" and conv["commands"] == {"0": "right", "1": "left",
                                                                          "2": "straight"}
    assert "RGB uint8" in conv["images"]
    assert meta["prismad.weights_sha256"] == weights_hash(xs_checkpoint)
    assert meta["prismad.execution"] == "sparse"
    assert exported["dense"]["execution"] == "dense"
    # the readers the serving side uses agree with onnx
    data = open(info["path"], "rb").read()
    assert read_metadata(data) == meta
    assert graph_digest(data) == meta["prismad.graph_sha256"]
    # batch is dynamic on every input and output
    for v in list(model.graph.input) + list(model.graph.output)[:-1]:
        assert not v.type.tensor_type.shape.dim[0].HasField("dim_value"), v.name


def test_planner_interface_matches_torch(ort_sparse, torch_sparse):
    assert ort_sparse.backend == "onnx"
    assert ort_sparse.model_id == torch_sparse.model_id
    assert ort_sparse.cfg.to_dict() == torch_sparse.cfg.to_dict()
    assert tuple(ort_sparse.expert_names) == tuple(torch_sparse.expert_names)
    a, b = ort_sparse.initial_state(2), torch_sparse.initial_state(2)
    assert a.keys() == b.keys() and all(a[k].shape == b[k].shape and a[k].dtype == b[k].dtype for k in a)


def test_parity_mixed_k_and_masks(ort_sparse, torch_sparse, xs_cfg):
    inputs = np_batch(xs_cfg, 7, seed=1, top_k=MIXED_K, expert_mask=MIXED_MASK)
    state = ort_sparse.initial_state(7)
    ref, ref_state = torch_sparse.plan(inputs, state)
    got, got_state = ort_sparse.plan(inputs, state)
    assert_close(ref, got, "mixed: ")
    assert_close({"expert_active": ref["expert_active"], **ref_state},
                 {"expert_active": got["expert_active"], **got_state}, "state: ")
    assert ort_sparse.expert_rows == torch_sparse.expert_rows
    assert 0 < ort_sparse.expert_rows[1] < 7  # some rows skipped geometry


def test_parity_two_frames_with_state(ort_sparse, torch_sparse, xs_cfg):
    b = 3
    state_t = ort_sparse.initial_state(b)
    state_o = {k: v.copy() for k, v in state_t.items()}
    # a first frame must ignore its state entirely, even NaN
    for k, v in state_o.items():
        if v.dtype == np.float32:
            v[:] = np.nan
    for frame in range(2):
        inputs = np_batch(xs_cfg, b, seed=10 + frame, top_k=[1, 2, 3])
        yaw = 0.1 * frame
        pose = np.eye(4, dtype=np.float32)
        pose[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
        pose[:2, 3] = [3.0 * frame, 0.4 * frame]
        inputs["ego2world"] = np.broadcast_to(pose, (b, 4, 4)).copy()
        ref, state_t = torch_sparse.plan(inputs, state_t)
        got, state_o = ort_sparse.plan(inputs, state_o)
        assert_close(ref, got, f"frame {frame}: ")
        for k in state_t:
            tol = 1e-3 if state_t[k].dtype == np.float32 else 0
            if tol:
                assert np.abs(state_t[k] - state_o[k]).max() <= tol, k
            else:
                np.testing.assert_array_equal(state_t[k], state_o[k], err_msg=k)
    assert state_o["valid"].all()


@pytest.mark.parametrize("batch", [1, 3, 8])
@pytest.mark.parametrize("k", [1, 2, 3])
def test_parity_per_batch_size_and_k(ort_sparse, torch_sparse, xs_cfg, batch, k):
    """DESIGN parity grid: the same expert_active first, then the value tolerances."""
    inputs = np_batch(xs_cfg, batch, seed=100 + 10 * batch + k, top_k=[k] * batch)
    state = ort_sparse.initial_state(batch)
    ref, _ = torch_sparse.plan(inputs, state)
    got, _ = ort_sparse.plan(inputs, state)
    np.testing.assert_array_equal(ref["expert_active"], got["expert_active"])
    assert_close(ref, got, f"batch {batch} top-{k}: ")
    assert ort_sparse.expert_rows == torch_sparse.expert_rows
    if k == 1:
        assert ort_sparse.expert_rows == [batch, 0, 0]


@pytest.mark.parametrize("batch", [1, 5])
def test_dynamic_batch(ort_sparse, torch_sparse, xs_cfg, batch):
    inputs = np_batch(xs_cfg, batch, seed=20 + batch, top_k=[(i % 3) + 1 for i in range(batch)])
    state = ort_sparse.initial_state(batch)
    ref, _ = torch_sparse.plan(inputs, state)
    got, _ = ort_sparse.plan(inputs, state)
    assert got["plan"].shape == (batch, 6, 2)
    assert_close(ref, got, f"batch {batch}: ")
    assert ort_sparse.expert_rows == torch_sparse.expert_rows


def test_top1_skips_geometry_and_intent_in_graph(ort_sparse, torch_sparse, xs_cfg):
    """Zero rows reach geometry and intent inside ONNX Runtime (all optimisations on)."""
    inputs = np_batch(xs_cfg, 4, seed=3, top_k=[1, 1, 1, 1])
    state = ort_sparse.initial_state(4)
    ref, _ = torch_sparse.plan(inputs, state)
    got, _ = ort_sparse.plan(inputs, state)
    assert ort_sparse.expert_rows == [4, 0, 0] == torch_sparse.expert_rows
    assert_close(ref, got, "top-1: ")
    np.testing.assert_array_equal(got["route_plan"][:, 1:], 0.0)


def test_dense_export_equals_sparse(exported, ort_sparse, xs_cfg):
    dense = OrtPlanner(exported["dense"]["path"], config="xs", execution="dense", cache=False, threads=1)
    inputs = np_batch(xs_cfg, 7, seed=4, top_k=MIXED_K, expert_mask=MIXED_MASK)
    state = dense.initial_state(7)
    a, _ = ort_sparse.plan(inputs, state)
    b, _ = dense.plan(inputs, state)
    assert_close(a, b, "dense vs sparse: ")
    assert dense.expert_rows == [7, 7, 7]
    assert sum(ort_sparse.expert_rows) < 21


def test_rejects_bad_inputs_naming_the_field(ort_sparse, xs_cfg):
    inputs = np_batch(xs_cfg, 2)
    state = ort_sparse.initial_state(2)
    bad = dict(inputs, images=inputs["images"].astype(np.float32))
    with pytest.raises(ValueError, match="images"):
        ort_sparse.plan(bad, state)
    with pytest.raises(ValueError, match="top_k"):
        ort_sparse.plan(dict(inputs, top_k=np.array([0, 4])), state)
    with pytest.raises(ValueError, match="interaction"):
        ort_sparse.plan(dict(inputs, expert_mask=np.array([[0, 1, 1], [1, 1, 1]], bool)), state)
    with pytest.raises(ValueError, match="ego2world"):
        ort_sparse.plan(inputs, dict(state, ego2world=state["ego2world"][:1]))
    with pytest.raises(ValueError, match="command"):
        ort_sparse.plan({k: v for k, v in inputs.items() if k != "command"}, state)


def test_metadata_mismatch_errors(exported, xs_cfg):
    path = exported["sparse"]["path"]
    with pytest.raises(ValueError, match="expected 'tiny'"):
        OrtPlanner(path, config="tiny", cache=False)
    with pytest.raises(ValueError, match="dense"):
        OrtPlanner(path, execution="dense", cache=False)
    with pytest.raises(ValueError, match="weights"):
        OrtPlanner(path, weights_sha256="0" * 64, cache=False)
    other = get_config("xs")
    other.planner.k_geometry = 3
    with pytest.raises(ValueError, match="k_geometry"):
        OrtPlanner(path, config=other, cache=False)


def _rewrite(src, dst, edit):
    model = onnx.load(src)
    edit(model)
    onnx.save(model, dst)
    return dst


def test_tampered_truncated_and_foreign_files(exported, tmp_path):
    src = exported["sparse"]["path"]

    def edit_weight(model):
        init = max(model.graph.initializer, key=lambda t: len(t.raw_data))
        arr = onnx.numpy_helper.to_array(init).copy()
        arr.flat[0] += 1.0
        init.CopyFrom(onnx.numpy_helper.from_array(arr, init.name))

    with pytest.raises(ValueError, match="edited"):
        OrtPlanner(_rewrite(src, tmp_path / "w.onnx", edit_weight), cache=False)

    def edit_version(model):
        for p in model.metadata_props:
            if p.key == "prismad.interface_version":
                p.value = "0.9"

    with pytest.raises(ValueError, match="interface version 0.9"):
        OrtPlanner(_rewrite(src, tmp_path / "v.onnx", edit_version), cache=False)

    def strip(model):
        del model.metadata_props[:]

    with pytest.raises(ValueError, match="not a PrismAD export"):
        OrtPlanner(_rewrite(src, tmp_path / "m.onnx", strip), cache=False)

    data = open(src, "rb").read()
    cut = tmp_path / "cut.onnx"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated"):
        OrtPlanner(cut, cache=False)
    with pytest.raises(FileNotFoundError):
        OrtPlanner(tmp_path / "missing.onnx")


def test_optimised_graph_cache_created_and_reused(exported, tmp_path, xs_cfg):
    cache_dir = tmp_path / "cache"
    first = OrtPlanner(exported["sparse"]["path"], cache_dir=cache_dir, threads=1)
    assert not first.cache_hit and first.cache_path.is_file()
    assert first.cache_path.parent == cache_dir
    import onnxruntime

    assert onnxruntime.__version__ in first.cache_path.name
    stamp = first.cache_path.stat().st_mtime_ns
    second = OrtPlanner(exported["sparse"]["path"], cache_dir=cache_dir, threads=1)
    assert second.cache_hit and second.cache_path == first.cache_path
    assert second.cache_path.stat().st_mtime_ns == stamp  # reused, not rewritten
    inputs = np_batch(xs_cfg, 3, seed=5, top_k=[1, 2, 3])
    state = first.initial_state(3)
    a, _ = first.plan(inputs, state)
    b, _ = second.plan(inputs, state)
    for k in a:
        np.testing.assert_allclose(a[k], b[k], atol=1e-5, err_msg=k)
    # a damaged cache is rebuilt, never trusted
    first.cache_path.write_bytes(b"garbage")
    third = OrtPlanner(exported["sparse"]["path"], cache_dir=cache_dir, threads=1)
    assert not third.cache_hit and third.cache_path.stat().st_size > 100


def test_memory_stable_over_varying_batches(ort_sparse, xs_cfg):
    """Repeated runs with varying batch sizes do not grow memory without bound."""
    import resource

    def run(n):
        for i in range(n):
            b = 1 + (i % 6)
            ort_sparse.plan(np_batch(xs_cfg, b, seed=i, top_k=[(j % 3) + 1 for j in range(b)]),
                            ort_sparse.initial_state(b))

    run(24)  # warm every arena size once
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    run(48)
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    assert after - before < 64 * 1024, f"peak RSS grew by {(after - before) / 1024:.1f} MiB"


def test_cli_export(xs_checkpoint, tmp_path):
    import argparse

    from export.cli import register

    parser = argparse.ArgumentParser(prog="prismad")
    register(parser.add_subparsers(dest="command"))
    out, report = tmp_path / "m.onnx", tmp_path / "r.json"
    # the legacy exporter is quick; its sparse graph cannot run 0-row experts, dense can
    args = parser.parse_args(["export", "--checkpoint", str(xs_checkpoint), "--out", str(out),
                              "--json", str(report), "--exporter", "legacy", "--execution", "dense"])
    assert args.func(args) == 0 and out.is_file()
    r = json.loads(report.read_text())
    assert r["execution"] == "dense" and r["exporter"] == "legacy"
    assert r["parity"]["expert_active_equal"] and max(r["parity"]["max_abs_diff"].values()) < 1e-3
    args = parser.parse_args(["export", "--checkpoint", str(tmp_path / "nope"), "--out", str(out)])
    with pytest.raises(FileNotFoundError):
        args.func(args)
    args = parser.parse_args(["export", "--checkpoint", str(xs_checkpoint), "--out", str(out),
                              "--opset", "9"])
    from prismad.errors import UserError

    with pytest.raises(UserError, match="opset"):
        args.func(args)
    # --from-onnx: the fp32 file converted, checked against it under ONNX Runtime
    half, report16 = tmp_path / "m16.onnx", tmp_path / "r16.json"
    args = parser.parse_args(["export", "--from-onnx", str(out), "--precision", "fp16", "--out", str(half),
                              "--json", str(report16)])
    assert args.func(args) == 0 and half.is_file()
    r = json.loads(report16.read_text())
    assert r["precision"] == "fp16" and r["execution"] == "dense" and r["converted_from"] == str(out)
    assert r["parity"]["max_abs_diff"]["plan_modes"] < 0.5
    for argv, match in ((["--from-onnx", str(out), "--checkpoint", str(xs_checkpoint), "--precision", "int8"],
                         "not both"),
                        (["--from-onnx", str(out)], "fp16 or int8"),
                        (["--from-onnx", str(out), "--precision", "fp16", "--collision-check"],
                         "--collision-check"),
                        ([], "--checkpoint")):
        args = parser.parse_args(["export", "--out", str(tmp_path / "x.onnx"), *argv])
        with pytest.raises(UserError, match=match):
            args.func(args)


def test_sparse_graph_gates_geometry_and_intent(exported):
    """Geometry's and intent's whole sub-graphs are the then-branches of their own If; the
    else-branch only passes the fused outputs through. The interaction expert (active on every
    row) runs in the main graph; no other main-graph node reads an expert's weights. The dense
    graph has no If."""
    from export.onnx_export import expert_of_node

    model = onnx.load(exported["sparse"]["path"])
    gates = {expert_of_node(n): n for n in model.graph.node if n.op_type == "If"}
    assert sorted(gates) == [1, 2]
    assert [gates[e].name for e in (1, 2)] == [f"expert_{n}_if" for n in EXPERT_NAMES[1:]]
    assert exported["sparse"]["expert_if_nodes"] == 2
    assert read_metadata(open(exported["sparse"]["path"], "rb").read())["prismad.expert_gates"] == "2"
    sizes = set()
    for e, gate in gates.items():
        branches = {a.name: a.g for a in gate.attribute}
        then, other = branches["then_branch"], branches["else_branch"]
        sizes.add(len(then.node))
        outer = {i for n in then.node for i in n.input} - {o for n in then.node for o in n.output}
        assert any(f"experts.{e}." in name for name in outer), f"expert {e}'s If reads no weights of it"
        assert {n.op_type for n in other.node} <= {"Identity", "Constant"}
        assert len(then.output) == len(other.output) == 5  # 4 fused outputs + the row count
    assert len(sizes) == 1 and sizes.pop() > 100  # the same, whole expert in each then-branch
    interaction = 0
    for n in model.graph.node:
        if n.op_type != "If":
            assert expert_of_node(n) in (None, 0), n.name
            assert not any(f"experts.{e}." in i for i in n.input for e in (1, 2)), n.name
            interaction += expert_of_node(n) == 0
    assert interaction > 100  # the whole interaction expert, in the main graph
    dense = onnx.load(exported["dense"]["path"])
    assert not [n for n in dense.graph.node if n.op_type == "If"]
    assert exported["dense"]["expert_if_nodes"] == 0


def _kernels(path, feeds, tmp_path) -> list[dict]:
    """ONNX Runtime's profile of one call (all optimisations on, 1 thread): its kernel events."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.enable_profiling = True
    so.profile_file_prefix = str(tmp_path / "prof")
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    sess.run(None, feeds)
    events = json.loads(open(sess.end_profiling()).read())
    return [ev for ev in events if ev.get("cat") == "Node" and ev["name"].endswith("_kernel_time")]


def test_profile_skipped_experts_never_run(exported, xs_cfg, tmp_path):
    """ONNX Runtime's own profile: on a top-1 batch no kernel of the geometry or intent
    expert runs (their If takes the else-branch: a few Identity copies); at top-3 both
    then-branches run the same kernels, on the batch's rows."""
    path = exported["sparse"]["path"]
    state = {"state_" + k: v for k, v in OrtPlanner.initial_state(
        type("P", (), {"cfg": xs_cfg})(), 3).items()}
    runs = {}
    for k in (1, 3):
        feeds = dict(np_batch(xs_cfg, 3, seed=6, top_k=[k] * 3), **state)
        kernels = _kernels(path, feeds, tmp_path)
        count = {(e, b): 0 for e in EXPERT_NAMES[1:] for b in ("then", "else")}
        rows = []
        for ev in kernels:
            parts = ev["name"].split("/")
            if len(parts) > 2 and parts[0].startswith("expert_"):
                count[(parts[0][len("expert_"):], parts[1])] += 1
                if parts[:2] == ["expert_geometry", "then"]:
                    rows += [next(iter(o.values()))[0] for o in ev["args"].get("output_type_shape", [])
                             if len(next(iter(o.values()))) >= 3]
        runs[k] = (len(kernels), count, rows)
    total1, top1, _ = runs[1]
    total3, top3, rows3 = runs[3]
    n_expert = top3[("geometry", "then")]
    assert n_expert > 100 and 3 in rows3, "the geometry expert ran on the batch's rows"
    for e in ("geometry", "intent"):
        assert top1[(e, "then")] == 0, f"{e}: a kernel of the skipped expert ran"
        assert 0 < top1[(e, "else")] <= 5
        assert top3[(e, "then")] == n_expert and top3[(e, "else")] == 0
    # and in all: top-1 ran at least two experts' kernels fewer than top-3 (some fused kernels
    # inside the branches carry ONNX Runtime's own names, so count them as well)
    assert total1 + 2 * (n_expert - 5) <= total3


@pytest.fixture(scope="session")
def exported_precisions(xs_checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("onnx_prec")
    return {p: export_checkpoint(xs_checkpoint, out / f"xs_sparse_{p}.onnx", precision=p, calibration_frames=2)
            for p in ("fp16", "int8")}


@pytest.mark.parametrize("precision", ["fp16", "int8"])
def test_precision_variants_keep_the_expert_gates(exported_precisions, ort_sparse, xs_cfg, precision):
    """fp16 / int8 exports: the experts' If gates (geometry, intent) and expert_rows as in
    fp32, a top-1 batch skips both inside the graph, and the outputs stay near fp32's."""
    info = exported_precisions[precision]
    assert info["precision"] == precision and info["expert_if_nodes"] == 2
    model = onnx.load(info["path"])
    ifs = sorted(n.name for n in model.graph.node if n.op_type == "If")
    assert ifs == ["expert_geometry_if", "expert_intent_if"]
    if precision == "int8":
        ops = {n.op_type for n in model.graph.node}
        assert {"QuantizeLinear", "DequantizeLinear"} <= ops
        assert info["quantization"]["quantized_convs"] > 0
    planner = OrtPlanner(info["path"], config="xs", cache=False, threads=1)
    assert planner.metadata["precision"] == precision
    inputs = np_batch(xs_cfg, 4, seed=3, top_k=[1, 1, 1, 1])
    got, _ = planner.plan(inputs, planner.initial_state(4))
    assert planner.expert_rows == [4, 0, 0]
    ref, _ = ort_sparse.plan(inputs, ort_sparse.initial_state(4))
    assert np.isfinite(got["plan"]).all()
    # mode by mode (random weights score the modes nearly alike, so which one is best may flip
    # under fp16 rounding; the modes themselves must not move): a loose bound
    assert float(np.abs(got["plan_modes"] - ref["plan_modes"]).max()) < 0.5
    inputs = np_batch(xs_cfg, 4, seed=4, top_k=[3, 3, 3, 3])
    planner.plan(inputs, planner.initial_state(4))
    assert planner.expert_rows == [4, 4, 4]


@pytest.mark.parametrize("precision", ["fp16", "int8"])
def test_converting_the_fp32_export_gives_the_direct_exports_graph(exported, exported_precisions,
                                                                  precision, tmp_path):
    """prismad export --from-onnx: the fp32 file converted without tracing the model again is
    the graph a direct export at that precision writes, with the fp32 file's metadata."""
    from export.onnx_export import convert_precision

    direct = exported_precisions[precision]
    out = tmp_path / f"converted_{precision}.onnx"
    info = convert_precision(exported["sparse"]["path"], out, precision, calibration_frames=2)
    assert info["graph_sha256"] == direct["graph_sha256"]
    assert info["expert_if_nodes"] == 2 and info["weights_sha256"] == direct["weights_sha256"]
    planner = OrtPlanner(out, config="xs", cache=False, threads=1)
    assert planner.metadata["precision"] == precision
    assert planner.metadata["deformable_form"] == OrtPlanner(direct["path"], cache=False).metadata["deformable_form"]
    with pytest.raises(ValueError, match="convert from the fp32 one"):
        convert_precision(out, tmp_path / "again.onnx", "int8")
    with pytest.raises(ValueError, match="fp16 or int8"):
        convert_precision(exported["sparse"]["path"], tmp_path / "same.onnx", "fp32")


def test_provider_list_falls_back_to_the_cpu(exported, caplog):
    import logging

    import onnxruntime as ort

    with caplog.at_level(logging.WARNING, logger="prismad.onnx"):
        planner = OrtPlanner(exported["sparse"]["path"], config="xs", threads=1,
                             providers=["tensorrt", "cuda", "cpu"])
    available = ort.get_available_providers()
    if "CUDAExecutionProvider" not in available:
        assert planner.execution_provider == "CPUExecutionProvider"
        assert "CUDAExecutionProvider" in caplog.text and "running on CPUExecutionProvider" in caplog.text
    assert planner.execution_provider in available
    assert planner.session_providers[-1] == "CPUExecutionProvider"


def test_the_same_model_exported_again_is_traced_once(xs_cfg, monkeypatch):
    """export_onnx keeps its last traces up to a byte budget (here: two of these): the same
    weights (by content), config and options are loaded from their bytes (a fresh proto each
    time), anything else is traced again."""
    from collections import OrderedDict

    import export.onnx_export as oe
    from prismad.model.prismad import PrismAD

    traces = []

    def fake_trace(model, execution, opset, exporter, optimize):
        traces.append(execution)
        graph = onnx.helper.make_graph([], f"g{len(traces)}", [], [])
        proto = onnx.helper.make_model(graph)
        proto.doc_string = "x" * 1000  # ~1 kB a trace
        return proto, "dynamo", []

    monkeypatch.setattr(oe, "_TRACES", OrderedDict())
    monkeypatch.setattr(oe, "_KEEP_TRACE_BYTES", 2500)
    monkeypatch.setattr(oe, "_to_onnx_proto", fake_trace)
    torch.manual_seed(0)
    model = PrismAD(xs_cfg).eval()
    first, _, _ = oe._traced(model, oe.state_dict_sha256(model), "sparse", 20, "auto", True, "fast")
    again, _, _ = oe._traced(model, oe.state_dict_sha256(model), "sparse", 20, "auto", True, "fast")
    assert traces == ["sparse"] and again.graph.name == "g1" and again is not first
    again.graph.name = "changed"  # a caller's edit does not reach the kept trace
    assert oe._traced(model, oe.state_dict_sha256(model), "sparse", 20, "auto", True, "fast")[0].graph.name == "g1"
    oe._traced(model, oe.state_dict_sha256(model), "dense", 20, "auto", True, "fast")
    assert oe._traced(model, oe.state_dict_sha256(model), "sparse", 20, "auto", True, "fast")[0].graph.name == "g1"  # both kept
    oe._traced(model, oe.state_dict_sha256(model), "dense", 20, "auto", True, "reference")  # a third: the oldest (dense) goes
    oe._traced(model, oe.state_dict_sha256(model), "dense", 20, "auto", True, "fast")
    assert traces == ["sparse", "dense", "dense", "dense"]
    oe._traced(model, oe.state_dict_sha256(model), "sparse", 20, "legacy", True, "fast")  # not kept: pushes nothing out
    oe._traced(model, oe.state_dict_sha256(model), "sparse", 20, "legacy", True, "fast")
    oe._traced(model, oe.state_dict_sha256(model), "dense", 20, "auto", True, "fast")
    assert traces == ["sparse", "dense", "dense", "dense", "sparse", "sparse"]
    with torch.no_grad():
        next(model.parameters()).add_(1.0)
    oe._traced(model, oe.state_dict_sha256(model), "dense", 20, "auto", True, "fast")
    assert traces == ["sparse", "dense", "dense", "dense", "sparse", "sparse", "dense"]
