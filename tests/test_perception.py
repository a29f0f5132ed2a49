"""Perception: the classical segmenter and the slot-pose fit, on images the simulated
D415 renders of simulated panels (the truth comes from the simulator's workcell).

Views are built from the PRIOR (the spec's nominal slot pose), as cvfd builds them: the
panel's arrival error (conveyor stop, manufacturing scatter) then puts the true slot
off the image centre and off the view axis.
"""

from __future__ import annotations

import dataclasses
import math
import time

import cv2
import numpy as np
import pinocchio as pin
import pytest

from cvfd.errors import ConfigError, PerceptionError
from cvfd.hal.types import RgbdFrame
from cvfd.perception.classical import ClassicalConfig, ClassicalSegmenter
from cvfd.perception.slot_fit import DIAGNOSTICS, SlotEstimateRejected, SlotFitConfig, estimate_slot_pose
from cvfd.perception.types import SegmentationResult, Segmenter, SlotObservation, SlotPrior
from perception_fixtures import Viewer, assert_segmenter_contract, pose_errors, random_view, slot_prior, view_pose
from sim_backend.panel_world import collar_name
from sim_backend.workcell import Workcell

#: Every segmenter must pass the protocol tests; the SAM segmenter joins this list.
SEGMENTERS = {"classical": ClassicalSegmenter}

#: One slot of each tube of the default panel: 35 mm / 45 deg, 30 / 45, 30 / 60, 35 / 60.
ONE_PER_TUBE = [(0, 1), (1, 3), (2, 2), (3, 4)]

#: Issue 4's targets (with noise) and the noise-free bound.
TARGET_POSITION_M, TARGET_AXIS_RAD = 0.002, math.radians(2.0)
EXACT_POSITION_M, EXACT_AXIS_RAD = 0.0005, math.radians(0.5)
#: Beyond these an estimate must never be returned.
SILENT_POSITION_M, SILENT_AXIS_RAD = 0.005, math.radians(5.0)

#: A view a little off the prior's axis: offset (m), tilt (rad), roll (rad).
OFF_AXIS_VIEW = dict(
    distance_m=0.25, offset_m=(0.003, -0.002), tilt_rad=(math.radians(2.0), math.radians(-1.5)), roll_rad=0.7
)


@pytest.fixture(scope="module")
def cell() -> Workcell:
    return Workcell.build(seed=7)


@pytest.fixture(scope="module")
def exact_viewer(cell) -> Viewer:
    return Viewer(cell, noise=False)


@pytest.fixture(scope="module")
def noisy_viewer(cell) -> Viewer:
    return Viewer(cell, noise=True, seed=11)


def _view(cell: Workcell, slot_id, **kw) -> pin.SE3:
    return view_pose(slot_prior(cell, slot_id).T_base_slot, **{**OFF_AXIS_VIEW, **kw})


class FixedMask:
    """A segmenter that returns a given mask whatever the prompt (a wrong object's)."""

    def __init__(self, mask: np.ndarray, score: float = 0.9) -> None:
        self.mask, self.score = mask, score

    def segment(self, frame: RgbdFrame, prompt_uv: np.ndarray, expected_radius_px: float) -> SegmentationResult:
        return SegmentationResult(mask=self.mask.copy(), score=self.score)


class ShiftedPrompt:
    """Wraps a segmenter, moving the prompt by ``shift_radii`` expected radii along u."""

    def __init__(self, inner: Segmenter, shift_radii: float) -> None:
        self.inner, self.shift_radii = inner, shift_radii

    def segment(self, frame, prompt_uv, expected_radius_px):
        shifted = np.asarray(prompt_uv, float) + [self.shift_radii * expected_radius_px, 0.0]
        return self.inner.segment(frame, shifted, expected_radius_px)


def _shifted(prior: SlotPrior, offset_m) -> SlotPrior:
    """``prior`` moved by ``offset_m`` (3,) in its own slot frame (m)."""
    return dataclasses.replace(prior, T_base_slot=prior.T_base_slot * pin.SE3(np.eye(3), np.asarray(offset_m, float)))


