"""Recovery motions: a pod left on a slot's rim, taken again and pushed into its seat.

After a transplant the wrist camera may see the pod standing in the slot's mouth
instead of seated (:class:`~cvfd.perception.slot_contents.SlotContents.ON_RIM`): let
go beside the bore, it came to rest on the collar's face. The pod has not moved
sideways since the fingers let it go, only out along the axis; the look measured how
far (its top's depth) and where it stands beside the axis. The recovery, every motion
a screw (ScLERP-RMRC, the same machinery as the task), all in the slot frame the task
used (z along the axis into the tube):

1. to a pre-grasp pose ``approach_m`` out along the axis from the grasp pose (free);
2. the grasp pose: the release pose moved out along the axis by as much as the pod
   came out (its top seen now, against where it was when let go); grasp the pod;
3. out along the axis by ``lift_m`` (the pod's foot off the collar's face);
4. sideways by minus the pod's observed offset from the axis: onto the bore. The
   offset is measured in the same image as the bore, from the same view pose as the
   slot estimate, so a hand-eye error that moved the estimate moves both alike and
   this move undoes it;
5. in along the axis to where the pod was let go the first time (from there a pod in
   the bore slides into its seat); release;
6. back out along the axis by ``retreat_m``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import pinocchio as pin

from cvfd.errors import ConfigError, PlanningError
from cvfd.planning.execute import ExecutionReport
from cvfd.planning.cell_model import CellModel
from cvfd.planning.planner import MotionPlan, plan_motion
from cvfd.planning.robot_model import PandaModel
from cvfd.planning.sclerp_rmrc import RmrcConfig
from cvfd.planning.timescale import TimeScalingConfig
from cvfd.skill.demonstration import TaskKind
from cvfd.skill.gripper_events import GripperAction
from cvfd.skill.skill import PlanWaypoint, TaskPlan


@dataclass(frozen=True)
class PushConfig:
    """Distances of the recovery (m): the pre-grasp stand-off, the lift off the collar's
    face, the retreat; ``max_offset_m``: a pod further beside the axis than this is not
    pushed (it is not on this slot's rim)."""

    approach_m: float = 0.05
    lift_m: float = 0.005
    retreat_m: float = 0.08
    max_offset_m: float = 0.02

    def __post_init__(self) -> None:
        for name in ("approach_m", "lift_m", "retreat_m", "max_offset_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and 0.0 < v <= 0.2):
                raise ConfigError(f"recovery.{name}: expected (0, 0.2] m, got {v!r}")


def _along_slot(T_base_slot: pin.SE3, dx: float, dy: float, dz: float) -> pin.SE3:
    """The translation by ``(dx, dy, dz)`` in the slot's axes (m), as a base-frame motion."""
    return pin.SE3(np.eye(3), T_base_slot.rotation @ np.array([dx, dy, dz]))


def plan_push_in(
    model: PandaModel,
    q_start: np.ndarray,
    T_base_slot: pin.SE3,
    T_base_tcp_release: pin.SE3,
    pod_top_depth_m: float,
    released_depth_m: float,
    pod_offset_m: tuple[float, float],
    pod_width_m: float,
    open_width_m: float,
    rmrc: RmrcConfig = RmrcConfig(),
    time_scaling: TimeScalingConfig = TimeScalingConfig(),
    config: PushConfig = PushConfig(),
    cell: CellModel | None = None,
    panel: CellModel | None = None,
) -> MotionPlan:
    """The recovery motion for a pod on the rim (see the module docstring).

    ``q_start`` (7,) rad: where the arm is; ``T_base_slot``: the slot estimate the task
    used; ``T_base_tcp_release``: where the TCP let the pod go; ``pod_top_depth_m``: the
    pod's top now, along the axis (m, negative in front of the mouth);
    ``released_depth_m``: its top when it was let go; ``pod_offset_m``: the pod's observed centre
    beside the axis (x, y in the slot frame, m); ``pod_width_m``: the width the fingers
    held it at; ``open_width_m``: how wide they open to let go; ``cell``, ``panel``: as
    for :func:`~cvfd.planning.planner.plan_motion` (every motion of the recovery is at
    the slot: all of it is checked against ``panel``). Raises :class:`PlanningError`
    (nothing partial)."""
    dx, dy = (float(v) for v in pod_offset_m)
    if np.hypot(dx, dy) > config.max_offset_m:
        raise PlanningError(
            f"the pod stands {np.hypot(dx, dy) * 1e3:.1f} mm beside the slot axis, more than "
            f"{config.max_offset_m * 1e3:.0f} mm: it is not on this slot's rim"
        )
    came_out = float(pod_top_depth_m) - float(released_depth_m)  # < 0: out of the mouth
    T_grasp = _along_slot(T_base_slot, 0.0, 0.0, came_out) * T_base_tcp_release
    T_approach = _along_slot(T_base_slot, 0.0, 0.0, -config.approach_m) * T_grasp
    T_lifted = _along_slot(T_base_slot, 0.0, 0.0, -config.lift_m) * T_grasp
    T_aligned = _along_slot(T_base_slot, -dx, -dy, 0.0) * T_lifted
    T_seated = _along_slot(T_base_slot, 0.0, 0.0, config.lift_m - came_out) * T_aligned
    T_retreat = _along_slot(T_base_slot, 0.0, 0.0, -config.retreat_m) * T_seated
    poses = [
        (T_approach, True, None, None),
        (T_grasp, False, GripperAction.GRASP, pod_width_m),
        (T_lifted, False, None, None),
        (T_aligned, False, None, None),
        (T_seated, False, GripperAction.RELEASE, open_width_m),
        (T_retreat, False, None, None),
    ]
    plan = TaskPlan(
        TaskKind.TRANSPLANT,
        tuple(PlanWaypoint(T, "slot", -1, enters, action, width) for T, enters, action, width in poses),
    )
    return plan_motion(model, q_start, plan, rmrc, time_scaling, cell=cell, panel=panel)


def plan_recovery(
    model: PandaModel,
    q_start: np.ndarray,
    task_motion: MotionPlan,
    report: ExecutionReport,
    T_base_slot: pin.SE3,
    T_base_pod_at_grasp: pin.SE3,
    pod_top_depth_m: float,
    pod_offset_m: tuple[float, float],
    rmrc: RmrcConfig = RmrcConfig(),
    time_scaling: TimeScalingConfig = TimeScalingConfig(),
    config: PushConfig = PushConfig(),
    cell: CellModel | None = None,
    panel_at: Callable[[pin.SE3], CellModel | None] | None = None,
) -> MotionPlan:
    """:func:`plan_push_in` for a transplant whose pod was seen on the rim.

    ``task_motion``: the transplant's plan (its grasp at the tray and its release);
    ``report``: the execution whose outcome was seen (the grasp's width, the release's
    opening); ``T_base_pod_at_grasp``: the pod's commissioned pose in the tray (where the
    task grasped it: with the task's grasp pose it gives where the pod sat in the hand,
    so where its top was when it was let go); ``pod_top_depth_m``, ``pod_offset_m``: the
    look's. ``panel_at(T_base_slot)``: the panel model where a slot pose puts it; the
    recovery is checked against the panel at the slot the look found (the estimate moved
    by minus the pod's offset). Raises :class:`PlanningError`."""
    grasp = next((st for st in task_motion.steps if st.action is GripperAction.GRASP), None)
    release = next((st for st in reversed(task_motion.steps) if st.action is GripperAction.RELEASE), None)
    if grasp is None or release is None or not report.grasps or not report.releases:
        raise PlanningError("the task's motion has no grasp and release to recover from")
    T_tcp_pod = grasp.path.T_base_end.actInv(T_base_pod_at_grasp)
    released_depth = T_base_slot.actInv((release.path.T_base_end * T_tcp_pod).translation)[2]
    dx, dy = (float(v) for v in pod_offset_m)
    T_slot_seen = _along_slot(T_base_slot, -dx, -dy, 0.0) * T_base_slot
    panel = panel_at(T_slot_seen) if panel_at is not None else None
    return plan_push_in(
        model,
        q_start,
        T_base_slot,
        release.path.T_base_end,
        pod_top_depth_m,
        released_depth,
        (dx, dy),
        report.grasps[-1].width_m,
        report.releases[-1].target_m,
        rmrc,
        time_scaling,
        config,
        cell=cell,
        panel=panel,
    )
