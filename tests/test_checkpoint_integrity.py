"""The torch backend's checkpoint checks: a stored sha256 of the weights, one-line refusals."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from prismad.checkpoint import DIGEST, WEIGHTS, load_model, save_checkpoint, verify_weights, weights_hash
from prismad.planner import TorchPlanner

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def ckpt(xs_model, tmp_path_factory):
    return save_checkpoint(xs_model, tmp_path_factory.mktemp("xs_integrity"))


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_save_writes_the_digest_and_load_verifies_it(ckpt):
    text = (ckpt / DIGEST).read_text()
    assert text == f"{weights_hash(ckpt)}  {WEIGHTS}\n"  # sha256sum's format
    assert verify_weights(ckpt) == (weights_hash(ckpt), True)
    assert TorchPlanner.from_checkpoint(ckpt).model_id.endswith(weights_hash(ckpt)[:12])


def test_flipped_weight_byte_is_refused(ckpt, tmp_path):
    bad = _copy(ckpt, tmp_path / "flipped")
    data = bytearray((bad / WEIGHTS).read_bytes())
    data[-100] ^= 0x01  # inside the last tensor's bytes: safetensors itself reads it fine
    (bad / WEIGHTS).write_bytes(bytes(data))
    with pytest.raises(ValueError, match="does not match model.safetensors.sha256") as err:
        load_model(bad)
    assert "\n" not in str(err.value)


def test_truncated_checkpoint_is_one_line(ckpt, tmp_path):
    for cut, name in ((0.5, "half"), (100, "header")):
        bad = _copy(ckpt, tmp_path / name)
        data = (bad / WEIGHTS).read_bytes()
        (bad / WEIGHTS).write_bytes(data[: int(len(data) * cut) if cut < 1 else cut])
        with pytest.raises(ValueError) as err:  # the stored digest no longer matches
            load_model(bad)
        assert "\n" not in str(err.value)
        (bad / DIGEST).unlink()  # without a digest: safetensors cannot read it, one line too
        with pytest.raises(ValueError, match="not a readable checkpoint") as err:
            load_model(bad)
        assert "\n" not in str(err.value)


def test_serve_with_a_truncated_checkpoint_prints_one_line(ckpt, tmp_path):
    bad = _copy(ckpt, tmp_path / "cut")
    data = (bad / WEIGHTS).read_bytes()
    (bad / WEIGHTS).write_bytes(data[: len(data) // 3])
    (bad / DIGEST).unlink()
    proc = subprocess.run([sys.executable, "-m", "prismad.cli", "serve", "--model", str(bad),
                           "--backend", "torch", "--port", "1"], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "not a readable checkpoint" in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr


def test_checkpoint_without_digest_still_loads(ckpt, tmp_path):
    old = _copy(ckpt, tmp_path / "legacy")
    (old / DIGEST).unlink()  # saved before digests existed
    assert verify_weights(old) == (weights_hash(old), False)
    load_model(old)