def _true_centre_uv(viewer: Viewer, T_base_cam: pin.SE3, slot_id) -> np.ndarray:
    centre = (T_base_cam.inverse() * viewer.workcell.slot_pose(slot_id)).translation
    return viewer.camera.intrinsics.project(centre[None])[0]


# ------------------------------------------------------------------------------ accuracy


@pytest.mark.parametrize("slot_id", ONE_PER_TUBE)
def test_noise_free_estimate_is_within_half_a_millimetre_and_half_a_degree(cell, exact_viewer, slot_id):
    obs = exact_viewer.observe(slot_id, _view(cell, slot_id))
    est = estimate_slot_pose(obs, ClassicalSegmenter())
    position, axis = pose_errors(est, cell.slot_pose(slot_id))
    assert position < EXACT_POSITION_M and axis < EXACT_AXIS_RAD, (position, math.degrees(axis))
    # The prior really was off (the test means something): the stopping error moved it.
    prior_error, _ = pose_errors(obs.prior.T_base_slot, cell.slot_pose(slot_id))
    assert prior_error > 0.002


def test_noisy_estimates_meet_the_targets_on_a_seeded_set():
    """D415 noise, 16 views (4 panels x one slot per tube, random distance 0.2-0.3 m,
    offset, tilt and roll): every estimate within 2 mm / 2 deg or refused."""
    segmenter = ClassicalSegmenter()
    errors, refused, seconds = [], [], []
    for seed in range(4):
        cell = Workcell.build(seed=seed)
        viewer = Viewer(cell, noise=True, seed=seed)
        rng = np.random.default_rng(1000 + seed)
        for slot_id in [(0, seed % 5), (1, (seed + 1) % 5), (2, (seed + 2) % 5), (3, (seed + 3) % 5)]:
            prior = slot_prior(cell, slot_id)
            obs = viewer.observe(slot_id, random_view(prior.T_base_slot, rng), prior)
            start = time.perf_counter()
            try:
                est = estimate_slot_pose(obs, segmenter)
            except PerceptionError as e:
                refused.append((seed, slot_id, str(e)))
                continue
            finally:
                seconds.append(time.perf_counter() - start)
            errors.append(pose_errors(est, cell.slot_pose(slot_id)))
    position, axis = np.array(errors).T
    print(
        f"\nslot pose, D415 noise, {len(errors)} estimates, {len(refused)} refused: position mm median "
        f"{np.median(position) * 1e3:.3f} p95 {np.percentile(position, 95) * 1e3:.3f} max {position.max() * 1e3:.3f}; "
        f"axis deg median {math.degrees(np.median(axis)):.3f} p95 {math.degrees(np.percentile(axis, 95)):.3f} "
        f"max {math.degrees(axis.max()):.3f}; time per slot ms median {np.median(seconds) * 1e3:.1f} "
        f"max {max(seconds) * 1e3:.1f} (rendering excluded; informational)"
    )
    assert len(refused) <= 1, refused  # refusing is allowed, not refusing everything
    assert position.max() < TARGET_POSITION_M and axis.max() < TARGET_AXIS_RAD


def test_estimate_is_a_proper_slot_frame_with_its_uncertainty_and_diagnostics(cell, noisy_viewer):
    slot_id = (1, 2)
    obs = noisy_viewer.observe(slot_id, _view(cell, slot_id))
    est = estimate_slot_pose(obs, ClassicalSegmenter())
    R = est.T_base_slot.rotation
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)
    # x is the prior's x, projected onto the face (the slot is round: x is a convention)
    x_prior = obs.prior.T_base_slot.rotation[:, 0]
    assert np.degrees(np.arccos(np.clip(R[:, 0] @ x_prior, -1, 1))) < 8.0
    assert abs(R[:, 0] @ R[:, 2]) < 1e-9
    assert 0.0 < est.position_sigma_m < 0.002 and 0.0 < est.axis_sigma_rad < math.radians(2.0)
    assert 0.0 < est.quality <= 1.0
    assert est.mask.shape == obs.frame.depth_m.shape and est.mask.dtype == bool
    assert est.rim_uv.ndim == 2 and est.rim_uv.shape[1] == 2 and len(est.rim_uv) > 50
    assert est.prompt_uv.shape == (2,)
    assert set(DIAGNOSTICS) == set(est.diagnostics)
    d = est.diagnostics
    assert 0.5 < d["mask_area_ratio"] < 1.5 and d["rim_coverage"] > 0.9
    assert abs(d["radius_error_m"]) < 0.0005 and d["plane_rms_m"] < 0.001


