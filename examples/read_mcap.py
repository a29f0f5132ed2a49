"""Read a demonstration file (MCAP): its samples, the task objects and the gripper.

python examples/read_mcap.py DEMO.mcap
"""

import sys

import numpy as np

from cvfd.skill.demo_io import read_demonstration
from cvfd.skill.gripper_events import detect_gripper_events

demo = read_demonstration(sys.argv[1])
print(f"{demo.kind.value}: {demo.n_samples} samples, t = {demo.t[0]:.3f} .. {demo.t[-1]:.3f} s")
for name, T_base_obj in demo.task.objects.items():
    print(f"  object {name}: at {np.round(T_base_obj.translation, 3)} m")
if demo.q is not None:
    print(f"  joint angles (rad), first sample: {np.round(demo.q[0], 3)}")
if demo.gripper_width is not None:
    for event in detect_gripper_events(demo.gripper_width):
        print(f"  {event.action.value} at t = {demo.t[event.index]:.2f} s, width {event.width_m * 1e3:.1f} mm")
