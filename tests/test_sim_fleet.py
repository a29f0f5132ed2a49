"""``cvfd sim --workstations N``: a farm of simulated workstations behind one router, the
dashboard watching them all."""

from __future__ import annotations

import json
import re

import pytest

from cvfd.cli import main
from cvfd.cli.args import EXIT_ERROR
from cvfd.errors import ConfigError


@pytest.mark.slow
def test_two_workstations_work_at_once_and_the_dashboard_sees_both(tmp_path, capsys):
    rc = main(["sim", "--workstations", "2", "--slots", "1", "--web", "0", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert rc == 0, out[-3000:]
    assert "the dashboard saw 2 workstation(s), at most 2 live at once" in out
    for name in ("ws0", "ws1"):
        summary = json.loads((tmp_path / name / "summary.json").read_text())
        assert summary["prefix"] == f"cvf/sim/{name}" and summary["unexpected"] == []
        waits = summary["jobs"]["transplant"]["cpu_waits"]  # issue 19's yardstick: planning, the arm idle
        assert 0 < waits["planning_p50_s"] <= waits["planning_p95_s"] and 0 < waits["share_of_cycle"] < 1
        assert re.search(rf"^\[{name}\]   transplant: \d+/\d+ tasks succeeded", out, re.M)
    assert json.loads((tmp_path / "ws1" / "summary.json").read_text())["seed"] == 1  # seeds differ


def test_a_farm_needs_one_workstation_or_more(tmp_path, capsys):
    assert main(["sim", "--workstations", "0", "--out", str(tmp_path)]) == EXIT_ERROR
    assert "--workstations: expected 1 or more, got 0" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # refused before anything started


def test_the_fleet_bench_measures_what_the_dashboard_received(tmp_path):
    from cvfd.bench.fleet import FleetConfig, run_fleet_bench

    (f,) = run_fleet_bench(FleetConfig((3,), rate_hz=5.0, duration_s=2.0, warmup_s=2.0), json_out=tmp_path / "f.json")
    assert f.seen_by_dashboard == 3 and f.offered_per_s == 15.0
    assert 0.5 * f.offered_per_s < f.received_per_s <= 1.2 * f.offered_per_s
    assert 0 < f.latency_p50_ms <= f.latency_p99_ms <= f.latency_max_ms < 5000 and f.feed_frames > 0
    assert json.loads((tmp_path / "f.json").read_text())["figures"][0]["workstations"] == 3


def test_the_fleet_bench_refuses_sizes_it_cannot_mean():
    from cvfd.bench.fleet import FleetConfig

    with pytest.raises(ConfigError, match="workstations must be 1..500"):
        FleetConfig((0,))
    with pytest.raises(ConfigError, match="rate"):
        FleetConfig(rate_hz=0.0)


def test_the_cpu_wait_share_is_the_compute_phases_over_the_cycle():
    from cvfd.cli.sim import _cpu_waits

    metrics = [
        {"planning_s": 0.1, "slot_fit_s": 0.05, "observe_s": 0.05, "capture_s": 0.07, "cycle_s": 5.0},
        {"planning_s": 0.3, "view_planning_s": 0.1, "observe_s": 0.1, "observe_capture_s": 0.06, "cycle_s": 5.0},
    ]
    waits = _cpu_waits(metrics)
    assert waits["share_of_cycle"] == pytest.approx(0.7 / 10.0)
    assert waits["frame_share_of_cycle"] == pytest.approx(0.13 / 10.0), "the camera's frames apart"
    assert waits["planning_p50_s"] == pytest.approx(0.2) and waits["planning_p95_s"] == pytest.approx(0.29)
    assert _cpu_waits([]) == {}
