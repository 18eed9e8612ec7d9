"""Benchmarks: one short iteration of each with the xs config, the JSON fields, no timing
assertions."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from benchmarks.fps import sparse_efficiency
from benchmarks.head import PlanningHead, capture_perception, HEAD_INPUTS
from benchmarks.http_load import check_loopback, run_http
from prismad.checkpoint import save_checkpoint
from prismad.cli import main
from tests.serving_helpers import live_server

ROW_FIELDS = {"config", "part", "backend", "execution", "top_k", "batch_size", "iterations", "fps",
              "latency_ms_p50", "latency_ms_p90", "ms_per_frame_p50", "total_params",
              "active_params", "executed_params", "experts_executed_per_frame",
              "experts_active_per_frame", "gflops_per_frame", "active_gflops_per_frame",
              "achieved_gflops", "efficiency_vs_peak"}


@pytest.fixture(scope="module")
def ckpt(xs_model, tmp_path_factory):
    return save_checkpoint(xs_model, tmp_path_factory.mktemp("bench_xs"))


def test_fps_cli_smoke(ckpt, tmp_path):
    out = tmp_path / "fps.json"
    rc = main(["bench", "fps", "--checkpoint", str(ckpt), "--backend", "torch",
               "--batch-sizes", "1,2", "--iters", "1", "--warmup", "0", "--block", "1",
               "--frames", "1", "--scenes", "1", "--threads", "1", "--workdir", str(tmp_path),
               "--json", str(out), "--markdown", str(tmp_path / "fps.md"),
               "--plot", str(tmp_path / "fps.png")])
    assert rc == 0
    rep = json.loads(out.read_text())
    assert rep["config"] == "xs" and rep["machine"]["date_utc"] and rep["machine"]["cpu"]
    assert rep["gemm_peak"]["gflops"] > 0
    rows = rep["rows"]
    assert len(rows) == 2 * 2 * 3 * 2  # part x execution x top-K x batch size
    for r in rows:
        assert ROW_FIELDS <= set(r), ROW_FIELDS - set(r)
        assert r["backend"] == "torch" and r["iterations"] == 1
        assert r["fps"] > 0 and r["gflops_per_frame"] > 0
    by = {(r["part"], r["execution"], r["top_k"], r["batch_size"]): r for r in rows}
    for part in ("model", "head"):
        for b in (1, 2):
            top1, top3 = by[(part, "sparse", 1, b)], by[(part, "sparse", 3, b)]
            # top-1 executes the interaction expert only; top-3 all; dense always all
            assert top1["experts_executed_per_frame"] == 1.0
            assert top3["experts_executed_per_frame"] == 3.0
            assert by[(part, "dense", 1, b)]["experts_executed_per_frame"] == 3.0
            assert top1["active_gflops_per_frame"] < top3["active_gflops_per_frame"]
            assert top1["active_params"] < top3["active_params"] == top3["total_params"]
            # the dense path computes every expert whatever K is
            assert by[(part, "dense", 1, b)]["gflops_per_frame"] == pytest.approx(
                top3["gflops_per_frame"], rel=1e-6)
    eff = rep["sparse_efficiency"]
    assert {(e["part"], e["execution"], e["batch_size"]) for e in eff} == {
        (p, e, b) for p in ("model", "head") for e in ("sparse", "dense") for b in (1, 2)}
    assert all(0 < e["flop_saving"] < 1 for e in eff)
    assert rep["profile"]["top_ops"] and len(rep["profile"]["top_ops"]) == 8  # the eight largest operators by self time
    assert "| Top-K |" in (tmp_path / "fps.md").read_text()
    assert (tmp_path / "fps.png").read_bytes()[:4] == b"\x89PNG"


def test_sparse_efficiency_formula():
    def row(k, ms, gf):
        return {"part": "model", "backend": "onnx", "execution": "sparse", "batch_size": 1,
                "top_k": k, "ms_per_frame_p50": ms, "active_gflops_per_frame": gf,
                "times_ms": [ms, ms, ms]}
    (e,) = sparse_efficiency([row(1, 1.0, 1.0), row(3, 2.0, 3.0)])
    assert e["efficiency"] == pytest.approx((1 / 2) / (2 / 3), abs=1e-3)
    assert e["efficiency_90ci"] == [e["efficiency"]] * 2


def test_planning_head_matches_the_model(xs_model, xs_cfg):
    """The head alone on captured perception outputs gives the full model's plan."""
    from export.onnx_export import numpy_example

    inputs, state = numpy_example(xs_cfg, 3)
    inputs["top_k"] = np.array([1, 2, 3])
    inputs["expert_mask"][:] = True
    hin, _ = capture_perception(xs_model, inputs, state)
    t_in = {k: torch.from_numpy(v) for k, v in inputs.items()}
    with torch.inference_mode():
        ref, _, _ = xs_model(t_in, {k: torch.from_numpy(v) for k, v in state.items()})
        for execution in ("sparse", "dense"):
            out = PlanningHead(xs_model, execution)(*[torch.from_numpy(hin[k]) for k in HEAD_INPUTS])
            torch.testing.assert_close(out[0], ref["plan"])
            torch.testing.assert_close(out[4], ref["route_motion"])
            assert out[6].equal(ref["expert_active"])
            want = ref["expert_active"].sum(0).tolist() if execution == "sparse" else [3, 3, 3]
            assert out[7].tolist() == want  # rows each expert received
    assert set(hin) == set(HEAD_INPUTS)