def test_prior_axis_weight_pulls_the_axis_to_the_spec_where_the_data_is_weak(cell, noisy_viewer):
    """With a (deliberately) overwhelming prior the axis is the prior's; with the
    default one the data decide (the prior is off by the arrival error)."""
    slot_id = (2, 1)
    obs = noisy_viewer.observe(slot_id, _view(cell, slot_id))
    z_prior = obs.prior.T_base_slot.rotation[:, 2]
    stiff = SlotFitConfig(axis_prior_azimuth_sigma_rad=1e-7, axis_prior_elevation_sigma_rad=1e-7)
    est = estimate_slot_pose(obs, ClassicalSegmenter(), stiff)
    assert np.degrees(np.arccos(min(1.0, est.T_base_slot.rotation[:, 2] @ z_prior))) < 0.01
    assert est.diagnostics["axis_prior_weight"] > 0.99
    est = estimate_slot_pose(obs, ClassicalSegmenter())
    assert est.diagnostics["axis_prior_weight"] < 0.2
    assert pose_errors(est, cell.slot_pose(slot_id))[1] < TARGET_AXIS_RAD


def test_a_far_off_prompt_on_the_collar_face_still_finds_this_slot(cell, noisy_viewer):
    """The conveyor may stop the slot a radius off the prompt: the prompt then lies on
    the collar's face; the nearest opening is this slot's."""
    slot_id = (0, 3)
    obs = noisy_viewer.observe(slot_id, _view(cell, slot_id))
    est = estimate_slot_pose(obs, ShiftedPrompt(ClassicalSegmenter(), 1.1))
    position, axis = pose_errors(est, cell.slot_pose(slot_id))
    assert position < TARGET_POSITION_M and axis < TARGET_AXIS_RAD


# ------------------------------------------------------------------------------ bad inputs


def test_all_zero_depth_is_a_perception_error(cell, noisy_viewer):
    obs = noisy_viewer.observe((1, 1), _view(cell, (1, 1)))
    frame = obs.frame
    blind = SlotObservation(
        RgbdFrame(frame.t_s, frame.color, np.zeros_like(frame.depth_m), frame.intrinsics), obs.T_base_cam, obs.prior
    )
    with pytest.raises(PerceptionError, match="no depth"):
        estimate_slot_pose(blind, ClassicalSegmenter())


def test_a_prior_outside_the_image_or_behind_the_camera_is_refused(cell, noisy_viewer):
    obs = noisy_viewer.observe((0, 0), _view(cell, (0, 0)))
    # the camera looks at slot (0, 0); a prior 30 cm to its side is out of the view
    prior = obs.prior
    far = SlotObservation(obs.frame, obs.T_base_cam, _shifted(prior, [0.3, 0.0, 0.0]))
    with pytest.raises(SlotEstimateRejected, match="outside the 640x480 image") as info:
        estimate_slot_pose(far, ClassicalSegmenter())
    assert info.value.check == "prompt"
    turned = obs.T_base_cam * pin.SE3(pin.utils.rotate("y", math.pi), np.zeros(3))  # looking away
    behind = SlotObservation(obs.frame, turned, obs.prior)
    with pytest.raises(SlotEstimateRejected, match="behind") as info:
        estimate_slot_pose(behind, ClassicalSegmenter())
    assert info.value.check == "prompt"


