"""Plan the joint trajectory of a demonstrated task on a new slot and check it at 1 kHz.

    python examples/plan_and_check.py DEMO.mcap

ScLERP along each constant screw with the Jacobian pseudo-inverse, ruckig/TOPP-RA
time-scaling, then every 1 ms command checked against the Panda's limits.
"""

import sys

import numpy as np
import pinocchio as pin

from cvfd.planning.planner import plan_motion
from cvfd.planning.robot_model import Q_READY, PandaModel
from cvfd.planning.timescale import TimeScalingConfig
from cvfd.skill.demo_io import read_demonstration
from cvfd.skill.demonstration import TaskInstance
from cvfd.skill.skill import learn_skill, transfer

demo = read_demonstration(sys.argv[1])
skill = learn_skill(demo)
T_base_slot = demo.task.objects["slot"]
new_slot = pin.SE3(T_base_slot.rotation, T_base_slot.translation + np.array([0.0, -0.10, 0.0]))
task = TaskInstance({**demo.task.objects, "slot": new_slot})

model = PandaModel()
motion = plan_motion(model, Q_READY, transfer(skill, task), time_scaling=TimeScalingConfig(speed_factor=0.5))

report = motion.report  # the 1 kHz check of the command stream (plan_motion raises if it fails)
print(f"{len(motion.steps)} motions, {motion.trajectory.duration:.2f} s, planned in {motion.planning_time_s:.2f} s")
print(
    f"checked {report.n_samples} commands at {report.rate_hz:.0f} Hz: velocity {report.max_velocity_ratio:.2f}, "
    f"acceleration {report.max_acceleration_ratio:.2f}, jerk {report.max_jerk_ratio:.2f} of the limits"
)
q_end = motion.trajectory.sample(motion.trajectory.duration)[0]
print("the TCP ends at", np.round(model.fk(q_end).translation, 4), "m")
