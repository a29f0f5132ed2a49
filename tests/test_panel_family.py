"""Random panels for the bench: valid draws from physical ranges, files that round-trip,
a bench over them reported per panel."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cvfd.errors import ConfigError
from cvfd.bench.panel_family import PanelFamily, placement_problems, random_panel, random_panels
from cvfd.bench.paper import BenchConfig, Experiment, Trial, bench_panels
from cvfd.bench.report import render, summarise
from cvfd.cell.panel import (
    DEFAULT_PANEL_PATH,
    load_panel_spec,
    panel_spec_from_dict,
    panel_spec_to_toml,
    read_panel_toml,
)

FAMILY = PanelFamily()


@pytest.fixture(scope="module")
def drawn():
    return random_panels(60, seed=11)


def test_draws_stay_in_the_familys_ranges_and_fit_the_cell(drawn):
    for spec in drawn:
        assert FAMILY.n_tubes[0] <= len(spec.tubes) <= FAMILY.n_tubes[1]
        assert FAMILY.yaw_rad[0] <= spec.yaw_rad <= FAMILY.yaw_rad[1]
        for tube in spec.tubes:
            assert FAMILY.slot_diameter_m[0] <= tube.slot_diameter_m <= FAMILY.slot_diameter_m[1]
            assert FAMILY.slot_angle_rad[0] <= tube.slot_angle_rad <= FAMILY.slot_angle_rad[1]
            assert tube.outer_diameter_m in FAMILY.tube_outer_diameters_m
            assert FAMILY.n_slots[0] <= tube.n_slots <= FAMILY.n_slots[1]
        assert placement_problems(spec) == []


def test_the_family_varies_what_it_should(drawn):
    assert len({len(s.tubes) for s in drawn}) == FAMILY.n_tubes[1] - FAMILY.n_tubes[0] + 1
    assert any(len(set(s.tubes)) > 1 for s in drawn), "no panel with mixed tubes"
    angles = [math.degrees(t.slot_angle_rad) for s in drawn for t in s.tubes]
    assert min(angles) < 38 and max(angles) > 57
    yaws = [math.degrees(s.yaw_rad) for s in drawn]
    assert min(yaws) < -6 and max(yaws) > 6


def test_a_drawn_spec_written_as_a_file_loads_back_equal(drawn, tmp_path):
    for spec in drawn[:10] + [load_panel_spec(DEFAULT_PANEL_PATH)]:
        path = tmp_path / f"{spec.name}.toml"
        path.write_text(panel_spec_to_toml(spec))
        assert load_panel_spec(path) == spec


def test_draws_are_reproducible_by_seed():
    assert random_panels(3, seed=4) == random_panels(3, seed=4)
    assert random_panels(3, seed=4) != random_panels(3, seed=5)
    assert [s.name for s in random_panels(2, seed=4)] == ["random-4-0", "random-4-1"]


@pytest.mark.parametrize(
    "key, value, named",
    [
        ("slot_spacing_m", 0.01, "slot_spacing_m"),
        ("collar_length_m", 0.001, "collar_length_m"),
        ("slot_angle_rad", 1.5, "slot_angle_rad"),
        ("collar_outer_diameter_m", 0.2, "collar_outer_diameter_m"),
    ],
)
def test_a_spoilt_draw_is_refused_by_the_loader_naming_the_key(drawn, key, value, named):
    doc = read_panel_toml(panel_spec_to_toml(drawn[0]))
    doc["tubes"][0][key] = value
    with pytest.raises(ConfigError, match=rf"tubes\[0\].*{named}"):
        panel_spec_from_dict(doc, "spoilt.toml")


def test_placement_refuses_a_panel_over_a_tray_or_out_of_reach(drawn):
    spec = drawn[0]
    from dataclasses import replace

    far = replace(spec, position_m=(1.2, spec.position_m[1], 0.0))
    assert any("working band" in p for p in placement_problems(far))
    over_tray = replace(spec, position_m=(0.40, -0.35, 0.0), yaw_rad=0.0)
    assert any("sapling tray" in p for p in placement_problems(over_tray))


def test_a_family_that_cannot_fit_the_cell_is_refused():
    with pytest.raises(ConfigError, match="no valid panel"):
        random_panel(np.random.default_rng(0), PanelFamily(mouth_distance_m=(0.9, 1.0)))
    with pytest.raises(ConfigError, match="low <= high"):
        PanelFamily(slot_angle_rad=(1.0, 0.5))


def test_bench_panel_entries():
    specs = bench_panels(("random:2", str(DEFAULT_PANEL_PATH)), seed=7)
    assert [s.name for s in specs] == ["random-7-0", "random-7-1", "default"]
    for bad in ("random:0", "random:x", "random:"):
        with pytest.raises(ConfigError, match="random:N"):
            bench_panels((bad,), seed=0)


def test_the_report_splits_panels_and_refusals():
    def trial(panel, ok, reason):
        return Trial("harvest", "cvfd", 0, 0, panel, (0, 1), "30 mm / 45 deg", "30 mm / 45 deg", ok, reason)

    s = summarise(
        [
            trial("p1", True, "success"),
            trial("p1", False, "not planned: slot (0, 1) out of reach"),
            trial("p2", False, "stem not pulled out"),
            trial("p2", True, "success"),
        ]
    )["harvest"]["cvfd"]
    assert s["by_panel"]["p1"]["successes"] == 1 and s["by_panel"]["p1"]["refused"] == 1
    assert s["by_panel"]["p2"]["refused"] == 0 and s["by_panel"]["p2"]["ci95"][1] <= 1.0
    assert s["refused"] == 1 and s["failed_after_moving"] == 1
    text = render({"harvest": {"cvfd": s}})
    assert "1 refused before moving, 1 failed after moving" in text and "p2: 1/2" in text


@pytest.mark.slow
def test_a_bench_on_a_random_panel_taught_anywhere_runs():
    exp = Experiment(
        BenchConfig(
            panels=("random:1",), demo_tube=None, demos=1, trials=1, tasks=("transplant",), methods=("cvfd",), seed=2
        )
    )
    [result] = exp.run()
    assert result.panel == "random-2-0"
    assert (
        result.observed is not None
        and result.observed != "not attempted"
        or result.reason.startswith(("not planned", "slot not seen"))
    )
    assert exp.demonstrations[0]["panel"] == "random-2-0"


def test_a_demonstration_set_is_cvfds_alone():
    with pytest.raises(ConfigError, match="demonstration set"):
        BenchConfig(demo_set=True, methods=("cvfd", "replay"))
    assert BenchConfig(demo_set=True, methods=("cvfd",)).demo_set


@pytest.mark.slow
def test_a_demonstration_set_plans_the_same_trials_with_every_demonstration():
    base = dict(
        panels=("random:1",), demo_tube=None, demos=2, trials=1, tasks=("transplant",), methods=("cvfd",), seed=3
    )
    alone = Experiment(BenchConfig(**base))
    together = Experiment(BenchConfig(**base, demo_set=True))
    a, b = alone.run(), together.run()
    assert [(r.demo, r.slot) for r in a] == [(r.demo, r.slot) for r in b]  # the same trials
    assert [d["slot"] for d in alone.demonstrations] == [d["slot"] for d in together.demonstrations]
    # With both active, a trial fails only where neither demonstration plans alone.
    for r_alone, r_set in zip(a, b):
        if r_set.reason.startswith("not planned"):
            assert r_alone.reason.startswith("not planned")


@pytest.mark.slow
def test_a_low_flat_slot_is_seen_from_a_turned_view():
    """On random panel 9 of seed 1 (90 mm tubes, 32 deg slots, the lowest at 0.16 m) the
    wrist met its stop on the way to every upright view of slot (1, 0); turned by half a
    turn, the view is reached and the slot estimated."""
    from cvfd.config import load_config
    from cvfd.bench.paper import _session
    from cvfd.perception.look import look_at_slot
    from cvfd.perception.prior import ViewConfig, slot_prior
    from cvfd.perception.segmenters import build_segmenter
    from cvfd.planning.robot_model import PandaModel

    cfg = load_config()
    spec = random_panels(10, seed=1)[9]
    session = _session(spec, 5, BenchConfig())
    model = PandaModel()
    look = look_at_slot(
        session.robot,
        session.camera,
        model,
        slot_prior(spec, (1, 0)),
        build_segmenter(),
        ViewConfig(),
        time_scaling=cfg.time_scaling,
        cell=cfg.cell.cell_model(model, spec),
    )
    assert look.estimate is not None, look.refusals
    assert abs(look.view.roll_rad) == pytest.approx(np.pi)
    assert all("joint(s) [4] at their limit" in r for r in look.refusals)
    error = look.estimate.T_base_slot.translation - session.workcell.slot_pose((1, 0)).translation
    assert np.linalg.norm(error) < 0.002