def test_the_neighbouring_slots_mask_is_refused_by_the_distance_to_the_prior(cell, noisy_viewer):
    slot_id, neighbour = (2, 2), (2, 3)
    T_cam = _view(cell, slot_id)
    obs = noisy_viewer.observe(slot_id, T_cam)
    uv = _true_centre_uv(noisy_viewer, T_cam, neighbour)
    assert 0 <= uv[0] < 640 and 0 <= uv[1] < 480, "the neighbour must be in view for this test"
    radius_px = 605.0 * 0.015 / (T_cam.inverse() * cell.slot_pose(neighbour)).translation[2]
    wrong = ClassicalSegmenter().segment(obs.frame, uv, radius_px).mask  # a good mask, of the wrong slot
    with pytest.raises(SlotEstimateRejected):
        estimate_slot_pose(obs, FixedMask(wrong))
    # Even with the mask-area check out of the way (the neighbour above is nearer, so
    # larger), the distance to the prior refuses it.
    with pytest.raises(SlotEstimateRejected, match="neighbouring slot") as info:
        estimate_slot_pose(obs, FixedMask(wrong), SlotFitConfig(max_mask_area_ratio=3.0))
    assert info.value.check == "prior_distance"
    assert info.value.diagnostics["distance_to_prior_m"] > 0.05


@pytest.mark.parametrize("wrong", ["collar silhouette", "face annulus", "blob on the tube", "empty", "not bool"])
def test_a_mask_of_the_wrong_object_is_refused(cell, noisy_viewer, wrong):
    slot_id = (1, 1)
    T_cam = _view(cell, slot_id)
    obs = noisy_viewer.observe(slot_id, T_cam)
    _, names = noisy_viewer.camera.render_truth(T_cam)
    collar = names == collar_name(slot_id)
    good = ClassicalSegmenter().segment(obs.frame, _true_centre_uv(noisy_viewer, T_cam, slot_id), 36.0).mask
    if wrong == "collar silhouette":  # the whole collar, bore included: 36 mm across, not 30
        mask = collar | good
    elif wrong == "face annulus":  # the collar's face itself
        mask = collar & ~good
    elif wrong == "blob on the tube":  # a bore-sized disk on the tube beside the collar
        clearance = cv2.distanceTransform((names == "tube1").astype(np.uint8), cv2.DIST_L2, 5)
        v, u = np.unravel_index(np.argmax(clearance), clearance.shape)
        radius = min(float(clearance[v, u]) - 1.0, 36.0)
        assert radius > 25.0, "the tube must show a bore-sized patch"
        vv, uu = np.mgrid[:480, :640]
        mask = (uu - u) ** 2 + (vv - v) ** 2 <= radius**2
    elif wrong == "empty":
        mask = np.zeros((480, 640), dtype=bool)
    else:
        mask = good.astype(np.uint8)
    with pytest.raises(SlotEstimateRejected) as info:
        estimate_slot_pose(obs, FixedMask(mask))
    print(f"\n{wrong}: refused by {info.value.check}: {info.value}")


def test_a_prior_between_two_slots_never_yields_a_far_pose(cell, noisy_viewer):
    """A prior half-way to the neighbouring slot (a wrong panel position): either a
    refusal, or the pose of a slot within the targets of its truth, never one far off."""
    slot_id = (1, 2)
    prior = slot_prior(cell, slot_id)
    wrong_prior = _shifted(prior, [0.0, -0.04, 0.0])  # 4 cm towards slot (1, 3)
    T_cam = view_pose(wrong_prior.T_base_slot, 0.25)
    obs = noisy_viewer.observe(slot_id, T_cam, wrong_prior)
    try:
        est = estimate_slot_pose(obs, ClassicalSegmenter())
    except PerceptionError as e:
        print(f"\nrefused: {e}")
        return
    nearest = min(pose_errors(est, cell.slot_pose(s))[0] for s in cell.slot_ids())
    assert nearest < TARGET_POSITION_M


