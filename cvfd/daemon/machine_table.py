"""The workstation machine's transition table: its states and transitions, in the dict form
:class:`transitions.extensions.HierarchicalMachine` takes.

:func:`transition_table` builds them for one :class:`TableHost` (the
:class:`~cvfd.daemon.machine.WorkstationMachine`): the guards are named (the diagram shows the names) and only read
the host's job and policy; the ``before``/``after`` callbacks are the host's bookkeeping. The running machine and
its mermaid diagram are built from the same table. The policy in words: docs/state-machine.md.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

from transitions import EventData

from cvfd.daemon.machine_states import PAUSABLE_STEPS, SLOT_STEPS, TOP_STATES, JobProgress


class TableHost(Protocol):
    """What the table's guards read and its callbacks call: the machine's policy, its job and its bookkeeping."""

    max_retakes: int
    grasp_retries: int
    push_retries: int

    @property
    def job(self) -> JobProgress | None: ...
    @property
    def pause_pending(self) -> bool: ...
    def _start_job(self, event: EventData) -> None: ...
    def _start_slot(self, event: EventData) -> None: ...
    def _pause_after_motion(self, event: EventData) -> None: ...
    def _count_push(self, event: EventData) -> None: ...
    def _slot_done(self, event: EventData) -> None: ...
    def _retake(self, event: EventData) -> None: ...
    def _skip_perception(self, event: EventData) -> None: ...
    def _skip_planning(self, event: EventData) -> None: ...
    def _grasp_failed_paused(self, event: EventData) -> None: ...
    def _plan_failed_paused(self, event: EventData) -> None: ...
    def _grasp_retry(self, event: EventData) -> None: ...
    def _skip_grasp(self, event: EventData) -> None: ...
    def _remember_step(self, event: EventData) -> None: ...
    def _queue_pause(self, event: EventData) -> None: ...
    def _cancel_pause(self, event: EventData) -> None: ...
    def _resumed(self, event: EventData) -> None: ...


def _named(name: str, fn: Callable[[EventData], bool]) -> Callable[[EventData], bool]:
    fn.__name__ = name
    fn.__qualname__ = name
    return fn


def transition_table(m: TableHost) -> tuple[list[Any], list[dict[str, Any]]]:
    """States and transitions of ``m``'s machine (shared by the running machine and its diagram)."""
    states: list[Any] = [
        "booting",
        "idle",
        {"name": "job", "children": ["ready", *SLOT_STEPS], "initial": "ready"},
        "teaching",
        "paused",
        "fault",
        "estopped",
    ]
    pending = _named("pause_pending", lambda e: m.pause_pending)
    slots_left = _named("slots_left", lambda e: bool(m.job and m.job.remaining))
    retake_left = _named("retake_left", lambda e: bool(m.job and m.job.view < m.max_retakes))
    retry_left = _named("pod_retry_left", lambda e: bool(m.job and m.job.grasp_attempts < m.grasp_retries))
    push_left = _named("push_left", lambda e: bool(m.job and m.job.pushes < m.push_retries))

    def resume_to(step: str) -> Callable[[EventData], bool]:
        return _named(f"paused_in_{step}", lambda e: bool(m.job and m.job.resume_to == step))

    t: list[dict[str, Any]] = [
        dict(trigger="booted", source="booting", dest="idle"),
        dict(trigger="panel_arrived", source="idle", dest="job", after=m._start_job),
        dict(
            trigger="slot_started",
            source="job_ready",
            dest="job_capturing",
            conditions=[slots_left],
            after=m._start_slot,
        ),
        dict(trigger="captured", source="job_capturing", dest="job_segmenting"),
        dict(trigger="segmented", source="job_segmenting", dest="job_planning"),
        dict(trigger="planned", source="job_planning", dest="job_executing"),
        dict(
            trigger="executed",
            source="job_executing",
            dest="paused",
            conditions=[pending],
            before=m._pause_after_motion,
        ),
        dict(trigger="executed", source="job_executing", dest="job_observing"),
        dict(trigger="observed", source="job_observing", dest="job_logging"),
        dict(
            trigger="push_planned",
            source="job_observing",
            dest="job_executing",
            conditions=[push_left],
            after=m._count_push,
        ),
        dict(trigger="logged", source="job_logging", dest="job_ready", after=m._slot_done),
        dict(trigger="job_done", source="job_ready", dest="idle", unless=[slots_left]),
        dict(
            trigger="perception_refused",
            source=["job_capturing", "job_segmenting"],
            dest="job_capturing",
            conditions=[retake_left],
            after=m._retake,
        ),
        dict(
            trigger="perception_refused",
            source=["job_capturing", "job_segmenting"],
            dest="job_ready",
            after=m._skip_perception,
        ),
        dict(trigger="plan_failed", source="job_planning", dest="job_ready", after=m._skip_planning),
        # A transplant's place that did not plan during its pick (the arm went back): a
        # queued pause takes effect there.
        dict(
            trigger="plan_failed",
            source="job_executing",
            dest="paused",
            conditions=[pending],
            before=m._plan_failed_paused,
        ),
        dict(trigger="plan_failed", source="job_executing", dest="job_ready", after=m._skip_planning),
        # A failed grasp ends the motion: a queued pause takes effect there too.
        dict(
            trigger="grasp_failed",
            source="job_executing",
            dest="paused",
            conditions=[pending],
            before=m._grasp_failed_paused,
        ),
        dict(
            trigger="grasp_failed",
            source="job_executing",
            dest="job_planning",
            conditions=[retry_left],
            after=m._grasp_retry,
        ),
        dict(trigger="grasp_failed", source="job_executing", dest="job_ready", after=m._skip_grasp),
        dict(trigger="pause", source=[f"job_{s}" for s in PAUSABLE_STEPS], dest="paused", before=m._remember_step),
        dict(trigger="pause", source="job_executing", dest=None, after=m._queue_pause),
        dict(trigger="resume", source="job_executing", dest=None, conditions=[pending], after=m._cancel_pause),
        *(
            dict(
                trigger="resume",
                source="paused",
                dest=f"job_{s}",
                conditions=[resume_to(s)],
                after=m._resumed,
            )
            for s in PAUSABLE_STEPS
        ),
        dict(trigger="abort", source=["job", "paused"], dest="idle"),
        dict(trigger="robot_fault", source=["booting", "idle", "job", "paused", "teaching"], dest="fault"),
        dict(trigger="recovered", source="fault", dest="idle"),
        dict(trigger="estop", source=list(TOP_STATES), dest="estopped"),
        dict(trigger="reset", source="estopped", dest="idle"),
        dict(trigger="teach_start", source="idle", dest="teaching"),
        dict(trigger="teach_stop", source="teaching", dest="idle"),
    ]
    return states, t
