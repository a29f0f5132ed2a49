"""The workstation's state machine (cvfd.daemon.machine)."""

from __future__ import annotations

from pathlib import Path

import pytest

from cvfd.daemon.machine import (
    ALL_STATES,
    TRIGGERS,
    StateError,
    WorkstationMachine,
    docs_block,
)
from cvfd.errors import CvfdError, DataError

DOCS = Path(__file__).resolve().parents[1] / "docs" / "state-machine.md"


def _walk_slot(m: WorkstationMachine) -> None:
    m.slot_started()
    m.captured()
    m.segmented()
    m.planned()
    m.executed()
    m.observed()
    m.logged()


def _idle(**kw) -> tuple[WorkstationMachine, list[tuple[str, str, str]]]:
    seen: list[tuple[str, str, str]] = []
    m = WorkstationMachine(**kw)
    m.add_listener(lambda old, new, trig: seen.append((old, new, trig)))
    m.booted()
    return m, seen


def _in_job(slots=("s1", "s2", "s3"), **kw):
    m, seen = _idle(**kw)
    m.panel_arrived("P1", list(slots))
    return m, seen


def test_full_job_over_three_slots_and_listeners_see_every_transition():
    m, seen = _in_job()
    assert m.state == "job_ready"
    states = []
    for _ in range(3):
        m.slot_started()
        for trig in ("captured", "segmented", "planned", "executed", "observed", "logged"):
            states.append(m.state)
            getattr(m, trig)()
    assert states[:6] == [
        "job_capturing",
        "job_segmenting",
        "job_planning",
        "job_executing",
        "job_observing",
        "job_logging",
    ]
    assert m.job.done == ["s1", "s2", "s3"] and m.job.remaining == []
    out = m.job_done()
    assert m.state == "idle" and m.job is None
    assert out.report.completed and out.report.done == ("s1", "s2", "s3")
    assert out.report.remaining == () and out.report.skipped == {}
    assert m.counters["slots_done"] == 3 and m.counters["jobs_done"] == 1
    # booted + panel_arrived + 3 * 7 + job_done
    assert len(seen) == 1 + 1 + 21 + 1
    assert seen[0] == ("booting", "idle", "booted")
    assert seen[1] == ("idle", "job_ready", "panel_arrived")
    assert seen[2] == ("job_ready", "job_capturing", "slot_started")
    assert seen[-1] == ("job_ready", "idle", "job_done")
    # consecutive: every change starts where the previous one ended
    assert all(a[1] == b[0] for a, b in zip(seen, seen[1:]))


def test_perception_refusal_retakes_then_skips_after_n():
    m, seen = _in_job(max_retakes=2)
    m.slot_started()
    out = m.perception_refused("collar not visible")
    assert m.state == "job_capturing" and m.job.view == 1 and "retake 1/2" in out.note
    m.captured()
    m.perception_refused("too few inliers")  # from segmenting
    assert m.state == "job_capturing" and m.job.view == 2
    out = m.perception_refused("still dark")
    assert m.state == "job_ready"
    assert "s1" in m.job.skipped and "still dark" in m.job.skipped["s1"]
    assert "skipped" in out.note
    assert ("job_capturing", "job_capturing", "perception_refused") in seen
    # the next slot starts with a fresh view count
    m.slot_started()
    assert m.job.current == "s2" and m.job.view == 0
    assert m.counters["retakes"] == 2 and m.counters["slots_skipped"] == 1


def test_zero_retakes_skips_at_first_refusal():
    m, _ = _in_job(slots=["a"], max_retakes=0)
    m.slot_started()
    m.perception_refused("no")
    assert m.state == "job_ready" and list(m.job.skipped) == ["a"]
    assert m.job_done().report.skipped == {"a": m.last_report.skipped["a"]}


def test_planning_failure_skips_the_slot_with_its_reason():
    m, _ = _in_job(slots=["a", "b"])
    m.slot_started()
    m.captured()
    m.segmented()
    out = m.plan_failed("joint 4 at its limit")
    assert m.state == "job_ready" and "joint 4 at its limit" in m.job.skipped["a"]
    assert "skipped" in out.note and m.counters["slots_skipped"] == 1
    with pytest.raises(StateError):
        m.plan_failed("not in planning")


def test_grasp_failure_retries_once_with_next_pod_then_skips():
    m, _ = _in_job(slots=["s1", "s2"])
    m.slot_started()
    m.captured()
    m.segmented()
    m.planned()
    out = m.grasp_failed("pod slipped")
    assert m.state == "job_planning" and m.job.grasp_attempts == 1 and "next pod" in out.note
    m.planned()
    m.grasp_failed("pod slipped again")
    assert m.state == "job_ready" and "pod slipped again" in m.job.skipped["s1"]
    _walk_slot(m)
    rep = m.job_done().report
    assert rep.done == ("s2",) and set(rep.skipped) == {"s1"}
    assert m.counters["grasp_retries"] == 1


