"""checkpoints/tiny/recipe.sh, the shipped models' recipe, run with a stand-in for ``prismad``
that only records its arguments: the steps, their order and schedule, and resuming."""

from __future__ import annotations

import os
import shlex
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "checkpoints" / "tiny" / "recipe.sh"


def _stub(tmp_path: Path, fail_on: str | None = None) -> Path:
    """An executable that appends its argv to calls.log (and fails when an argument equals
    ``fail_on``, as an interrupted training would)."""
    log = tmp_path / "calls.log"
    stub = tmp_path / "prismad-stub"
    fail = f'for a in "$@"; do [[ "$a" == {shlex.quote(fail_on)} ]] && exit 3; done\n' if fail_on else ""
    stub.write_text(f'#!/usr/bin/env bash\n{fail}printf "%s\\n" "$*" >> {shlex.quote(str(log))}\n')
    stub.chmod(0o755)
    return stub


def _run(tmp_path: Path, stub: Path, **env) -> subprocess.CompletedProcess:
    full = {**os.environ, "PRISMAD": str(stub), "PARALLEL": "0", **env}
    return subprocess.run(["bash", str(RECIPE), str(tmp_path / "runs"), "synthetic"], cwd=tmp_path,
                          env=full, capture_output=True, text=True, timeout=60)


def _calls(tmp_path: Path) -> list[list[str]]:
    log = tmp_path / "calls.log"
    return [line.split() for line in log.read_text().splitlines()] if log.exists() else []


def _opt(call: list[str], name: str) -> str | None:
    return call[call.index(name) + 1] if name in call else None


def test_recipe_schedule_of_each_variant(tmp_path):
    r = _run(tmp_path, _stub(tmp_path))
    assert r.returncode == 0, r.stdout + r.stderr
    calls = _calls(tmp_path)
    runs = str(tmp_path / "runs")
    # 1. perception + base planner, six plan modes, sequence lanes
    first = calls[0]
    assert _opt(first, "--out") == runs and _opt(first, "--plan-modes") == "6" and _opt(first, "--epochs") == "4"

    def stage1_cycles(cfg: str) -> list[tuple[str, str, str]]:
        return [(_opt(c, "--init"), _opt(c, "--epochs"), _opt(c, "--out")) for c in calls
                if _opt(c, "--config") == cfg and _opt(c, "--stage") == "1" and "--freeze-perception" in c
                and _opt(c, "--out") != f"{runs}/single150"]

    served, noego = f"{runs}/planner", f"{runs}/noego"
    # the served model: three cycles, each continuing the last, the last one writes OUT/stage1
    assert stage1_cycles("tiny") == [(f"{runs}/stage1", "30", f"{served}/base1"),
                                     (f"{served}/base1/stage1", "30", f"{served}/base2"),
                                     (f"{served}/base2/stage1", "60", served)]
    # the paper-protocol model: the same from the same perception, with a fourth cycle of 60
    cfg = "configs/tiny_no_ego_status.json"
    assert stage1_cycles(cfg) == [(f"{runs}/stage1", "30", f"{noego}/base1"),
                                  (f"{noego}/base1/stage1", "30", f"{noego}/base2"),
                                  (f"{noego}/base2/stage1", "60", f"{noego}/base3"),
                                  (f"{noego}/base3/stage1", "60", noego)]
    for c in calls[1:]:
        assert "--freeze-perception" in c and _opt(c, "--lr") in ("1e-3", None)
    # experts from each variant's last cycle, then its router
    for cfg_name, out in (("tiny", served), (cfg, noego)):
        mine = [c for c in calls if _opt(c, "--config") == cfg_name and _opt(c, "--out") == out]
        assert [(_opt(c, "--stage"), _opt(c, "--epochs")) for c in mine] == [("1", "60"), ("2", "30"), ("3", "5")]
        assert _opt(mine[1], "--init") == f"{out}/stage1"
    # controls from the served model
    single = [c for c in calls if _opt(c, "--out") == f"{runs}/single150"]
    assert len(single) == 1 and _opt(single[0], "--init") == f"{served}/stage1"
    assert any(_opt(c, "--fusion") == "gating" and _opt(c, "--init") == f"{served}/stage2" for c in calls)


def test_recipe_resumes_where_it_stopped(tmp_path):
    """A step that fails stops the recipe; run again, the finished steps are skipped and the
    failed one runs again with --resume."""
    broken = f"{tmp_path}/runs/noego/base3"
    r = _run(tmp_path, _stub(tmp_path, fail_on=broken))
    assert r.returncode != 0
    before = _calls(tmp_path)
    assert not any(_opt(c, "--out") == f"{tmp_path}/runs/noego" for c in before)  # stopped there
    (tmp_path / "calls.log").unlink()
    r = _run(tmp_path, _stub(tmp_path))
    assert r.returncode == 0, r.stdout + r.stderr
    again = _calls(tmp_path)
    assert _opt(again[0], "--out") == broken and "--resume" in again[0]
    assert "recipe: perception done" in r.stdout and "recipe: planner-planner-cycle1 done" in r.stdout
    assert not any(_opt(c, "--out") == f"{tmp_path}/runs/planner" for c in again)  # the served model was done
    (tmp_path / "calls.log").unlink()
    r = _run(tmp_path, _stub(tmp_path))
    assert r.returncode == 0 and not _calls(tmp_path)  # everything done: nothing runs


@pytest.mark.parametrize("flag", ["DIFFUSION", "CONTROLS"])
def test_recipe_optional_steps_can_be_skipped(tmp_path, flag):
    r = _run(tmp_path, _stub(tmp_path), **{flag: "0"})
    assert r.returncode == 0, r.stdout + r.stderr
    outs = {_opt(c, "--out") for c in _calls(tmp_path)}
    runs = f"{tmp_path}/runs"
    if flag == "DIFFUSION":
        assert f"{runs}/diffusion" not in outs and f"{runs}/single150" in outs
    else:
        assert f"{runs}/single150" not in outs and f"{runs}/gating" not in outs and f"{runs}/diffusion" in outs
