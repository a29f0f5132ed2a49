"""Hardware abstraction: what cvfd needs of a robot, a gripper and a camera.

The pipeline talks to these protocols only; backends implement them: the simulated
workstation (``sim_backend``) and the real Franka Panda, Franka Hand and RealSense D415
(here). :func:`cvfd.wiring.build_devices` builds the backends a configuration names.
"""

from cvfd.hal.protocols import Camera, Gripper, Robot
from cvfd.hal.types import (
    CameraIntrinsics,
    ExecutionResult,
    FaultKind,
    GraspResult,
    GuidingRecording,
    JointState,
    JointTrajectory,
    RgbdFrame,
    RobotMode,
)

__all__ = [
    "Camera",
    "CameraIntrinsics",
    "ExecutionResult",
    "FaultKind",
    "GraspResult",
    "Gripper",
    "GuidingRecording",
    "JointState",
    "JointTrajectory",
    "RgbdFrame",
    "Robot",
    "RobotMode",
]
