"""cvfd bench blending on a few slots: both ways planned, the figures it reports hold."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cvfd.bench.blending import compare_with, read_motions, run_blending_bench
from cvfd.bench import blending
from cvfd.cell.panel import DEFAULT_PANEL_PATH, load_panel_spec
from cvfd.errors import ConfigError


def test_the_blending_bench_reports_both_ways_on_the_same_tasks(tmp_path, capsys):
    out = tmp_path / "blending.json"
    first_two = [list(sid) for sid in load_panel_spec(DEFAULT_PANEL_PATH).slot_ids()[:2]]
    earlier = tmp_path / "earlier.json"  # an earlier version's motions: one task, much slower
    earlier.write_text(
        json.dumps({"tasks": {"transplant": [{"panel": "default", "slot": first_two[0], "blended_s": 99.0}]}})
    )
    summary = run_blending_bench(random_panel_count=0, max_slots=2, json_out=out, against=earlier)
    text = capsys.readouterr().out
    assert "transplant" in text and "harvest" in text and "whole-path bound" in text
    for kind in ("transplant", "harvest"):
        s = summary[kind]
        assert s["tasks"] + s["refused"] == 2 and s["tasks"] >= 1
        assert s["longer"] == 0 and s["shorter"] + s["equal"] == s["tasks"]
        assert s["all_within_limits"]
        assert s["added_m"]["max"] <= 3e-4 and s["added_rad"]["max"] <= 3.5e-3
        assert s["vs_bound"]["p50"] >= 0.99  # nothing beats the time-optimal bound
        assert s["vs_bound_planned_to"]["p50"] < s["vs_bound"]["p50"]
    assert len(json.loads(out.read_text())["tasks"]["harvest"]) == summary["harvest"]["tasks"]
    against = summary["against"]
    assert "against" in text and against["transplant"]["tasks"] == 1 and against["transplant"]["shorter"] == 1
    assert against["transplant"]["missing"] == summary["transplant"]["tasks"] - 1
    assert against["harvest"] == {"tasks": 0, "missing": summary["harvest"]["tasks"]}
    # the run against its own JSON: every task in both, every one equal
    rows = json.loads(out.read_text())["tasks"]
    motions, digests = read_motions(out)
    itself = compare_with(rows["harvest"], motions["harvest"])
    assert itself["tasks"] == summary["harvest"]["tasks"] and itself["equal"] == itself["tasks"]
    # the file the README names was planned from the demonstrations this bench teaches
    _, shipped = read_motions(Path(__file__).parents[1] / "docs" / "bench-data" / "blending-d3a035f.json")
    assert shipped == digests


def test_an_earlier_run_from_other_demonstrations_is_refused_before_planning(tmp_path, monkeypatch):
    earlier = tmp_path / "earlier.json"
    earlier.write_text(json.dumps({"demonstrations": {"harvest": "0000000000000000"}, "tasks": {"harvest": []}}))
    monkeypatch.setattr(blending, "plan_slot_task", lambda *a, **k: pytest.fail("planned despite the refusal"))
    with pytest.raises(ConfigError, match="other demonstrations"):
        run_blending_bench(random_panel_count=0, max_slots=1, against=earlier)


@pytest.mark.parametrize("text", ["not json", "[]", '{"tasks": {"harvest": [{"panel": "default"}]}}'])
def test_an_earlier_run_that_is_not_this_benchs_json_is_refused(tmp_path, text):
    bad = tmp_path / "earlier.json"
    bad.write_text(text)
    with pytest.raises(ConfigError, match="--json"):
        read_motions(bad)
    with pytest.raises(ConfigError, match="--json"):
        read_motions(tmp_path / "missing.json")


def test_compare_with_counts_shorter_equal_and_longer():
    rows = [{"panel": "p", "slot": [0, i], "blended_s": 1.0} for i in range(4)]
    earlier = {("p", (0, 0)): 1.1, ("p", (0, 1)): 1.0, ("p", (0, 2)): 0.9}
    c = compare_with(rows, earlier)
    assert (c["tasks"], c["missing"], c["shorter"], c["equal"], c["longer"]) == (3, 1, 1, 1, 1)
    assert c["change"]["min"] == pytest.approx(1.0 / 1.1 - 1.0) and c["change"]["max"] == pytest.approx(1.0 / 0.9 - 1.0)
