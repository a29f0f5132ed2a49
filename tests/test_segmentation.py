import numpy as np
import pinocchio as pin
import pytest

from cvfd.errors import DataError
from cvfd.screw import ScrewKind, screw_of_motion, screw_of_twist
from cvfd.screw.batch import ScrewPath, poses_to_arrays
from cvfd.skill.segmentation import SegmentationConfig, keep_moving_samples, segment_poses
from synthetic import screw_demo, standard_pieces

G0 = pin.SE3(pin.utils.rotate("x", np.pi), np.array([0.4, 0.0, 0.5]))


def _axis_error_deg(T_a: pin.SE3, T_b: pin.SE3, xi_true: np.ndarray) -> float:
    true = screw_of_twist(xi_true)
    if true.kind is ScrewKind.TRANSLATION:
        # A noisy "translation" carries a tiny random rotation whose axis means nothing:
        # compare the direction of travel.
        found = T_b.translation - T_a.translation
    else:
        found = screw_of_motion(T_a, T_b).axis
    c = abs(found @ true.axis) / np.linalg.norm(found)
    return float(np.degrees(np.arccos(min(1.0, c))))


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_known_screws_with_noise_and_pauses_segment_back(seed):
    pieces = standard_pieces(pause_s=1.0)
    _, poses, ends = screw_demo(G0, pieces, noise_m=0.001, noise_rad=np.radians(0.1), seed=seed)
    _, clean, _ = screw_demo(G0, pieces)
    seg = segment_poses(poses)
    assert seg.n_segments == len(pieces)
    for k, piece in enumerate(pieces):
        assert _axis_error_deg(seg.poses[k], seg.poses[k + 1], piece.xi) < 2.0
    # every interior key pose sits on the corner between two screws (5 mm, 2 degrees)
    for k in range(len(pieces) - 1):
        key, corner = seg.poses[k + 1], clean[ends[k]]
        assert np.linalg.norm(key.translation - corner.translation) < 0.005
        assert np.degrees(np.linalg.norm(pin.log3(key.rotation.T @ corner.rotation))) < 2.0


def test_every_segment_is_within_tolerance():
    _, poses, _ = screw_demo(G0, standard_pieces(), noise_m=0.001, seed=7)
    cfg = SegmentationConfig()
    seg = segment_poses(poses, cfg)
    P, Q = poses_to_arrays(poses)
    for i, j in zip(seg.indices[:-1], seg.indices[1:]):
        if j - i < 2:
            continue
        _, dp, dr = ScrewPath(poses[i], poses[j]).nearest(
            P[i + 1 : j], Q[i + 1 : j], cfg.position_tolerance_m, cfg.rotation_tolerance
        )
        assert dp.max() <= cfg.position_tolerance_m + 1e-9
        assert dr.max() <= cfg.rotation_tolerance + 1e-9


def test_without_corner_refinement_axes_tilt():
    """Why corners are refined: greedy key poses land past the turn and tilt the axes."""
    pieces = standard_pieces()
    _, poses, _ = screw_demo(G0, pieces, noise_m=0.001, noise_rad=np.radians(0.1), seed=0)
    greedy = segment_poses(poses, SegmentationConfig(refine_corners=False))
    refined = segment_poses(poses)

    def err(s):
        return max(_axis_error_deg(s.poses[k], s.poses[k + 1], p.xi) for k, p in enumerate(pieces))

    assert err(refined) < err(greedy)
    assert err(greedy) > 2.0


def test_pauses_and_tremble_do_not_create_segments():
    pieces = standard_pieces(pause_s=0.0)[:2]
    _, still, _ = screw_demo(G0, pieces, noise_m=0.0, seed=1)
    _, paused, _ = screw_demo(G0, standard_pieces(pause_s=3.0)[:2], noise_m=0.001, seed=1)
    assert segment_poses(still).n_segments == segment_poses(paused).n_segments == 2


def test_forced_key_poses_are_kept():
    _, poses, _ = screw_demo(G0, standard_pieces()[:1], seed=0)
    seg = segment_poses(poses, forced=[50, 120])
    assert {50, 120} <= set(seg.indices)


def test_pause_filter_keeps_first_last_and_forced():
    P = np.zeros((10, 3))
    P[5:, 0] = 0.01
    Q = np.tile([0, 0, 0, 1.0], (10, 1))
    kept = keep_moving_samples(P, Q, 0.002, 0.01, forced=[3])
    assert kept.tolist() == [0, 3, 5, 9]


def _recorded(shared_data, name):
    rows = np.loadtxt(shared_data / "recorded-motions" / name, delimiter=",")
    return [pin.XYZQUATToSE3(np.r_[r[1:4], r[4:8] / np.linalg.norm(r[4:8])]) for r in rows]


@pytest.mark.parametrize(
    "name", ["Trial1_coffee_kettle_ref_top.csv", "Trial1_translation.csv", "Trial2_coffee_kettle_ref_CoM.csv"]
)
def test_recorded_motion_segmentation_is_frame_invariant(shared_data, name):
    poses = _recorded(shared_data, name)
    base = segment_poses(poses)
    assert base.n_segments >= 2
    rng = np.random.default_rng(11)
    for _ in range(3):
        W = pin.SE3(pin.exp3(rng.normal(size=3)), rng.normal(size=3))
        moved = segment_poses([W * T for T in poses])
        assert moved.indices == base.indices


def test_tcp_offset_changes_segmentation(shared_data):
    """Documented, not a bug: a 1 cm TCP offset (right multiplication) shifts boundaries."""
    poses = _recorded(shared_data, "Trial1_coffee_kettle_ref_top.csv")
    offset = pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.10]))
    assert segment_poses([T * offset for T in poses]).indices != segment_poses(poses).indices


def test_bad_inputs():
    with pytest.raises(DataError, match="at least 2"):
        segment_poses([pin.SE3.Identity()])
    bad = pin.SE3.Identity()
    bad.translation = np.array([np.nan, 0, 0])
    with pytest.raises(DataError, match="NaN"):
        segment_poses([pin.SE3.Identity(), bad])
    with pytest.raises(DataError, match="position_tolerance_m"):
        SegmentationConfig(position_tolerance_m=0.0)
    with pytest.raises(DataError, match="out of range"):
        segment_poses([pin.SE3.Identity()] * 3, forced=[5])


def test_the_end_of_a_pull_is_found_where_the_pull_ended():
    """A farmer's recorded harvest (simulated guiding, random panel 8 of the bench at
    seed 1) from the grasp to the release, in the slot frame: the pull out along the
    axis, a pause, the curved way to the tray. The greedy key pose lands 10 mm past the
    pull's end, on the way to the tray; the corner refinement must bring it back onto the
    axis, where the pull ended, or the transferred pull leaves the slot at 8 degrees
    (the 43 mm collars of that panel then bent the stem)."""
    from pathlib import Path

    data = np.load(Path(__file__).parent / "data" / "harvest_pull_random8.npz")
    P, Q = data["p_slot_tcp"], data["q_slot_tcp_xyzw"]
    poses = [pin.XYZQUATToSE3(np.r_[p, q]) for p, q in zip(P, Q)]
    seg = segment_poses(poses, SegmentationConfig(), forced=[0, len(poses) - 1])
    end_of_pull = seg.poses[1].translation
    assert np.hypot(end_of_pull[0], end_of_pull[1]) < 0.002, end_of_pull  # on the axis (m)
    assert -0.085 < end_of_pull[2] < -0.075  # 80 mm out, where the farmer stopped