def test_robot_fault_stops_job_then_recovered_to_idle():
    m, seen = _in_job()
    m.slot_started()
    m.captured()
    m.segmented()
    m.planned()
    out = m.robot_fault("reflex")
    assert m.state == "fault" and m.job is None
    rep = out.report
    assert not rep.completed and rep.ended_by == "robot_fault"
    assert rep.interrupted == "s1" and rep.interrupted_step == "executing"
    assert rep.remaining == ("s2", "s3")
    with pytest.raises(StateError):
        m.panel_arrived("P2", ["x"])
    m.recovered()
    assert m.state == "idle"
    assert seen[-2:] == [("job_executing", "fault", "robot_fault"), ("fault", "idle", "recovered")]
    assert m.counters["faults"] == 1 and m.counters["jobs_aborted"] == 1


def _drive_to(state: str) -> WorkstationMachine:
    m = WorkstationMachine()
    if state == "booting":
        return m
    m.booted()
    if state == "idle":
        return m
    if state == "teaching":
        m.teach_start()
        return m
    if state == "fault":
        m.robot_fault("test")
        return m
    if state == "estopped":
        m.estop()
        return m
    m.panel_arrived("P", ["s1", "s2"])
    if state == "paused":
        m.pause()
        return m
    path = ["slot_started", "captured", "segmented", "planned", "executed", "observed"]
    for trig in path:
        if m.state == state:
            break
        getattr(m, trig)()
    assert m.state == state
    return m


@pytest.mark.parametrize("state", ALL_STATES)
def test_estop_from_every_state_and_only_reset_leaves(state):
    m = _drive_to(state)
    stopped: list[str] = []
    m.add_estop_hook(lambda: stopped.append(m.state))  # the hook runs before the change
    seen: list[tuple[str, str, str]] = []
    m.add_listener(lambda *a: seen.append(a))
    m.estop()
    assert m.state == "estopped" and stopped == [state]
    assert seen == [(state, "estopped", "estop")]
    assert m.job is None
    for trig in TRIGGERS:
        if trig in ("reset", "estop"):
            continue
        with pytest.raises(StateError) as err:
            getattr(m, trig)(
                *(
                    ["P", ["s"]]
                    if trig == "panel_arrived"
                    else ["why"]
                    if trig in ("perception_refused", "plan_failed", "grasp_failed", "push_planned")
                    else []
                )
            )
        assert err.value.state == "estopped" and err.value.trigger == trig
    m.estop()  # still accepted
    assert m.state == "estopped"
    m.reset()
    assert m.state == "idle"


def test_estop_hook_failure_still_estops():
    m = _drive_to("job_executing")

    def broken() -> None:
        raise RuntimeError("driver gone")

    m.add_estop_hook(broken)
    out = m.estop()
    assert m.state == "estopped" and out.report.interrupted == "s1"
    assert out.report.ended_by == "estop"


def test_estop_reports_every_reachable_state():
    # every leaf state is reachable by _drive_to (so the parametrization covers them all)
    assert {_drive_to(s).state for s in ALL_STATES} == set(ALL_STATES)


def test_pause_during_executing_takes_effect_after_executed():
    m, seen = _in_job()
    m.slot_started()
    m.captured()
    m.segmented()
    m.planned()
    n = len(seen)
    out = m.pause()
    assert m.state == "job_executing" and m.pause_pending and "queued" in out.note
    assert len(seen) == n  # no state change yet
    m.executed()
    assert m.state == "paused" and not m.pause_pending
    with pytest.raises(StateError):
        m.slot_started()
    m.resume()
    assert m.state == "job_observing"  # the outcome is looked at after the pause
    m.observed()
    m.logged()
    assert m.job.done == ["s1"]
    # pause between motions is immediate, and resume returns to the same step
    m.slot_started()
    m.pause()
    assert m.state == "paused"
    m.resume()
    assert m.state == "job_capturing"
    # a queued pause can be cancelled by resume; resume without a queued pause is refused
    m.captured()
    m.segmented()
    m.planned()
    m.pause()
    m.resume()
    assert not m.pause_pending
    with pytest.raises(StateError, match="no pause is queued"):
        m.resume()
    m.executed()
    assert m.state == "job_observing"


def test_an_observed_recoverable_outcome_executes_a_recovery_then_looks_again():
    m, _ = _in_job(slots=["s1", "s2"], push_retries=1)
    m.slot_started()
    m.captured()
    m.segmented()
    m.planned()
    m.executed()
    assert m.state == "job_observing"
    out = m.push_planned("pod on the rim")
    assert m.state == "job_executing" and m.job.pushes == 1 and "pod on the rim" in out.note
    m.executed()
    assert m.state == "job_observing"
    with pytest.raises(StateError, match="has had its 1 recovery motion"):  # once per slot
        m.push_planned("still on the rim")
    m.observed()
    m.logged()
    m.slot_started()
    m.captured()
    m.segmented()
    m.planned()
    m.executed()
    m.push_planned("a fresh slot gets its own retry")
    assert m.counters["push_retries"] == 2
    # paused while looking: resume looks again
    m.executed()
    m.pause()
    assert m.state == "paused"
    m.resume()
    assert m.state == "job_observing"


