"""The examples in examples/ run as a user would run them, and say what they should."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _run(tmp_path: Path, name: str, *args: str, timeout_s: float = 240.0) -> str:
    done = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args], cwd=tmp_path, capture_output=True, text=True, timeout=timeout_s
    )
    assert done.returncode == 0, f"{name} failed:\n{done.stdout}\n{done.stderr}"
    return done.stdout


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory) -> tuple[Path, str]:
    tmp = tmp_path_factory.mktemp("examples")
    out = _run(tmp, "segment_and_transfer.py")
    return tmp / "demo_transplant.mcap", out


def test_segment_and_transfer(demo_file):
    path, out = demo_file
    assert path.is_file()
    assert "screw segments" in out and "pod:" in out and "slot:" in out
    assert "key pose at slot" in out and "then grasp" in out and "then release" in out


def test_read_mcap(demo_file, tmp_path):
    out = _run(tmp_path, "read_mcap.py", str(demo_file[0]))
    assert out.startswith("transplant:") and "object pod" in out and "object slot" in out
    assert "grasp at t =" in out and "release at t =" in out


@pytest.mark.slow
def test_plan_and_check(demo_file, tmp_path):
    out = _run(tmp_path, "plan_and_check.py", str(demo_file[0]))
    assert "checked" in out and "Hz" in out and "the TCP ends at" in out


@pytest.mark.slow
def test_send_a_job(make_cell, tmp_path):
    cell = make_cell(bus=True)
    out = _run(tmp_path, "send_a_job.py", cell.endpoint, "cvf/test/ws", timeout_s=240.0)
    assert "workstation state: idle" in out and "accepted; slots [[1, 1]]" in out, out
    assert "slot [1, 1]: succeeded" in out and "panel P7 done (job_done)" in out, out
