"""Calibration of the cell: the wrist camera's hand-eye transform from views of a ChArUco board.

A pipeline-side package: it sees the cell only through the HAL (joint states,
images) and never imports the simulator. Entry point: ``cvfd calibrate hand-eye``
(:mod:`cvfd.cli.calibrate`).
"""

from cvfd.calibration.drift import MountCheckConfig, check_mount
from cvfd.calibration.hand_eye import HandEyeConfig, HandEyeResult, solve_hand_eye

__all__ = ["HandEyeConfig", "HandEyeResult", "MountCheckConfig", "check_mount", "solve_hand_eye"]
