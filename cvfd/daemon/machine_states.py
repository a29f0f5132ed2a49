"""The workstation machine's vocabulary: its states, its triggers, and the records it hands out.

:data:`SLOT_STEPS`, :data:`PAUSABLE_STEPS`, :data:`TOP_STATES`, :data:`ALL_STATES` and :data:`TRIGGERS` name what
:class:`~cvfd.daemon.machine.WorkstationMachine` knows; :class:`StateError` is what every refused trigger raises,
:class:`Outcome` what every accepted one returns, :class:`JobProgress` the running job (the machine's to change,
everyone else's to read) and :class:`JobReport` a released panel. Plain data, no machine: importable anywhere
(``cvfd.daemon.machine`` re-exports every name).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from cvfd.errors import CvfdError

#: Steps of one slot, in order (children of the ``job`` state, after ``ready``).
SLOT_STEPS: tuple[str, ...] = ("capturing", "segmenting", "planning", "executing", "observing", "logging")
#: Steps that may be paused directly (no task motion runs in them; a camera move is
#: repeated on resume).
PAUSABLE_STEPS: tuple[str, ...] = ("ready", "capturing", "segmenting", "planning", "observing", "logging")
#: Top-level states.
TOP_STATES: tuple[str, ...] = ("booting", "idle", "job", "teaching", "paused", "fault", "estopped")
#: Every leaf state, as :attr:`WorkstationMachine.state` spells it.
ALL_STATES: tuple[str, ...] = (
    "booting",
    "idle",
    "job_ready",
    *(f"job_{s}" for s in SLOT_STEPS),
    "teaching",
    "paused",
    "fault",
    "estopped",
)
#: Every trigger the machine knows.
TRIGGERS: tuple[str, ...] = (
    "booted",
    "panel_arrived",
    "slot_started",
    "captured",
    "segmented",
    "planned",
    "executed",
    "observed",
    "push_planned",
    "logged",
    "job_done",
    "perception_refused",
    "plan_failed",
    "grasp_failed",
    "robot_fault",
    "pause",
    "resume",
    "abort",
    "estop",
    "reset",
    "teach_start",
    "teach_stop",
    "recovered",
)


class StateError(CvfdError):
    """A trigger is not allowed in the current state (or its guard refused it).

    ``state`` and ``trigger`` name what was refused, ``allowed`` lists the triggers the
    state accepts; the message says it in words, for the daemon's error reply."""

    def __init__(self, message: str, state: str, trigger: str, allowed: Sequence[str] = ()):
        super().__init__(message)
        self.state = state
        self.trigger = trigger
        self.allowed = tuple(allowed)


@dataclass(frozen=True)
class Outcome:
    """What an accepted trigger did: ``source`` → ``dest`` (equal for internal ones),
    and a note in words (retake, skip, queued pause …), empty when there is nothing to say."""

    trigger: str
    source: str
    dest: str
    note: str = ""
    #: The job's report when this trigger released the panel (job_done, abort, fault, estop).
    report: "JobReport | None" = None


@dataclass
class JobProgress:
    """The running panel job (mutable; read it, do not change it)."""

    panel: str
    slots: tuple[str, ...]
    remaining: list[str]
    done: list[str] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)
    current: str | None = None
    #: Retakes of the current slot so far; the view pose index to capture from.
    view: int = 0
    #: Failed grasps of the current slot so far.
    grasp_attempts: int = 0
    #: Recovery motions (a pod pushed into its seat) of the current slot so far.
    pushes: int = 0
    #: The step to go back to on ``resume`` while paused.
    resume_to: str | None = None


@dataclass(frozen=True)
class JobReport:
    """A released panel: which slots were done, skipped (with reasons), not started, and
    the slot that was in progress when the job stopped (its outcome is unknown)."""

    panel: str
    ended_by: str
    done: tuple[str, ...]
    skipped: dict[str, str]
    remaining: tuple[str, ...]
    interrupted: str | None = None
    interrupted_step: str | None = None

    @property
    def completed(self) -> bool:
        return self.ended_by == "job_done"


#: ``listener(old, new, trigger)``: told of every state change, after it.
Listener = Callable[[str, str, str], None]
#: ``hook()``: run on every e-stop, before the state changes.
EstopHook = Callable[[], None]
