"""Planning the camera's next move, and the next harvest, while the arm runs a task.

A task's motion takes seconds; the camera's way from where it will end to the view
that looks at the outcome can be planned meanwhile, and for a harvest (whose slot pose
comes from the store, not from an image) the next slot's task too, from where that look
will leave the arm. :class:`PlanAhead` plans on its own thread with its own robot model
(pinocchio's data are not shared between threads) and its own cell model (the job's
``cell_ahead``); nothing moves on that thread. A move planned ahead is used only if it is
for the slot asked and starts where the arm is (:func:`cvfd.perception.look.capture_view`
checks that); a task planned ahead only if it is for the slot asked, at the pose asked,
and starts where the arm is (:meth:`PlanAhead.take_task`); otherwise each is planned
afresh.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin

from cvfd.daemon.settings import DaemonConfig
from cvfd.perception.look import ViewMove, plan_view_move
from cvfd.perception.prior import ViewConfig
from cvfd.perception.types import SlotPrior
from cvfd.planning.cell_model import CellModel
from cvfd.planning.planner import MotionPlan
from cvfd.planning.robot_model import PandaModel
from cvfd.planning.sclerp_rmrc import RmrcConfig
from cvfd.planning.timescale import TimeScalingConfig

if TYPE_CHECKING:
    from cvfd.daemon.task_planning import TaughtSkill

#: How long a look waits for the move planned ahead (s): it was done long before the
#: motion ended.
RESULT_TIMEOUT_S = 10.0
#: A task planned ahead is used only if the arm is this close to its start (rad).
TASK_START_TOLERANCE_RAD = 1e-4


@dataclass(frozen=True)
class TaskAhead:
    """A task planned ahead: for ``slot_id`` at ``T_base_slot``, the demonstration used
    and its motion plan (from ``motion.steps[0].path.q[0]``)."""

    slot_id: object
    T_base_slot: pin.SE3
    demonstration: TaughtSkill
    motion: MotionPlan


@dataclass(frozen=True)
class NextTransplant:
    """The next transplant planned ahead from its slot's prior, from the end of the
    camera's move to its view (planned ahead too, from where the look at this slot leaves
    the arm): its task with the pod of ``pod_cell`` and the demonstration
    ``demonstration_id``, the (turn, tilt) that planned and the task's pick."""

    slot_id: object
    pod_cell: int
    demonstration_id: int
    grasp: tuple[float, float]
    pick: MotionPlan


