"""What cvfd sees of a task's outcome: the look into a slot (rendered D415 images of the
simulated panel, with noise) and the verdicts from the look and the hand's widths."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from cvfd.daemon.outcome import Verdict, harvest_outcome, transplant_outcome
from cvfd.hal.types import GraspResult, RgbdFrame
from cvfd.perception.prior import ViewConfig, slot_prior, view_pose_camera
from cvfd.perception.slot_contents import ContentsConfig, SlotContents, look_into_slot
from cvfd.planning.execute import ExecutionReport, ReleaseRecord
from sim_backend.camera import SimCamera, SimCameraConfig
from sim_backend.objects import POD_HEIGHT_M, POD_SEATED_DEPTH_M, POD_TOP_WIDTH_M, T_slot_pod_seated, make_pod
from sim_backend.workcell import Workcell

POD_SIZE = (POD_TOP_WIDTH_M, POD_HEIGHT_M)
#: A 45 degree slot and a 60 degree one of the default panel.
SLOTS = ((1, 2), (2, 4))


@pytest.fixture(scope="module")
def cell():
    wc = Workcell.build(seed=3)
    pose = [pin.SE3.Identity()]
    camera = SimCamera(wc.world, lambda: pose[0], pin.SE3.Identity(), SimCameraConfig(noise=True, seed=5))
    return wc, camera, pose


def look(
    cell, sid, pod_pose_in_slot: pin.SE3 | None = None, T_slot_error: pin.SE3 = pin.SE3.Identity(), hole: bool = False
):
    """Render the slot from its view pose (with a pod at ``pod_pose_in_slot``, slot frame)
    and look into it; the slot estimate is the truth moved by ``T_slot_error``."""
    wc, camera, pose = cell
    T_slot = wc.slot_pose(sid)
    if pod_pose_in_slot is not None:
        wc.world.add(make_pod("probe_pod", T_slot * pod_pose_in_slot))
    try:
        pose[0] = view_pose_camera(slot_prior(wc.spec, sid), ViewConfig(distance_m=0.25))
        frame = camera.capture()
    finally:
        if pod_pose_in_slot is not None:
            wc.world.remove("probe_pod")
    if hole:
        depth = frame.depth_m.copy()
        depth[:, :] = 0.0
        frame = RgbdFrame(t_s=frame.t_s, color=frame.color, depth_m=depth, intrinsics=frame.intrinsics)
    collar = wc.spec.tube_of(sid).collar_outer_diameter_m / 2
    return look_into_slot(frame, pose[0], T_slot * T_slot_error, POD_SEATED_DEPTH_M, collar, POD_SIZE)


def with_a_leaf_across(frame: RgbdFrame, T_base_cam: pin.SE3, T_base_slot: pin.SE3, out_m: float) -> RgbdFrame:
    """``frame`` with a flat leaf across the whole view, ``out_m`` in front of the slot's
    mouth (a plane normal to the slot axis), wherever it is nearer than the scene."""
    from cvfd.perception.slot_fit import pixel_rays

    intr = frame.intrinsics
    vv, uu = np.mgrid[0 : intr.height, 0 : intr.width]
    rays = pixel_rays(intr, np.column_stack([uu.ravel(), vv.ravel()]))
    T_slot_cam = T_base_slot.actInv(T_base_cam)
    d_slot, o_slot = rays @ T_slot_cam.rotation.T, T_slot_cam.translation
    depth = ((-out_m - o_slot[2]) / d_slot[:, 2]).reshape(intr.height, intr.width)  # ray length at z = 1
    old = np.asarray(frame.depth_m, dtype=float)
    leaf = (depth > 0) & ((old <= 0) | (depth < old))
    return RgbdFrame(t_s=frame.t_s, color=frame.color, depth_m=np.where(leaf, depth, old), intrinsics=intr)


def test_a_leaf_further_out_than_a_pod_stands_hides_the_slot_and_is_no_verdict(cell):
    """Seen through a leaf 70 mm out of the mouth (a pod stands 40 mm at most): the slot
    is unobservable, whether it holds a pod or not, never seen seated, empty or on the rim."""
    wc, camera, pose = cell
    sid = (1, 2)
    T_slot = wc.slot_pose(sid)
    pose[0] = view_pose_camera(slot_prior(wc.spec, sid), ViewConfig(distance_m=0.25))
    collar = wc.spec.tube_of(sid).collar_outer_diameter_m / 2
    frame = with_a_leaf_across(camera.capture(), pose[0], T_slot, 0.07)
    hidden = look_into_slot(frame, pose[0], T_slot, POD_SEATED_DEPTH_M, collar, POD_SIZE)
    assert hidden.contents is SlotContents.UNOBSERVABLE and hidden.shares["hidden"] > 0.9, hidden
    assert "hidden" in hidden.notes[0] and "70 mm in front" in hidden.notes[0], hidden.notes
    # A leaf nearer than a pod stands is what a pod on the rim would show: not hidden.
    near = look_into_slot(
        with_a_leaf_across(camera.capture(), pose[0], T_slot, 0.03),
        pose[0],
        T_slot,
        POD_SEATED_DEPTH_M,
        collar,
        POD_SIZE,
    )
    assert near.contents is SlotContents.ON_RIM


def on_rim(offset_m: float) -> pin.SE3:
    """A pod resting on the collar's face: its foot at the mouth's plane, beside the axis."""
    return pin.SE3(pin.utils.rotate("x", np.pi), np.array([offset_m, 0.0, -POD_HEIGHT_M]))


@pytest.mark.parametrize("sid", SLOTS)
def test_a_seated_pod_an_empty_bore_and_a_pod_on_the_rim_are_told_apart(cell, sid):
    seated = look(cell, sid, T_slot_pod_seated())
    assert seated.contents is SlotContents.SEATED, seated
    assert abs(seated.depth_m["seat"] - POD_SEATED_DEPTH_M) < 0.002
    empty = look(cell, sid)
    assert empty.contents is SlotContents.EMPTY, empty
    for offset in (0.006, 0.010, 0.014):
        rim = look(cell, sid, on_rim(offset))
        assert rim.contents is SlotContents.ON_RIM, (offset, rim)
        assert rim.pod_offset_m is not None and abs(np.hypot(*rim.pod_offset_m) - offset) < 0.0025, rim.pod_offset_m
        assert abs(rim.depth_m["standing"] + POD_HEIGHT_M) < 0.003  # its top, out of the mouth
    shallow = look(cell, sid, pin.SE3(pin.utils.rotate("x", np.pi), np.array([0.0, 0.0, 0.006])))
    assert shallow.contents is SlotContents.ON_RIM  # stopped short of its seat


def test_a_slot_estimate_off_by_a_few_millimetres_still_sees_the_seated_pod(cell):
    shifted = pin.SE3(np.eye(3), np.array([0.002, -0.0015, 0.002]))
    assert look(cell, (1, 2), T_slot_pod_seated(), T_slot_error=shifted).contents is SlotContents.SEATED


def test_no_depth_is_unobservable_never_a_verdict(cell):
    result = look(cell, (1, 2), T_slot_pod_seated(), hole=True)
    assert result.contents is SlotContents.UNOBSERVABLE and result.n_points == 0 and result.notes


def test_contents_config_is_checked():
    from cvfd.errors import ConfigError

    for bad in ({"probe_radius_m": 0.0}, {"seated_share": 1.5}, {"min_points": 0}, {"seat_tolerance_m": True}):
        with pytest.raises(ConfigError):
            ContentsConfig(**bad)


# --- verdicts from the look and the hand -----------------------------------------------------
POD_WIDTH = 0.015
EPS = 0.004


def report(before: float = POD_WIDTH, after: float = 0.035, target: float = 0.035) -> ExecutionReport:
    return ExecutionReport(True, 6, 4.0, None, (GraspResult(True, POD_WIDTH),), (ReleaseRecord(before, target, after),))


def test_transplant_verdicts(cell):
    seated, empty, rim = look(cell, (1, 2), T_slot_pod_seated()), look(cell, (1, 2)), look(cell, (1, 2), on_rim(0.009))
    out = transplant_outcome(report(), seated, EPS)
    assert out.verdict is Verdict.SEATED and out.success and not out.recoverable
    assert out.evidence["hand"]["releases"][0]["width_before_m"] == POD_WIDTH
    assert out.evidence["look"]["contents"] == "seated"
    out = transplant_outcome(report(), rim, EPS)
    assert out.verdict is Verdict.ON_RIM and not out.success and out.recoverable and "out of it" in out.reason
    assert transplant_outcome(report(), empty, EPS).verdict is Verdict.MISSING
    dropped = transplant_outcome(report(before=0.0005), empty, EPS)
    assert dropped.verdict is Verdict.DROPPED and "before letting go" in dropped.reason
    touched = ExecutionReport(
        True, 6, 4.0, None, (GraspResult(True, POD_WIDTH),), (ReleaseRecord(POD_WIDTH, 0.035, 0.035),), ("slot",)
    )
    out = transplant_outcome(touched, seated, EPS)  # seen seated, but felt scraping the rim on the way in
    assert out.verdict is Verdict.TOUCHED and not out.success and out.evidence["hand"]["contacts_felt"] == ["slot"]
    at_the_tray = ExecutionReport(
        True, 6, 4.0, None, (GraspResult(True, POD_WIDTH),), (ReleaseRecord(POD_WIDTH, 0.035, 0.035),), ("pod",)
    )
    assert transplant_outcome(at_the_tray, seated, EPS).verdict is Verdict.SEATED  # lifting it from its pocket
    stuck = transplant_outcome(report(after=POD_WIDTH), seated, EPS)  # the fingers did not open
    assert stuck.verdict is Verdict.STILL_HELD and not stuck.success
    blind = transplant_outcome(report(), None, EPS, look_error="no frame (timed out)")
    assert blind.verdict is Verdict.UNOBSERVABLE and not blind.success and "no frame" in blind.reason
    unread = transplant_outcome(report(), look(cell, (1, 2), T_slot_pod_seated(), hole=True), EPS)
    assert unread.verdict is Verdict.UNOBSERVABLE and not unread.success


def test_harvest_verdicts(cell):
    empty, seated = look(cell, (1, 2)), look(cell, (1, 2), T_slot_pod_seated())
    held = ExecutionReport(True, 6, 4.0, None, (GraspResult(True, 0.008),), (ReleaseRecord(0.008, 0.03, 0.03),))
    lost = ExecutionReport(True, 6, 4.0, None, (GraspResult(True, 0.008),), (ReleaseRecord(0.0, 0.03, 0.03),))
    assert harvest_outcome(held, empty, EPS).verdict is Verdict.SLOT_EMPTY
    hidden = harvest_outcome(held, look(cell, (1, 2), hole=True), EPS)
    assert hidden.verdict is Verdict.PLANT_TO_TRAY and hidden.success and "not seen" in hidden.reason
    not_empty = harvest_outcome(held, seated, EPS)
    assert not_empty.verdict is Verdict.SLOT_NOT_EMPTY and not not_empty.success  # the camera overrules the hand
    assert harvest_outcome(lost, empty, EPS).verdict is Verdict.PLANT_LOST
    no_record = ExecutionReport(True, 6, 4.0, None, (), ())
    assert harvest_outcome(no_record, empty, EPS).verdict is Verdict.UNOBSERVABLE


@pytest.fixture(scope="module")
def close_panel():
    """Panel 17 of the bench's random family at seed 1: 63 mm tubes 78 mm apart, whose
    grown plants' leaves hang past the neighbouring slots' mouths."""
    from cvfd.bench.panel_family import random_panels

    return random_panels(20, seed=1)[17]


@pytest.mark.parametrize("sid", [(1, 2), (1, 3)])
def test_a_neighbours_leaves_beside_an_empty_mouth_are_not_a_pod_on_the_rim(close_panel, sid):
    spec = close_panel
    wc = Workcell.build(spec, seed=4)
    z = spec.nominal_slot_pose(sid).translation[2]
    for other in spec.slot_ids():  # as a bottom-up harvest finds it: this one just taken
        if other != sid and spec.nominal_slot_pose(other).translation[2] >= z - 1e-9:
            wc.plant(other, 0.9)
    pose = [view_pose_camera(slot_prior(spec, sid), ViewConfig())]
    camera = SimCamera(wc.world, lambda: pose[0], pin.SE3.Identity(), SimCameraConfig(noise=True, seed=5))
    collar = spec.tube_of(sid).collar_outer_diameter_m / 2

    def seen(pod_pose_in_slot=None, pod_width_m=POD_TOP_WIDTH_M):
        if pod_pose_in_slot is not None:
            wc.world.add(make_pod("probe_pod", wc.slot_pose(sid) * pod_pose_in_slot))
        try:
            frame = camera.capture()
        finally:
            if pod_pose_in_slot is not None:
                wc.world.remove("probe_pod")
        return look_into_slot(
            frame, pose[0], wc.slot_pose(sid), POD_SEATED_DEPTH_M, collar, (pod_width_m, POD_HEIGHT_M)
        )

    empty = seen()
    assert empty.contents is SlotContents.EMPTY, empty
    # The leaves are there: counted to the collar's edge, they stand in front of the mouth.
    assert seen(pod_width_m=0.0).contents is SlotContents.ON_RIM
    rim = seen(on_rim(0.010))
    assert rim.contents is SlotContents.ON_RIM and abs(np.hypot(*rim.pod_offset_m) - 0.010) < 0.0035, rim
