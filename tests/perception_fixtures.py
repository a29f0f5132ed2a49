"""Helpers of the perception tests: slot priors from the spec, realistic view poses, a
simulated D415 placed anywhere, and pose errors against the simulator's truth.

A view pose is built from the PRIOR (as cvfd would: it does not know the truth): the
camera on the prior's slot axis, ``distance_m`` in front of the mouth, looking along it,
then perturbed (offset across the axis, tilt, roll). The panel's arrival error (stopping
error, scatter) then puts the true slot off the image centre, as on the real cell.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from cvfd.hal.types import RgbdFrame
from cvfd.cell.panel import SlotId
from cvfd.perception.prior import slot_prior as prior_of
from cvfd.perception.types import SlotEstimate, SlotObservation, SlotPrior
from sim_backend.camera import SimCamera, SimCameraConfig
from sim_backend.workcell import Workcell


def slot_prior(workcell: Workcell, slot_id: SlotId) -> SlotPrior:
    """The prior of ``slot_id`` from the spec alone (nominal pose, tube dimensions)."""
    return prior_of(workcell.spec, slot_id)


def view_pose(
    T_base_slot: pin.SE3,
    distance_m: float = 0.25,
    offset_m: tuple[float, float] = (0.0, 0.0),
    tilt_rad: tuple[float, float] = (0.0, 0.0),
    roll_rad: float = 0.0,
) -> pin.SE3:
    """``T_base_cam`` (OpenCV camera frame): on the axis of ``T_base_slot``,
    ``distance_m`` before its mouth, shifted by ``offset_m`` (slot x, y), then turned
    about its own centre: ``tilt_rad`` about the camera's x and y, ``roll_rad`` about
    its optical axis (z = the slot axis before the tilt)."""
    shift = pin.SE3(np.eye(3), np.array([offset_m[0], offset_m[1], -distance_m]))
    turn = pin.utils.rotate("x", tilt_rad[0]) @ pin.utils.rotate("y", tilt_rad[1]) @ pin.utils.rotate("z", roll_rad)
    return T_base_slot * shift * pin.SE3(turn, np.zeros(3))


def random_view(
    T_base_slot: pin.SE3,
    rng: np.random.Generator,
    distance_m: tuple[float, float] = (0.2, 0.3),
    offset_m: float = 0.005,
    tilt_rad: float = math.radians(3.0),
) -> pin.SE3:
    """A view pose drawn around the slot's axis: distance uniform in ``distance_m``,
    offset and tilt uniform in +-``offset_m`` and +-``tilt_rad`` per axis, any roll."""
    return view_pose(
        T_base_slot,
        float(rng.uniform(*distance_m)),
        tuple(rng.uniform(-offset_m, offset_m, 2)),
        tuple(rng.uniform(-tilt_rad, tilt_rad, 2)),
        float(rng.uniform(-math.pi, math.pi)),
    )


@dataclass
class Viewer:
    """A simulated D415 that can be put anywhere in a workcell's world (one per world:
    its ray-casting scene is built once)."""

    workcell: Workcell
    noise: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        self.T_base_cam = pin.SE3.Identity()
        self.camera = SimCamera(
            self.workcell.world,
            lambda: self.T_base_cam,
            pin.SE3.Identity(),
            SimCameraConfig(noise=self.noise),
            rng=np.random.default_rng(self.seed),
        )

    def capture(self, T_base_cam: pin.SE3) -> RgbdFrame:
        self.T_base_cam = pin.SE3(T_base_cam)
        return self.camera.capture()

    def observe(self, slot_id: SlotId, T_base_cam: pin.SE3, prior: SlotPrior | None = None) -> SlotObservation:
        """The observation of ``slot_id`` from ``T_base_cam`` (prior: the spec's)."""
        return SlotObservation(
            self.capture(T_base_cam),
            pin.SE3(T_base_cam),
            prior if prior is not None else slot_prior(self.workcell, slot_id),
        )


def pose_errors(estimate: SlotEstimate | pin.SE3, T_true: pin.SE3) -> tuple[float, float]:
    """(position error m, axis error rad) of an estimate against the true slot pose."""
    T = estimate.T_base_slot if isinstance(estimate, SlotEstimate) else estimate
    position = float(np.linalg.norm(T.translation - T_true.translation))
    za, zb = T.rotation[:, 2], T_true.rotation[:, 2]
    axis = float(math.atan2(np.linalg.norm(np.cross(za, zb)), float(za @ zb)))
    return position, axis


def assert_segmenter_contract(segmenter, frame, uv, radius_px) -> None:
    """What every Segmenter must do (the protocol's tests, shared by all segmenters): a
    bool mask of the image's shape containing the prompt, plausible in size, a score in
    [0, 1]; a PerceptionError for prompts outside the image and for a frame without depth."""
    import pytest

    from cvfd.errors import PerceptionError
    from cvfd.perception.types import SegmentationResult

    result = segmenter.segment(frame, uv, radius_px)
    assert isinstance(result, SegmentationResult)
    assert result.mask.dtype == bool and result.mask.shape == frame.depth_m.shape
    u, v = np.rint(uv).astype(int)
    assert result.mask[v, u] and 0.0 <= result.score <= 1.0
    assert 0.5 < result.mask.sum() / (math.pi * radius_px**2) < 1.5
    for outside in ([-5.0, 100.0], [100.0, 480.0], [np.nan, 3.0]):
        with pytest.raises(PerceptionError):
            segmenter.segment(frame, np.array(outside), radius_px)
    blind = RgbdFrame(frame.t_s, frame.color, np.zeros_like(frame.depth_m), frame.intrinsics)
    with pytest.raises(PerceptionError):
        segmenter.segment(blind, uv, radius_px)
