"""Look at a slot: move the wrist camera to a view pose, take an image, estimate.

The view poses are tried in the order of :func:`cvfd.perception.prior.view_candidates`
until one can be reached and gives an estimate that passes every check; what each
failed try said is kept, and if none succeeds the last refusal is raised (typed), so
the caller can skip the slot with a reason. The camera's pose at the capture comes from
the joint state (forward kinematics) and the hand-eye calibration.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cvfd.errors import CameraError, PerceptionError, PlanningError
from cvfd.hal.protocols import Camera, Robot
from cvfd.hal.types import JointTrajectory, RgbdFrame
from cvfd.perception.prior import ViewConfig, view_candidates, view_pose_tcp
from cvfd.perception.slot_fit import estimate_slot_pose
from cvfd.perception.types import Segmenter, SlotEstimate, SlotObservation, SlotPrior
from cvfd.planning.robot_model import PandaModel
from cvfd.planning.sclerp_rmrc import RmrcConfig, ScrewFollower
from cvfd.planning.timescale import TimeScalingConfig, time_scale

HAND_FRAME = "panda_hand"


@dataclass
class Look:
    """The outcome of looking: the estimate (None if every view failed), the last frame
    and camera pose (for the pictures), and why the views that failed did."""

    estimate: SlotEstimate | None
    frame: RgbdFrame | None = None
    T_base_cam: object = None
    view: ViewConfig | None = None
    refusals: list[str] = field(default_factory=list)


def look_at_slot(robot: Robot, camera: Camera, model: PandaModel, prior: SlotPrior, segmenter: Segmenter,
                 view: ViewConfig = ViewConfig(), planning: RmrcConfig = RmrcConfig(),
                 time_scaling: TimeScalingConfig = TimeScalingConfig()) -> Look:
    """Move to the first view of ``prior``'s slot that works, capture and estimate."""
    follower = ScrewFollower(model, planning)
    look = Look(None)
    for candidate in view_candidates(view):
        q = robot.state().q
        T_hand_tcp = model.fk_frame(q, HAND_FRAME).inverse() * model.fk(q)
        T_goal = view_pose_tcp(prior, camera.T_hand_cam, T_hand_tcp, candidate)
        label = f"view {candidate.distance_m:.2f} m, tilt {np.degrees(candidate.tilt_rad):.0f} deg"
        try:
            path = follower.follow(q, model.fk(q), T_goal, label=f"to {label}")
            result = robot.execute(JointTrajectory.from_trajectory(time_scale([path], model.limits, time_scaling)))
            if not result.completed:
                raise result.fault
            frame = camera.capture()
        except (PlanningError, CameraError) as e:
            look.refusals.append(f"{label}: {e}")
            continue
        q = robot.state().q
        T_base_cam = model.fk_frame(q, HAND_FRAME) * camera.T_hand_cam
        look.frame, look.T_base_cam, look.view = frame, T_base_cam, candidate
        try:
            look.estimate = estimate_slot_pose(SlotObservation(frame, T_base_cam, prior), segmenter)
            return look
        except PerceptionError as e:
            look.refusals.append(f"{label}: {e}")
    return look
