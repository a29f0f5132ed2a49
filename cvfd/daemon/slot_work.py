"""A panel job's record, one slot's work in it, and where its time goes.

:class:`Job` is what the accepted job works with (the panel, the skill, the cell
models), fixed for its slots but where the panel's registration moves them. :class:`SlotWork` is the mutable record the job runner fills while one slot walks
capture → segment → plan → execute → observe → log: the images, the slot estimate, the
pod cell, the plan, the execution report, what was observed of the outcome, and a
:class:`TaskTimer` that charges every second to a phase. Times come in two clocks: ``wall`` (this computer: perception, planning) and
``robot`` (the robot's own clock, :attr:`JointState.t_s`: arm motion and gripper
actions; in the simulator it runs faster than the wall clock). A real cell's cycle
time is their sum where they do not overlap.
"""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np
import pinocchio as pin

from cvfd.hal.protocols import Robot
from cvfd.cell.panel import PanelSpec, SlotId
from cvfd.planning.cell_model import CellModel
from cvfd.skill.skill import Skill
from cvfd.daemon.task_planning import TaughtSkill

#: Phases a task's time is charged to (wall clock unless marked robot). ``capture`` and
#: ``observe_capture`` are the camera's frames (the sensor's time); ``view_planning`` and
#: ``observe`` the rest of the view's and of the look's standstill (planning the move where
#: it was not planned ahead, reading the image): this computer's, as are ``slot_fit`` and
#: ``planning``.
WALL_PHASES = ("capture", "view_planning", "slot_fit", "planning", "observe", "observe_capture")
ROBOT_PHASES = ("view_motion", "ready_motion", "motion", "gripper", "observe_motion")


def slot_key(slot_id: SlotId) -> str:
    """The machine's and the bus's name of a slot: ``"tube,slot"``."""
    return f"{slot_id[0]},{slot_id[1]}"


def parse_slot_key(key: str) -> SlotId:
    tube, slot = key.split(",")
    return int(tube), int(slot)


class TaskTimer:
    """Seconds charged to phases. ``with timer.wall("planning"):`` charges the wall
    time of the block in which the arm did not move; :meth:`robot` charges the robot
    clock's advance over the block (read from ``robot.state().t_s``)."""

    def __init__(self, robot: Robot):
        self._robot = robot
        self.seconds: dict[str, float] = defaultdict(float)
        self._t0_wall = time.perf_counter()
        self._t0_robot = self.robot_now()

    def robot_now(self) -> float:
        """The robot's clock (s); NaN if the robot does not answer."""
        try:
            return float(self._robot.state().t_s)
        except Exception:  # noqa: BLE001 - a silent robot must not break the bookkeeping
            return float("nan")

    @contextmanager
    def wall(self, phase: str) -> Iterator[None]:
        """Charge the block's wall time to ``phase``, less the wall time the arm spent
        moving in it (a robot that counts it, ``busy_wall_s``: the daemon's
        :class:`~cvfd.daemon.motion_gate.MotionGate`): the time nothing moved."""
        t0, busy0 = time.perf_counter(), self._busy()
        try:
            yield
        finally:
            self.seconds[phase] += max(time.perf_counter() - t0 - (self._busy() - busy0), 0.0)

    def _busy(self) -> float:
        return float(getattr(self._robot, "busy_wall_s", 0.0))

    @contextmanager
    def robot(self, phase: str) -> Iterator[None]:
        t0 = self.robot_now()
        try:
            yield
        finally:
            dt = self.robot_now() - t0
            if np.isfinite(dt):
                self.seconds[phase] += dt

    def add(self, phase: str, seconds: float) -> None:
        self.seconds[phase] += float(seconds)

    def recharge(self, seconds: float, from_phase: str, to_phase: str) -> None:
        """Move ``seconds`` (at most what ``from_phase`` holds) to ``to_phase``: a
        block timed as one phase of which a measured part belongs to another."""
        moved = min(max(float(seconds), 0.0), self.seconds[from_phase])
        self.seconds[from_phase] -= moved
        self.seconds[to_phase] += moved

    def metrics(self) -> dict[str, float]:
        """Every phase (s), plus ``wall_s`` and ``robot_s`` since the timer started and
        ``robot_t0_s`` / ``robot_t1_s`` (the robot's clock at both ends), and
        ``cycle_s``: robot time plus the wall time of the computing phases (what the
        task takes on a real cell when nothing overlaps)."""
        out = {f"{k}_s": round(float(v), 6) for k, v in sorted(self.seconds.items())}
        out["wall_s"] = round(time.perf_counter() - self._t0_wall, 6)
        t1_robot = self.robot_now()
        robot_s = t1_robot - self._t0_robot
        out["robot_s"] = round(float(robot_s), 6) if np.isfinite(robot_s) else -1.0
        # The robot's clock at both ends: to find the task in the robot's own logs.
        for key, t in (("robot_t0_s", self._t0_robot), ("robot_t1_s", t1_robot)):
            if np.isfinite(t):
                out[key] = float(t)
        compute = sum(self.seconds.get(p, 0.0) for p in WALL_PHASES)
        out["cycle_s"] = round(max(out["robot_s"], 0.0) + compute, 6)
        return out


