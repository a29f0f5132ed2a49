"""Several active demonstrations of a task: each slot planned with the one taught
nearest to it first, the others after; the store keeps the active set."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from cvfd.daemon.store import Store
from cvfd.daemon.task_planning import TaughtSkill, by_fit, demonstration_fit, plan_with_demonstrations
from cvfd.errors import ContactForeseenError, DataError, PlanningError


def _slot(x: float, z: float, angle_deg: float = 45.0) -> pin.SE3:
    return pin.SE3(pin.utils.rotate("y", np.radians(90.0 + angle_deg)), np.array([x, 0.0, z]))


HIGH = TaughtSkill(1, skill=None, T_base_slot=_slot(0.55, 0.50))  # type: ignore[arg-type]
LOW = TaughtSkill(2, skill=None, T_base_slot=_slot(0.55, 0.18))  # type: ignore[arg-type]
NONE = TaughtSkill(3, skill=None, T_base_slot=None)  # type: ignore[arg-type]


def test_the_nearest_taught_slot_fits_best():
    assert [t.demonstration_id for t in by_fit([HIGH, LOW, NONE], _slot(0.55, 0.20))] == [2, 1, 3]
    assert [t.demonstration_id for t in by_fit([LOW, HIGH], _slot(0.55, 0.45))] == [1, 2]
    # The axis counts too: a slot as high, but 30 degrees steeper, fits less well.
    steep = demonstration_fit(HIGH, _slot(0.55, 0.50, 75.0))
    assert steep == pytest.approx(0.2 * np.radians(30.0), abs=1e-6) and steep > demonstration_fit(
        HIGH, _slot(0.55, 0.5)
    )


def test_the_next_demonstration_plans_where_the_best_fitting_one_cannot():
    tried = []

    def plan_one(t):
        tried.append(t.demonstration_id)
        if t.demonstration_id == 2:
            raise ContactForeseenError("the hand would touch tube1/slot1/collar", "panel")
        return f"motion of {t.demonstration_id}"

    used, motion = plan_with_demonstrations([HIGH, LOW], _slot(0.55, 0.20), plan_one)
    assert tried == [2, 1] and used is HIGH and motion == "motion of 1"


def test_when_none_plans_the_best_fitting_ones_error_leads():
    def plan_one(t):
        if t.demonstration_id == 2:
            raise ContactForeseenError("pod phase: would touch the sapling tray", "sapling tray")
        raise PlanningError("cannot follow a screw")

    with pytest.raises(ContactForeseenError) as e:  # its type kept: the caller may try another pod
        plan_with_demonstrations([HIGH, LOW], _slot(0.55, 0.20), plan_one)
    assert e.value.what == "sapling tray"
    assert str(e.value).startswith("demonstration 2 (the best fit): pod phase")
    assert "Also tried demonstration 1: cannot follow a screw" in str(e.value)
    with pytest.raises(PlanningError, match="^cannot follow"):  # one demonstration: its own message
        plan_with_demonstrations([HIGH], _slot(0.55, 0.20), plan_one)
    with pytest.raises(DataError, match="no active demonstration"):
        plan_with_demonstrations([], _slot(0.55, 0.20), plan_one)


def test_the_store_keeps_several_active_demonstrations(tmp_path):
    with Store(tmp_path / "s.sqlite") as store:
        a = store.register_demonstration("transplant", "/d/a.mcap")
        b = store.register_demonstration("transplant", "/d/b.mcap")
        h = store.register_demonstration("harvest", "/d/h.mcap")
        assert [r.id for r in store.active_demonstrations("transplant")] == [b]  # teaching replaces
        store.activate_demonstration(a, alongside=True)
        assert [r.id for r in store.active_demonstrations("transplant")] == [b, a]  # newest first
        assert store.active_demonstration("transplant").id == b
        assert [r.id for r in store.active_demonstrations("harvest")] == [h]
        store.deactivate_demonstration(b)
        assert [r.id for r in store.active_demonstrations("transplant")] == [a]
        store.activate_demonstration(b)  # not alongside: the only one again
        assert [r.id for r in store.active_demonstrations("transplant")] == [b]
        with pytest.raises(Exception, match="unknown demonstration"):
            store.deactivate_demonstration(99)


@pytest.mark.slow
def test_a_job_plans_with_the_active_demonstrations(make_cell, taught):
    from workstation_fixtures import GOOD_SLOTS

    c = make_cell()
    first = c.ws.store.active_demonstration("transplant").id
    second = c.ws.store.register_demonstration("transplant", taught["path"])
    c.ws.store.activate_demonstration(first, alongside=True)
    reply, done = c.run_panel([GOOD_SLOTS[0]], timeout_s=60)
    assert reply["demonstration_ids"] == [second, first]
    (result,) = c.of("task_result")
    assert result["succeeded"], result
    # Both were taught on the same slot: a tie, the newest first.
    (task,) = [t for t in c.ws.store.tasks() if tuple(t.slot_id) == GOOD_SLOTS[0]]
    assert task.demonstration_id == second
