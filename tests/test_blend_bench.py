"""cvfd bench blending on a few slots: both ways planned, the figures it reports hold."""

from __future__ import annotations

import json

from cvfd.bench.blending import run_blending_bench


def test_the_blending_bench_reports_both_ways_on_the_same_tasks(tmp_path, capsys):
    out = tmp_path / "blending.json"
    summary = run_blending_bench(random_panel_count=0, max_slots=2, json_out=out)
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