def test_a_prior_naming_the_neighbour_gives_the_neighbours_pose_not_this_one(cell, noisy_viewer):
    slot_id, neighbour = (0, 2), (0, 3)
    T_cam = _view(cell, slot_id)
    obs = noisy_viewer.observe(slot_id, T_cam, slot_prior(cell, neighbour))
    try:
        est = estimate_slot_pose(obs, ClassicalSegmenter())
    except PerceptionError:
        return  # the neighbour seen at the edge of the view: refusing is fine
    position, axis = pose_errors(est, cell.slot_pose(neighbour))
    assert position < TARGET_POSITION_M and axis < TARGET_AXIS_RAD


def test_no_silent_wrong_pose_over_shifted_priors(cell, noisy_viewer):
    """Priors shifted by up to 6 cm across the slot axis, in eight directions: every
    estimate returned lies within the targets of SOME slot's truth and within 5 mm
    of the slot the prior names, or it is refused."""
    segmenter = ClassicalSegmenter()
    slot_id = (2, 2)
    prior = slot_prior(cell, slot_id)
    T_true = cell.slot_pose(slot_id)
    returned = 0
    for k, angle in enumerate(np.linspace(0.0, 2 * math.pi, 8, endpoint=False)):
        for reach in (0.015, 0.03, 0.06):
            shifted = _shifted(prior, reach * np.array([math.cos(angle), math.sin(angle), 0.0]))
            obs = noisy_viewer.observe(slot_id, view_pose(shifted.T_base_slot, 0.25), shifted)
            try:
                est = estimate_slot_pose(obs, segmenter)
            except PerceptionError:
                continue
            returned += 1
            position, axis = pose_errors(est, T_true)
            assert position < SILENT_POSITION_M and axis < SILENT_AXIS_RAD, (k, reach, position, axis)
    assert returned >= 8  # the 15 mm shifts (the conveyor's worst) are found


# ------------------------------------------------------------------------------ the protocol


@pytest.mark.parametrize("name", sorted(SEGMENTERS))
def test_segmenter_protocol(cell, noisy_viewer, name):
    """Any segmenter: a bool mask of the image's shape containing the prompt (the true
    centre here), a score in [0, 1]; PerceptionError for a prompt outside the image
    and for a frame without depth."""
    segmenter: Segmenter = SEGMENTERS[name]()
    assert callable(segmenter.segment)
    slot_id = (3, 2)
    T_cam = _view(cell, slot_id)
    frame = noisy_viewer.capture(T_cam)
    uv = _true_centre_uv(noisy_viewer, T_cam, slot_id)
    radius_px = 605.0 * 0.0175 / (T_cam.inverse() * cell.slot_pose(slot_id)).translation[2]
    assert_segmenter_contract(segmenter, frame, uv, radius_px)


def test_classical_segmenter_refuses_a_prompt_on_a_plain_surface(cell, noisy_viewer):
    """The tube's surface far from any collar: nothing deeper to find."""
    frame = noisy_viewer.capture(_view(cell, (1, 0)))
    _, names = noisy_viewer.camera.render_truth(noisy_viewer.T_base_cam)
    rows, cols = np.nonzero(names == "tube1")
    pick = np.argmax(rows)  # the lowest tube pixel, well below the collar
    with pytest.raises(PerceptionError, match="no slot opening|not enclosed|face"):
        ClassicalSegmenter().segment(frame, np.array([cols[pick], rows[pick] - 10.0]), 36.0)


def test_configs_check_their_values():
    with pytest.raises(ConfigError):
        ClassicalConfig(deep_margin_m=0.0)
    with pytest.raises(ConfigError):
        ClassicalConfig(min_area_ratio=2.0, max_area_ratio=1.0)
    with pytest.raises(ConfigError):
        SlotFitConfig(max_prior_distance_m=-1.0)
    with pytest.raises(ConfigError):
        SlotFitConfig(min_rim_coverage=1.5)
