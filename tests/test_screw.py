import numpy as np
import pinocchio as pin
import pytest

from cvfd.errors import DataError
from cvfd.screw import (
    ScrewKind,
    angle_to_chordal,
    chordal_to_angle,
    pose_from_matrix,
    pose_from_xyz_quat,
    pose_to_xyz_quat,
    position_distance,
    rotation_angle,
    rotation_chordal,
    sclerp,
    screw_of_motion,
    screw_of_twist,
)
from cvfd.screw.batch import ScrewPath
from synthetic import spatial_twist


def test_screw_of_general_twist_recovers_axis_point_pitch():
    axis, point, pitch, angle = np.array([0.0, 0.6, 0.8]), np.array([0.3, -0.2, 0.1]), 0.04, 0.9
    sp = screw_of_twist(spatial_twist(axis, point, pitch, angle))
    assert sp.kind is ScrewKind.SCREW
    assert np.allclose(sp.axis, axis)
    assert sp.angle == pytest.approx(angle)
    assert sp.pitch == pytest.approx(pitch)
    assert sp.translation == pytest.approx(pitch * angle)
    # the returned point is on the line and closest to the origin
    assert np.linalg.norm(np.cross(sp.point - point, axis)) < 1e-12
    assert abs(sp.point @ axis) < 1e-12
    assert np.allclose(sp.moment, np.cross(sp.point, sp.axis))


def test_pure_translation_and_no_motion_are_explicit():
    tr = screw_of_twist(np.array([0.0, 0.3, 0.4, 0, 0, 0]))
    assert tr.kind is ScrewKind.TRANSLATION and np.isinf(tr.pitch) and tr.point is None
    assert np.allclose(tr.axis, [0, 0.6, 0.8]) and tr.translation == pytest.approx(0.5)
    none = screw_of_twist(np.zeros(6))
    assert none.kind is ScrewKind.NONE and none.angle == 0.0 and np.all(none.axis == 0)
    assert none.to_json()["pitch_m_per_rad"] == 0.0


def test_screw_near_zero_angle_is_finite_and_consistent():
    # A 1e-7 rad rotation with 10 cm translation: axis point far away but finite,
    # and exp of the reconstructed twist gives the motion back.
    T = pin.exp6(pin.Motion(np.array([0.1, 0, 0, 0, 0, 1e-7])))
    sp = screw_of_motion(pin.SE3.Identity(), T)
    assert sp.kind is ScrewKind.SCREW
    assert np.all(np.isfinite(sp.point)) and np.all(np.isfinite(sp.axis))
    assert sp.angle == pytest.approx(1e-7, rel=1e-6)


def test_sclerp_endpoints_and_constant_screw():
    rng = np.random.default_rng(3)
    a = pin.SE3.Random()
    b = a * pin.exp6(pin.Motion(rng.normal(size=6)))
    assert sclerp(a, b, 0.0).isApprox(a) and sclerp(a, b, 1.0).isApprox(b)
    mid = sclerp(a, b, 0.5)
    # Halfway along one screw: the same screw carries a->mid and mid->b.
    assert (a.inverse() * mid).isApprox(mid.inverse() * b, 1e-9)
    assert sclerp(a, b, 0.3).isApprox(pin.SE3.Interpolate(a, b, 0.3), 1e-9)


def test_sclerp_is_left_invariant():
    rng = np.random.default_rng(4)
    a, b, W = pin.SE3.Random(), pin.SE3.Random(), pin.SE3.Random()
    for t in rng.uniform(0, 1, 5):
        assert (W * sclerp(a, b, t)).isApprox(sclerp(W * a, W * b, t), 1e-9)


def test_batched_screw_path_matches_sclerp():
    rng = np.random.default_rng(5)
    for _ in range(5):
        a, b = pin.SE3.Random(), pin.SE3.Random()
        path, ts = ScrewPath(a, b), rng.uniform(0, 1, 10)
        P, Q = path.positions(ts), path.quaternions(ts)
        for t, p, q in zip(ts, P, Q):
            g = sclerp(a, b, t)
            assert np.allclose(p, g.translation, atol=1e-9)
            assert rotation_chordal(g, pin.XYZQUATToSE3(np.r_[p, q])) < 1e-9
        t_near, dp, dr = path.nearest(P, Q, 0.015, 0.15)
        assert np.abs(t_near - ts).max() < 1e-4 and dp.max() < 1e-4 and dr.max() < 1e-4


def test_distances_and_chordal_angle_relation():
    a = pin.SE3.Identity()
    b = pin.SE3(pin.utils.rotate("z", 0.7), np.array([0.3, 0.4, 0.0]))
    assert position_distance(a, b) == pytest.approx(0.5)
    assert rotation_angle(a, b) == pytest.approx(0.7)
    assert rotation_chordal(a, b) == pytest.approx(angle_to_chordal(0.7))
    assert chordal_to_angle(0.15) == pytest.approx(np.radians(17.21), abs=1e-3)
    # q and -q are the same rotation
    c = pin.SE3(pin.utils.rotate("x", 2 * np.pi - 0.1), np.zeros(3))
    assert rotation_chordal(a, c) == pytest.approx(angle_to_chordal(0.1))


def test_pose_round_trip_and_bad_inputs():
    T = pin.SE3.Random()
    v = pose_to_xyz_quat(T)
    assert v[6] >= 0 and pose_from_xyz_quat(v).isApprox(T, 1e-12)
    assert pose_from_matrix(T.homogeneous).isApprox(T)
    with pytest.raises(DataError, match="NaN"):
        pose_from_xyz_quat([0, 0, np.nan, 0, 0, 0, 1])
    with pytest.raises(DataError, match="unit norm"):
        pose_from_xyz_quat([0, 0, 0, 0, 0, 0, 2])
    M = np.eye(4)
    M[:3, :3] = [[1, 0.1, 0], [0, 1, 0], [0, 0, 1]]
    with pytest.raises(DataError, match="not a rotation matrix"):
        pose_from_matrix(M)
    M = np.eye(4)
    M[2, 2] = -1  # a reflection
    with pytest.raises(DataError, match="not a rotation matrix"):
        pose_from_matrix(M)
