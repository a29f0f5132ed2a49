"""Segment one demonstration into constant screws and place its key poses on a new slot.

    python examples/segment_and_transfer.py [DEMO.mcap]

Without a file, the simulated farmer shows a transplant first (written to
``demo_transplant.mcap``). Frames: the robot base; units: m, rad, s.
"""

import sys

import numpy as np
import pinocchio as pin

from cvfd.skill.demo_io import read_demonstration, write_demonstration
from cvfd.skill.demonstration import TaskInstance
from cvfd.skill.skill import learn_skill, transfer

if len(sys.argv) > 1:
    demo = read_demonstration(sys.argv[1])
else:  # a stand-in for the farmer's guided demonstration
    from sim_backend.farmer import Farmer

    farmer = Farmer(seed=0)
    demo = farmer.transplant(farmer.layout.pod_pose(), farmer.layout.slot_pose(0.0, 0.35))
    print("wrote", write_demonstration(demo, "demo_transplant.mcap"))

# Constant-screw segmentation and the key poses tied to the objects' regions of interest.
skill = learn_skill(demo)
print(f"{demo.n_samples} samples over {demo.duration:.1f} s -> {skill.segmentation.n_segments} screw segments")
for phase in skill.phases:
    print(f"  {phase.object_name}: {len(phase.key_poses)} key poses within {phase.radius_m:.3f} m")

# The same task on another slot: 10 cm to the left, 8 cm lower, the pod where it was.
T_base_slot = demo.task.objects["slot"]
T_base_new_slot = pin.SE3(T_base_slot.rotation, T_base_slot.translation + np.array([0.0, 0.10, -0.08]))
plan = transfer(skill, TaskInstance({"pod": demo.task.objects["pod"], "slot": T_base_new_slot}))
for wp in plan.waypoints:
    action = f", then {wp.action.value}" if wp.action is not None else ""
    print(f"  key pose at {wp.object_name}: TCP at {np.round(wp.T_base_tcp.translation, 3)} m{action}")
