"""Planning: a transferred skill becomes a checked joint trajectory.

ScLERP with the Jacobian pseudo-inverse follows each constant screw (:mod:`~cvfd.planning.sclerp_rmrc`),
free moves join the phases, the cell's collision model checks every path
(:mod:`~cvfd.planning.cell_model`), the time scaling plans ``s(t)`` along each path
(:mod:`~cvfd.planning.timescale`, one :class:`TimeLaw` per segment) and the result is
verified at 1 kHz (:mod:`~cvfd.planning.check`). Base frame, SI units throughout.
"""

from cvfd.planning.check import TrajectoryReport, check_trajectory
from cvfd.planning.limits import PANDA_LIMITS, JointLimits
from cvfd.planning.planner import MotionPlan, plan_motion, plan_task
from cvfd.planning.robot_model import Q_READY, PandaModel
from cvfd.planning.sclerp_rmrc import RmrcConfig
from cvfd.planning.time_law import TimeLaw
from cvfd.planning.timescale import TimeScalingConfig, time_scale
from cvfd.planning.trajectory import Trajectory

__all__ = [
    "JointLimits",
    "MotionPlan",
    "PANDA_LIMITS",
    "PandaModel",
    "Q_READY",
    "RmrcConfig",
    "TimeLaw",
    "TimeScalingConfig",
    "Trajectory",
    "TrajectoryReport",
    "check_trajectory",
    "plan_motion",
    "plan_task",
    "time_scale",
]