def test_pause_queued_then_grasp_failure_pauses_and_resume_retries():
    m, _ = _in_job()
    m.slot_started()
    m.captured()
    m.segmented()
    m.planned()
    m.pause()
    m.grasp_failed("slipped")
    assert m.state == "paused"
    m.resume()
    assert m.state == "job_planning" and m.job.grasp_attempts == 1


def test_a_place_that_does_not_plan_during_the_motion_skips_the_slot_and_a_queued_pause_holds():
    m, _ = _in_job(slots=["s1", "s2"])
    for step in (m.slot_started, m.captured, m.segmented, m.planned):
        step()
    m.plan_failed("no turn plans at this tilt")
    assert m.state == "job_ready" and "no turn plans" in m.job.skipped["s1"]
    for step in (m.slot_started, m.captured, m.segmented, m.planned):
        step()
    m.pause()
    m.plan_failed("no turn plans again")
    assert m.state == "paused" and "no turn plans again" in m.job.skipped["s2"]
    m.resume()
    assert m.state == "job_ready"
    assert set(m.job_done().report.skipped) == {"s1", "s2"}


def test_abort_releases_panel_with_remaining_slots():
    m, seen = _in_job()
    _walk_slot(m)
    m.slot_started()
    m.captured()
    out = m.abort()
    assert m.state == "idle" and m.job is None
    rep = out.report
    assert rep.ended_by == "abort" and not rep.completed
    assert rep.done == ("s1",) and rep.remaining == ("s3",)
    assert rep.interrupted == "s2" and rep.interrupted_step == "segmenting"
    assert seen[-1] == ("job_segmenting", "idle", "abort")
    assert m.last_report is rep
    # abort from paused too
    m.panel_arrived("P2", ["a", "b"])
    m.pause()
    rep = m.abort().report
    assert rep.remaining == ("a", "b") and rep.interrupted is None and m.state == "idle"


def test_wrong_state_triggers_raise_state_error_naming_state_and_trigger():
    m = WorkstationMachine()
    with pytest.raises(StateError) as err:
        m.panel_arrived("P", ["s"])
    assert isinstance(err.value, CvfdError)
    assert "'panel_arrived'" in str(err.value) and "'booting'" in str(err.value)
    assert err.value.allowed == ("booted", "robot_fault", "estop")
    m.booted()
    m.panel_arrived("P", ["s"])
    with pytest.raises(StateError, match=r"'panel_arrived' is not allowed in state 'job_ready'"):
        m.panel_arrived("P", ["s"])
    with pytest.raises(StateError, match=r"'captured' is not allowed in state 'job_ready'"):
        m.captured()
    with pytest.raises(StateError, match=r"'job_done' refused in state 'job_ready'.*1 slot"):
        m.job_done()
    _walk_slot(m)
    with pytest.raises(StateError, match=r"'slot_started' refused.*no slot is left"):
        m.slot_started()
    assert m.state == "job_ready"
    m.job_done()
    with pytest.raises(StateError, match=r"'pause' is not allowed in state 'idle'"):
        m.pause()
    with pytest.raises(StateError, match=r"'reset' is not allowed in state 'idle'"):
        m.reset()
    with pytest.raises(StateError, match=r"'teach_stop' is not allowed in state 'idle'"):
        m.teach_stop()
    m.teach_start()
    with pytest.raises(StateError, match=r"'panel_arrived' is not allowed in state 'teaching'"):
        m.panel_arrived("P", ["s"])
    m.teach_stop()
    assert m.state == "idle"


def test_refused_trigger_changes_nothing_and_notifies_nobody():
    m, seen = _in_job()
    before = (m.state, len(seen), m.job.remaining[:])
    with pytest.raises(StateError):
        m.executed()
    assert (m.state, len(seen), m.job.remaining) == before


def test_bad_arguments_are_data_errors():
    m, _ = _idle()
    with pytest.raises(DataError):
        m.panel_arrived("", ["s"])
    with pytest.raises(DataError):
        m.panel_arrived("P", "s1")
    with pytest.raises(DataError):
        m.panel_arrived("P", ["s", "s"])
    with pytest.raises(DataError):
        WorkstationMachine(max_retakes=-1)
    assert m.state == "idle"


def test_a_raising_listener_does_not_break_the_machine_or_other_listeners():
    m = WorkstationMachine()
    seen = []

    def broken(*a):
        raise RuntimeError("publisher down")

    m.add_listener(broken)
    m.add_listener(lambda *a: seen.append(a))
    m.booted()
    assert m.state == "idle" and seen == [("booting", "idle", "booted")]


def test_docs_contain_the_current_diagram():
    diagram = WorkstationMachine().mermaid()
    assert diagram.startswith("---\ncvfd workstation\n---\nstateDiagram-v2")
    for state in ("booting", "job_executing", "estopped", "paused"):
        assert state in diagram
    assert DOCS.is_file(), f"{DOCS} is missing"
    assert docs_block(diagram) in DOCS.read_text(encoding="utf-8"), (
        "docs/state-machine.md is out of date: run `python -m cvfd.daemon.machine docs/state-machine.md`"
    )
