"""``prismad bench soak``: a few seconds of it against an xs model with random weights, the
report's accounting (every request sent answered or counted lost), the RSS fields, and the
SIGTERM row (the spawned server drains and exits 0). No timing assertions."""

from __future__ import annotations

import json

import pytest

from benchmarks.soak import memory_summary
from prismad.checkpoint import save_checkpoint
from prismad.cli import main


@pytest.fixture(scope="module")
def ckpt(xs_model, tmp_path_factory):
    return save_checkpoint(xs_model, tmp_path_factory.mktemp("soak_xs"))


def test_soak_cli_accounting_and_sigterm(ckpt, tmp_path):
    out, md = tmp_path / "soak.json", tmp_path / "soak.md"
    rc = main(["bench", "soak", "--serve", str(ckpt), "--backend", "torch", "--duration-s", "3",
               "--capacity-s", "1", "--capacity-concurrency", "2", "--fraction", "0.5",
               "--lanes", "2", "--sequences", "2", "--frames", "3", "--height", "90",
               "--width", "160", "--sample-s", "0.25", "--sigterm-in-flight", "4",
               "--server-threads", "1", "--max-batch-size", "4", "--timeout-s", "30",
               "--json", str(out), "--markdown", str(md)])
    assert rc == 0
    rep = json.loads(out.read_text())
    s, mem, sig = rep["soak"], rep["memory"], rep["sigterm"]
    assert rep["benchmark"] == "soak" and rep["server"]["model"]["config"] == "xs"
    assert rep["load"]["rate_source"] == "measured" and rep["load"]["capacity"]["ok"] > 0
    # every request sent is answered with some status or counted lost
    assert s["sent"] > 0 and s["sent"] == sum(s["answered"].values()) + s["lost"]
    assert s["lost"] == 0 and not s["errors"]
    assert sum(k["sent"] for k in s["by_kind"].values()) == s["sent"]
    assert s["by_kind"]["sequence"]["sent"] > 0 and s["by_kind"]["stateless"]["sent"] > 0
    assert s["answered"].get("200", 0) > 0 and "latency_ms_p50" in s and "latency_ms_p99" in s
    assert s["duration_s"] == 3 and s["drain_s"] >= 0
    for key in ("rss_start_mb", "rss_warmup_mb", "rss_end_mb", "rss_max_after_warmup_mb",
                "rss_after_drain_mb"):
        assert mem[key] > 0, key
    assert mem["growth_pct"] is not None and len(mem["samples"]) >= 3
    assert mem["warmup_end_s"] == pytest.approx(0.6) and mem["load_end_s"] == 3
    # SIGTERM: every request in flight answered 200, the process exited 0
    assert sig["sent"] == sig["requested"] == 4 and sig["lost"] == 0
    assert sig["answered"] == {"200": 4} and sig["all_answered_200"]
    assert sig["exit_code"] == 0
    assert rep["verdict"]["lost_zero"] and rep["verdict"]["sigterm_clean"]
    assert isinstance(rep["verdict"]["kept_up"], bool)  # no timing assertion: shared CPUs
    assert rep["server"]["log_tracebacks"] == 0, rep["server"]["log_tail"]
    text = md.read_text()
    assert "| soak " in text and "| SIGTERM, " in text and "exit code 0" in text


def test_memory_summary_picks_the_warmup_sample():
    samples = [{"t_s": t, "rss_mb": r, "threads": 4, "fds": 10}
               for t, r in ((0.0, 100.0), (5.0, 200.0), (10.0, 204.0), (15.0, 202.0))]
    mem = memory_summary(samples, 4.0)
    assert mem["rss_warmup_mb"] == 200.0 and mem["rss_end_mb"] == 202.0
    assert mem["growth_pct"] == pytest.approx(1.0) and mem["rss_max_after_warmup_mb"] == 204.0
    # the end is the last sample of the load; the one after the drain is reported beside it
    mem = memory_summary(samples, 4.0, load_end_s=12.0)
    assert mem["rss_end_mb"] == 204.0 and mem["growth_pct"] == pytest.approx(2.0)
    assert mem["rss_after_drain_mb"] == 202.0
    assert memory_summary(samples, 20.0)["growth_pct"] is None


def test_soak_user_errors(capsys):
    assert main(["bench", "soak", "--serve", "x", "--fraction", "0"]) == 2
    assert main(["bench", "soak", "--serve", "x", "--lanes", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("prismad bench: error:") for line in err)