@dataclass
class Job:
    """The accepted panel job: what it works with, fixed for its slots."""

    panel_id: str
    spec: PanelSpec
    kind: str
    #: The kind's active demonstrations, the newest first: each slot is planned with the
    #: one that fits it best first (:func:`cvfd.daemon.task_planning.plan_with_demonstrations`).
    demonstrations: tuple[TaughtSkill, ...]
    #: The obstacles free-space moves are checked against (None: screws only).
    cell: CellModel | None = None
    #: The same, on the plan-ahead thread's own robot model.
    cell_ahead: CellModel | None = None
    #: (tube index, demonstration id) -> the (turn, tilt) (rad) the last task on that tube
    #: planned at with that demonstration: tried first on its next slot (a tube's slots
    #: are alike; a refusal costs every candidate).
    grasp_by_tube: dict[tuple[int, int], tuple[float, float]] = field(default_factory=dict)
    #: Harvest: how the panel moved since its slots were estimated (base frame; None:
    #: not measured, or within the registration's repeatability). Applied to their poses.
    T_moved_since_planting: pin.SE3 | None = None

    @property
    def demonstration_id(self) -> int:
        """The newest active demonstration's id (the job's own, in events)."""
        return self.demonstrations[0].demonstration_id

    @property
    def skill(self) -> Skill:
        """The newest active demonstration's skill."""
        return self.demonstrations[0].skill


@dataclass
class SlotWork:
    """What the runner knows of the slot in progress (see the module doc)."""

    panel_id: str
    slot_id: SlotId
    kind: str
    timer: TaskTimer
    capture: Any = None
    estimate: Any = None
    T_base_slot: Any = None
    pod_cell: int | None = None
    #: The demonstration the task's motion was planned with (None: not planned yet).
    demonstration_id: int | None = None
    #: The slot whose image gave this slot's estimate (reuse_views), None: its own.
    seen_from: SlotId | None = None
    motion: Any = None
    #: The task's own motion (``motion`` may be a recovery motion later).
    task_motion: Any = None
    report: Any = None
    task_id: int | None = None
    captures: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    #: Each look at the outcome (a recovery motion makes a second), the last one counts.
    outcomes: list = field(default_factory=list)
    #: The image files of those looks (the outcome's evidence).
    look_captures: list[str] = field(default_factory=list)
    #: The camera's move to a look was planned during the motion before it.
    look_planned_ahead: bool = False
    #: The task's motion was planned during the task before it (a harvest).
    task_planned_ahead: bool = False
    #: A transplant's place, being planned on the plan-ahead thread while its pick runs
    #: (a Future of the whole task's MotionPlan; ``motion`` is the pick until it is done).
    place: Any = None
    #: The place was planned while the pick ran.
    place_during_pick: bool = False
    #: That pick was planned during the task before, from the slot's prior.
    pick_planned_ahead: bool = False
    #: The phases (``pod``, ``slot``) of every motion of the task, recoveries included,
    #: in which the robot felt a contact.
    contacts_felt: list[str] = field(default_factory=list)

    def seen_at(self, view) -> np.ndarray | None:
        """The joint angles (7,) rad the slot's own image was taken at, if from ``view``
        (a look from the same view may go straight back to them); else None."""
        capture = self.capture
        return capture.q if capture is not None and capture.view == view else None

    def metrics(self) -> dict[str, Any]:
        """The task's figures for the store and the ``task_result`` event: the timer's
        (:meth:`TaskTimer.metrics`, s) and what the task worked with (the estimate's
        quality and sigma (m), the planned motion's duration (s), its turn and tilt
        (deg), the pod cell, where the estimate and the views came from)."""
        out: dict[str, Any] = self.timer.metrics()
        if self.estimate is not None:
            out["slot_quality"] = float(self.estimate.quality)
            out["slot_position_sigma_m"] = float(self.estimate.position_sigma_m)
        if self.motion is not None:
            out["planned_motion_s"] = float(self.motion.trajectory.duration)
            out["turn_about_slot_axis_deg"] = float(np.degrees(self.motion.turn_rad))
            out["grasp_tilt_deg"] = float(np.degrees(self.motion.tilt_rad))
        if self.pod_cell is not None:
            out["pod_cell"] = self.pod_cell
        if self.seen_from is not None:
            out["seen_from_slot"] = list(self.seen_from)
        if self.capture is not None:
            out["view_planned_ahead"] = bool(self.capture.planned_ahead)
        if self.outcomes:
            out["look_planned_ahead"] = bool(self.look_planned_ahead)
        if self.motion is not None:
            out["task_planned_ahead"] = bool(self.task_planned_ahead)
            out["place_during_pick"] = bool(self.place_during_pick)
            out["pick_planned_ahead"] = bool(self.pick_planned_ahead)
        return out

    def observation(self) -> dict[str, Any] | None:
        """What was observed of the outcome (the last look counts; None: nothing was):
        its verdict, reason and evidence, the looks and recoveries, their images, notes."""
        if not self.outcomes:
            return None
        last = self.outcomes[-1]
        return {
            "verdict": last.verdict.value,
            "reason": last.reason,
            **last.evidence,
            "looks": len(self.outcomes),
            "recoveries": [o.verdict.value for o in self.outcomes[:-1]],
            "captures": list(self.look_captures),
            "notes": list(self.notes),
        }