def test_http_smoke(ckpt):
    from serving.app import create_app
    from serving.config import ServingConfig

    cfg = ServingConfig(model=str(ckpt), backend="torch", max_batch_size=4, max_queue_delay_ms=5,
                        threads=2, warmup=True)
    app = create_app(cfg)
    with live_server(app) as url:
        assert app.state.service.wait_ready(60)
        rep = run_http(url=url, model=str(ckpt), backend="torch", concurrency=(1, 2),
                       duration_s=20, max_requests=3, sequences=2, frames=2, height=90,
                       width=160, warmup_requests=1, direct_iters=1, direct_threads=1,
                       log=lambda *_: None)
    assert rep["machine"]["date_utc"] and rep["server"]["model"]["config"] == "xs"
    assert [lvl["concurrency"] for lvl in rep["levels"]] == [1, 2]
    for lvl in rep["levels"]:
        assert lvl["requests"] == 3 and lvl["statuses"] == {"200": 3}
        for key in ("throughput_fps", "latency_ms_p50", "latency_ms_p95", "latency_ms_p99",
                    "frames_by_batch_size", "mean_batch_size", "server_timing_ms_p50",
                    "direct_fps_at_server_batches", "overhead_ratio", "client_cpu_s"):
            assert key in lvl, key
        assert sum(lvl["frames_by_batch_size"].values()) == 3
        assert lvl["server_metrics"]["frames"] == 3  # /metrics agrees with the responses
    assert rep["direct"]["by_batch_size"]


