"""``cvfd sim --workstations N``: a farm of simulated workstations behind one router, the
dashboard watching them all."""

from __future__ import annotations

import json
import re

import pytest

from cvfd.cli import main
from cvfd.cli.args import EXIT_ERROR


@pytest.mark.slow
def test_two_workstations_work_at_once_and_the_dashboard_sees_both(tmp_path, capsys):
    rc = main(["sim", "--workstations", "2", "--slots", "1", "--web", "0", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert rc == 0, out[-3000:]
    assert "the dashboard saw 2 workstation(s), at most 2 live at once" in out
    for name in ("ws0", "ws1"):
        summary = json.loads((tmp_path / name / "summary.json").read_text())
        assert summary["prefix"] == f"cvf/sim/{name}" and summary["unexpected"] == []
        assert re.search(rf"^\[{name}\]   transplant: \d+/\d+ tasks succeeded", out, re.M)
    assert json.loads((tmp_path / "ws1" / "summary.json").read_text())["seed"] == 1  # seeds differ


def test_a_farm_needs_one_workstation_or_more(tmp_path, capsys):
    assert main(["sim", "--workstations", "0", "--out", str(tmp_path)]) == EXIT_ERROR
    assert "--workstations: expected 1 or more, got 0" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # refused before anything started
