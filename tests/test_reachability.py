"""The reachability map of a panel spec (cvfd panel check): what the active
demonstrations serve before a panel arrives, agreeing with how planning goes."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from cvfd.cli import main
from cvfd.config import load_config
from cvfd.daemon.store import Store
from cvfd.daemon.task_planning import TaughtSkill, reachability_map, render_map
from cvfd.errors import PlanningError
from cvfd.bench.baselines import PlanningOptions, plan_cvfd
from cvfd.cell.panel import DEFAULT_PANEL_PATH, load_panel_spec
from cvfd.planning.robot_model import Q_READY, PandaModel
from cvfd.skill.demo_io import read_demonstration
from cvfd.skill.demonstration import TaskInstance
from cvfd.skill.skill import learn_skill

CFG = load_config()
#: The default panel moved this far away from the robot (m): its top far slots are out of
#: the demonstrated approach's reach, its low near ones are not.
FAR_M = 0.36
SAMPLE = [(0, 0), (1, 2), (2, 4), (3, 4)]


@pytest.fixture(scope="module")
def skill(taught):
    return learn_skill(read_demonstration(taught["path"]), CFG.skill)


@pytest.fixture(scope="module")
def far_panel():
    spec = load_panel_spec(DEFAULT_PANEL_PATH)
    x, y, z = spec.position_m
    return dataclasses.replace(spec, name="far", position_m=(x + FAR_M, y, z))


@pytest.fixture(scope="module")
def far_map(far_panel, skill):
    return reachability_map(far_panel, {"transplant": [TaughtSkill(7, skill)]}, CFG, slots=SAMPLE)


def _bench_plans(spec, sid, skill, model) -> bool:
    """The bench's own construction of the same task (cvfd's planner, its options)."""
    cell = CFG.cell
    T = spec.nominal_slot_pose(sid)
    options = PlanningOptions(
        rmrc=CFG.planning,
        time_scaling=CFG.time_scaling,
        cell=cell.cell_model(model, spec),
        panel=cell.panel_model(model, spec, sid, T),
        tray=cell.tray_model(model, 0),
        pod_size_m=cell.pod_size_m,
        slot_turns_rad=cell.slot_turns_rad,
        grasp_tilts_rad=cell.grasp_tilts_rad,
    )
    try:
        plan_cvfd(None, skill, TaskInstance({"pod": cell.T_base_pod(0), "slot": T}), model, Q_READY, options)
    except PlanningError:
        return False
    return True


@pytest.mark.slow
def test_the_map_agrees_with_planning_on_a_sample_of_slots(far_map, far_panel, skill):
    verdicts = {r.slot_id: r.plannable for r in far_map}
    assert set(verdicts.values()) == {True, False}, f"the sample should hold both kinds: {verdicts}"
    model = PandaModel()
    for sid, plannable in verdicts.items():
        assert _bench_plans(far_panel, sid, skill, model) == plannable, sid


def test_the_map_says_why_and_where(far_map, far_panel):
    refused = [r for r in far_map if not r.plannable]
    served = [r for r in far_map if r.plannable]
    assert all(r.reason and r.turn_rad is None for r in refused)
    assert all(r.turn_rad is not None and r.tilt_rad is not None and not r.reason for r in served)
    assert {r.demonstration_id for r in far_map} == {7}
    text = render_map(far_panel, far_map)
    assert f"{len(served)} of {len(SAMPLE)} slots of panel 'far'" in text
    for r in refused:
        assert f"slot ({r.slot_id[0]}, {r.slot_id[1]}): " in text
    doc = json.loads(json.dumps([r.to_json() for r in far_map]))
    assert [d["slot"] for d in doc] == [list(s) for s in SAMPLE]
    assert all(np.isfinite(d["planning_s"]) for d in doc)


@pytest.mark.slow
def test_panel_check_command(tmp_path, taught, capsys):
    store_path = tmp_path / "store.sqlite"
    with Store(store_path) as store:
        store.register_demonstration("transplant", taught["path"])
    config = tmp_path / "cvfd.toml"
    config.write_text(f'[daemon]\nstore_path = "{store_path}"\n')
    spec_file = tmp_path / "two.toml"
    spec = load_panel_spec(DEFAULT_PANEL_PATH)
    from cvfd.cell.panel import panel_spec_to_toml

    small = dataclasses.replace(spec, name="two", tubes=spec.tubes[1:2])
    spec_file.write_text(panel_spec_to_toml(small))
    assert main(["--config", str(config), "panel", "check", str(spec_file), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["panel"] == "two" and len(doc["slots"]) == small.tubes[0].n_slots
    assert all(s["plannable"] and s["kind"] == "transplant" for s in doc["slots"])
    # Nothing to check: a typed error, not a traceback.
    assert main(["--config", str(config), "panel", "check", str(spec_file), "--kind", "harvest"]) == 3
    assert "no demonstration to check" in capsys.readouterr().err
    assert main(["--config", str(config), "panel", "check", "no-such-spec"]) == 3
    assert "unknown panel spec" in capsys.readouterr().err


def test_the_text_map_of_several_demonstrations_leaves_a_shorter_tube_blank():
    """Two demonstrations served the slots; tube 0 has fewer slots than tube 1: its
    missing rows are blank, each served slot names its demonstration."""
    from cvfd.daemon.task_planning import SlotReach
    from cvfd.bench.panel_family import random_panels

    spec = next(s for s in random_panels(20, seed=1) if len({t.n_slots for t in s.tubes}) > 1)
    reach = [
        SlotReach(sid, "harvest", 1 + (sid[1] % 2), sid != spec.slot_ids()[0], "the collar above")
        for sid in spec.slot_ids()
    ]
    text = render_map(spec, reach)
    assert "demonstrations 1, 2" in text and "#1" in text and "#2" in text and "--" in text
    shortest = min(range(len(spec.tubes)), key=lambda i: spec.tubes[i].n_slots)
    top = max(t.n_slots for t in spec.tubes) - 1
    row = next(line for line in text.splitlines() if line.startswith(f"  {top:>4} "))
    cell = row[7 + 8 * shortest : 7 + 8 * (shortest + 1)]
    assert cell.strip() == "", row