class PlanAhead:
    """One view move planned at a time, off the worker thread (``daemon.plan_ahead``
    with ``daemon.direct_moves``; otherwise :attr:`model` is None and nothing is planned)."""

    def __init__(
        self, daemon: DaemonConfig, planning: RmrcConfig, time_scaling: TimeScalingConfig, finger_width_m: float
    ):
        self.enabled = daemon.plan_ahead and daemon.direct_moves
        self._planning, self._time_scaling, self._finger_width_m = planning, time_scaling, finger_width_m
        self._back_out_m = daemon.view_retreat_m
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cvfd-plan-ahead")
        self._model: PandaModel | None = None
        self._future: Future | None = None
        self._task: Future | None = None
        self._next_view: Future | None = None
        self._next: Future | None = None
        self._next_slot: object = None

    @property
    def model(self) -> PandaModel | None:
        """The planning thread's robot model (a twin of the daemon's), None when off."""
        if self.enabled and self._model is None:
            self._model = PandaModel(finger_width_m=self._finger_width_m)
        return self._model if self.enabled else None

    def submit(
        self,
        q_from: np.ndarray,
        prior: SlotPrior,
        T_hand_cam: pin.SE3,
        view: ViewConfig,
        cell: CellModel | None,
        q_goal: np.ndarray | None = None,
        planning: RmrcConfig | None = None,
    ) -> None:
        """Start planning the camera's move from joint angles ``q_from`` (7,) rad to
        ``view`` of ``prior``'s slot, kept clear of ``cell`` (the job's ``cell_ahead``,
        built on :attr:`model`), straight there or backing out of the panel first
        (``daemon.view_retreat_m``), to ``q_goal`` (7,) rad where given (the joint angles
        the same view was taken at), with ``planning`` (default the ScLERP-RMRC options
        this was built with); a move planned before and not taken is dropped."""
        self.drop()
        if self.model is None or cell is None:
            return
        self._future = self._pool.submit(
            plan_view_move,
            self.model,
            q_from,
            prior,
            T_hand_cam,
            view,
            planning if planning is not None else self._planning,
            self._time_scaling,
            cell,
            True,
            self._back_out_m,
            q_goal,
        )

    def submit_task(
        self, slot_id, T_base_slot: pin.SE3, plan: Callable[[np.ndarray], tuple], q_start: np.ndarray | None = None
    ) -> None:
        """After the move of :meth:`submit`: plan the task on ``slot_id`` (at ``T_base_slot``)
        from where that move ends (or from joint angles ``q_start`` (7,) rad, where no
        move comes first), ``plan(q_start)`` returning ``(demonstration, motion)`` (on
        :attr:`model`; it may raise: then nothing is planned ahead)."""
        self._task = None
        move = self._future if q_start is None else None
        if self.model is None or (move is None and q_start is None):
            return

        def after_the_move() -> TaskAhead:
            start = move.result().stream.q[-1] if move is not None else q_start
            assert start is not None, "a move or q_start, checked above"
            demonstration, motion = plan(start)
            return TaskAhead(slot_id, T_base_slot, demonstration, motion)

        self._task = self._pool.submit(after_the_move)

    def submit_call(self, plan: Callable[[], Any]) -> Future | None:
        """Run ``plan()`` (planning on :attr:`model`) after what was submitted before: e.g.
        a task's place while its pick runs. None (nothing runs) when planning ahead is off."""
        if self.model is None:
            return None
        return self._pool.submit(plan)

    def submit_next(
        self, slot_id, view_move: Callable[[], ViewMove], task: Callable[[ViewMove], NextTransplant]
    ) -> None:
        """After what was submitted before: plan the next transplant's (on ``slot_id``)
        view move, ``view_move()``, then its task from the slot's prior from that move's
        end, ``task(move)`` (both on :attr:`model`; either may raise: then nothing more
        is planned ahead)."""
        self._next_view = self._next = None
        if self.model is None:
            return
        self._next_slot = slot_id
        view = self._pool.submit(view_move)
        self._next_view = view
        self._next = self._pool.submit(lambda: task(view.result()))

    def take_pick(self, slot_id, pod_cell: int, demonstration_id: int, q: np.ndarray) -> NextTransplant | None:
        """The next transplant planned ahead, if it is for ``slot_id``, the pod of
        ``pod_cell`` and ``demonstration_id`` and its pick starts at joint angles ``q`` (7,)
        rad, where the arm is; else None (plan the pick afresh)."""
        ahead = self.next_for(slot_id)
        if ahead is None or (ahead.pod_cell, ahead.demonstration_id) != (pod_cell, demonstration_id):
            return None
        return ahead if _starts_at(ahead.pick, q) else None

    def next_for(self, slot_id) -> NextTransplant | None:
        """What was planned ahead for the transplant of ``slot_id`` (waiting for it where
        it is still being planned: planning it afresh would take longer), None: nothing."""
        ahead = _outcome(self._next) if self._next_slot == slot_id else None
        return ahead if ahead is not None and ahead.slot_id == slot_id else None

    def take_task(self, slot_id, T_base_slot: pin.SE3, q: np.ndarray) -> TaskAhead | None:
        """The task planned ahead, if it is for ``slot_id`` at ``T_base_slot`` and starts at
        joint angles ``q`` (7,) rad, where the arm is; else None (plan it afresh)."""
        future, self._task = self._task, None
        ahead = _outcome(future)
        if ahead is None:
            return None
        same_pose = np.allclose(ahead.T_base_slot.homogeneous, T_base_slot.homogeneous, rtol=0.0, atol=1e-12)
        if ahead.slot_id != slot_id or not same_pose or not _starts_at(ahead.motion, q):
            return None
        return ahead

    def drop(self) -> None:
        """Forget what was planned ahead (the next look and task plan their own)."""
        self._future = None
        self._task = None
        self._next_view = self._next = None

    def take(self, slot_id) -> ViewMove | None:
        """The move planned ahead, if it is for ``slot_id`` and could be planned: the
        look's, or the next transplant's view move."""
        future, self._future = self._future, None
        move = _outcome(future)
        if move is not None and move.slot_id == slot_id:
            return move
        move = _outcome(self._next_view) if self._next_slot == slot_id else None
        return move if move is not None and move.slot_id == slot_id else None

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def _starts_at(motion: MotionPlan, q: np.ndarray) -> bool:
    """``motion`` starts within :data:`TASK_START_TOLERANCE_RAD` of joint angles ``q`` (7,) rad."""
    return bool(np.max(np.abs(motion.steps[0].path.q[0] - q)) <= TASK_START_TOLERANCE_RAD)


def _outcome(future: Future | None):
    """What ``future`` planned (waiting up to :data:`RESULT_TIMEOUT_S`), None when nothing
    was asked or it could not be planned (then it is planned afresh, as without)."""
    if future is None:
        return None
    try:
        return future.result(timeout=RESULT_TIMEOUT_S)
    except Exception:  # noqa: BLE001 - a failure ahead is no failure: planned afresh
        return None