def test_http_is_loopback_only(capsys):
    assert check_loopback("http://127.0.0.1:8000/") == "http://127.0.0.1:8000"
    assert check_loopback("http://localhost:1") == "http://localhost:1"
    assert check_loopback("http://[::1]:8000") == "http://[::1]:8000"
    for url in ("http://10.0.0.1:8000", "http://example.com", "ftp://127.0.0.1"):
        with pytest.raises(ValueError):
            check_loopback(url)
    assert main(["bench", "http", "--url", "http://192.168.1.5:8000"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "loopback" in err[0]


def test_preprocess_cli_smoke(tmp_path):
    out = tmp_path / "pre.json"
    rc = main(["bench", "preprocess", "--config", "xs", "--iters", "1", "--warmup", "0",
               "--height", "90", "--width", "160", "--json", str(out)])
    assert rc == 0
    rep = json.loads(out.read_text())
    decoders = {r["decoder"] for r in rep["rows"]}
    assert {"cv2", "server", "server-full"} <= decoders
    for r in rep["rows"]:
        assert r["config"] == "xs" and r["input"] == "64x32" and r["ms_per_frame_p50"] > 0
    assert rep["frame"]["bytes_per_frame"] > 0 and rep["machine"]["date_utc"]


def test_bench_help_and_user_errors(capsys):
    for cmd in ("fps", "http", "preprocess", "gemm"):
        with pytest.raises(SystemExit) as exc:
            main(["bench", cmd, "--help"])
        assert exc.value.code == 0
        assert capsys.readouterr().out.strip()
    assert main(["bench", "fps", "--config", "xs", "--top-k", "4"]) == 2
    assert main(["bench", "fps", "--config", "xs", "--backend", "tensorrt"]) == 2
    assert main(["bench", "preprocess", "--config", "nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("prismad bench: error:") for line in err)


def test_fps_onnx_head_smoke(ckpt, tmp_path):
    """The ONNX Runtime path: the planning head exported (sparse), checked and timed."""
    out = tmp_path / "fps.json"
    rc = main(["bench", "fps", "--checkpoint", str(ckpt), "--backend", "onnx", "--execution",
               "sparse", "--parts", "head", "--top-k", "1,3", "--batch-sizes", "2", "--iters",
               "1", "--warmup", "0", "--frames", "1", "--threads", "1", "--no-profile",
               "--workdir", str(tmp_path), "--json", str(out)])
    assert rc == 0
    rep = json.loads(out.read_text())
    assert rep["exports"]["head_sparse"]["top1_expert_rows"] == [3, 0, 0]
    assert rep["exports"]["head_sparse"]["expert_if_nodes"] == 2  # geometry and intent
    rows = {r["top_k"]: r for r in rep["rows"]}
    assert set(rows) == {1, 3} and all(r["part"] == "head" and r["backend"] == "onnx"
                                       for r in rows.values())
    assert rows[1]["experts_executed_per_frame"] == 1.0  # from the graph's expert_rows output
    assert rows[3]["experts_executed_per_frame"] == 3.0
    assert rep["sparse_efficiency"][0]["backend"] == "onnx"


@pytest.mark.skipif(not __import__("os").environ.get("PRISMAD_BENCH_ONNX"),
                    reason="exports the whole model (minutes); set PRISMAD_BENCH_ONNX=1")
def test_fps_onnx_model_smoke(ckpt, tmp_path):
    out = tmp_path / "fps.json"
    rc = main(["bench", "fps", "--checkpoint", str(ckpt), "--backend", "onnx", "--execution",
               "sparse", "--parts", "model", "--top-k", "1,3", "--batch-sizes", "1", "--iters",
               "1", "--warmup", "0", "--frames", "1", "--threads", "1", "--no-profile",
               "--workdir", str(tmp_path), "--json", str(out)])
    assert rc == 0
    rows = {r["top_k"]: r for r in json.loads(out.read_text())["rows"]}
    assert rows[1]["experts_executed_per_frame"] == 1.0
    assert rows[3]["experts_executed_per_frame"] == 3.0


def test_precision_table_has_as_many_separators_as_columns():
    from benchmarks.precision import precision_markdown

    acc = {"l2_avg": 0.27, "collision_avg": 0.28, "det_map": 0.04, "map_map": 0.28, "l2_change_pct": 1.0,
           "collision_change": 0.0, "det_map_change": 0.0, "map_map_change": 0.0, "plan_max_abs_diff_vs_fp32": 0.1}
    report = {"config": "tiny", "checkpoint": "ckpt", "frames": 40, "num_scenes": 1, "split": "val", "threads": 1,
              "machine": {"date_utc": "d", "cpu": "c", "load": {}}, "precisions": ["fp32", "int8"],
              "accuracy": {"fp32": acc, "int8": acc}, "gates": {p: {"if_gates": 2, "expert_rows_top1": [1, 0, 0]}
                                                                for p in ("fp32", "int8")},
              "speed": {c: {p: {"fps": 1.0, "speedup": 1.0} for p in ("fp32", "int8")} for c in ("tiny", "paper")}}
    rows = [line for line in precision_markdown(report).splitlines() if line.startswith("|")]
    assert len(rows) == 4 and len({row.count("|") for row in rows}) == 1, rows


def test_turbojpeg_row_decodes_the_same_pixels_as_opencv_at_the_same_scale():
    """The ``turbojpeg`` row (when PyTurboJPEG and libturbojpeg are installed) decodes at the
    server's DCT scale: the same pixels as OpenCV's libjpeg-turbo within one level."""
    import cv2
    import numpy as np

    from benchmarks.preprocess import _decoders, _turbojpeg, make_jpegs
    from prismad.config import get_config

    tj = _turbojpeg()
    if tj is None:
        pytest.skip("PyTurboJPEG or libturbojpeg not installed")
    cfg = get_config("tiny")
    jpegs, _ = make_jpegs()  # 1600x900: a 1/2 decode for the 256-wide input
    decode, _ = _decoders(cfg, False, False, tj)["turbojpeg"]
    got = decode(jpegs[:2])
    for j, im in zip(jpegs, got):
        ref = cv2.cvtColor(cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_REDUCED_COLOR_2), cv2.COLOR_BGR2RGB)
        assert im.shape == ref.shape == (450, 800, 3)
        assert int(np.abs(im.astype(int) - ref).max()) <= 1


def test_a_paused_job_is_reported_as_paused_not_as_load():
    import signal
    import time
    import subprocess
    import sys

    from benchmarks.common import _stopped

    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        assert not _stopped(str(proc.pid))
        proc.send_signal(signal.SIGSTOP)
        for _ in range(100):
            if _stopped(str(proc.pid)):
                break
            time.sleep(0.01)
        assert _stopped(str(proc.pid))
        proc.send_signal(signal.SIGCONT)
    finally:
        proc.kill()
        proc.wait()
    assert not _stopped("999999999")  # no such process
