import numpy as np
import pinocchio as pin
import pytest

from cvfd.errors import TransferError
from cvfd.skill.demonstration import Demonstration, TaskInstance
from cvfd.skill.gripper_events import GripperAction, detect_gripper_events
from cvfd.skill.segmentation import SegmentationConfig
from cvfd.skill.skill import SkillConfig, learn_skill, tilt_grasp, transfer

#: The authors' settings (kinlib / MATLAB): 15 mm, boundary at the first sample outside
#: the tolerance, nearest point on the screw by position only, no corner refinement.
AUTHORS = SkillConfig(
    segmentation=SegmentationConfig(
        position_tolerance_m=0.015, boundary="first_outside", nearest="position", refine_corners=False
    )
)


def _stacked(path):
    a = np.loadtxt(path, delimiter=",")
    return [pin.SE3(a[i : i + 4]) for i in range(0, len(a), 4)]


@pytest.fixture(scope="module")
def scoop(shared_data):
    d = shared_data / "scoop-and-pour"
    traj = _stacked(d / "ee_trajectory.csv")
    objs = _stacked(d / "object_poses.csv")
    task = TaskInstance({"object1": objs[0], "object2": objs[1]})
    demo = Demonstration(t=np.arange(len(traj)) * 0.1, T_base_tcp=traj, task=task)
    new = task.moved("object2", pin.SE3(np.eye(3), np.array([-0.1, 0.05, 0.1])))
    return demo, new, _stacked(d / "new_motion_plan.csv")


def test_reproduces_the_authors_plan_with_their_settings(scoop):
    demo, new, reference = scoop
    plan = transfer(learn_skill(demo, AUTHORS), new)
    assert len(plan.waypoints) == len(reference) == 7
    assert [w.object_name for w in plan.waypoints] == ["object1"] * 3 + ["object2"] * 4
    for w, ref in zip(plan.waypoints, reference):
        # 1e-6: the reference file has 15 significant digits
        assert np.linalg.norm(pin.log6(w.T_base_tcp.inverse() * ref).vector) < 1e-6


def test_default_settings_differ_from_the_reference_and_why(scoop):
    """cvfd's defaults put key poses on the last sample within tolerance, judge nearness
    by position and rotation, and move key poses onto corners: fewer, longer segments
    that each stay within tolerance (the authors' last sample is outside it). The plan
    therefore has other key poses; the phases are the same objects in the same order."""
    demo, new, reference = scoop
    plan = transfer(learn_skill(demo), new)
    assert len(plan.waypoints) != len(reference)
    names = [w.object_name for w in plan.waypoints]
    assert names == sorted(names) and set(names) == {"object1", "object2"}


def test_transfer_is_equivariant(scoop):
    demo, _, _ = scoop
    skill = learn_skill(demo)
    base = transfer(skill, demo.task)
    rng = np.random.default_rng(2)
    T = pin.SE3(pin.exp3(rng.normal(size=3) * 0.3), rng.normal(size=3) * 0.1)
    moved = transfer(skill, demo.task.moved("object2", T))
    for a, b in zip(base.waypoints, moved.waypoints):
        expected = T * a.T_base_tcp if a.object_name == "object2" else a.T_base_tcp
        assert b.T_base_tcp.isApprox(expected, 1e-9)


def test_phases_follow_visit_order_not_listing_order(scoop):
    demo, new, _ = scoop
    reversed_task = TaskInstance({"object2": demo.task.objects["object2"], "object1": demo.task.objects["object1"]})
    reversed_demo = Demonstration(t=demo.t, T_base_tcp=demo.T_base_tcp, task=reversed_task)
    plan_a = transfer(learn_skill(demo, AUTHORS), new)
    plan_b = transfer(learn_skill(reversed_demo, AUTHORS), new)
    for a, b in zip(plan_a.waypoints, plan_b.waypoints):
        assert a.object_name == b.object_name and a.T_base_tcp.isApprox(b.T_base_tcp)


def test_missing_object_and_far_objects_are_typed_errors(scoop):
    demo, _, _ = scoop
    skill = learn_skill(demo)
    with pytest.raises(TransferError, match="object2"):
        transfer(skill, TaskInstance({"object1": demo.task.objects["object1"]}))
    far = TaskInstance({n: pin.SE3(np.eye(3), np.array([5.0, 5.0, 5.0])) for n in demo.task.names})
    with pytest.raises(TransferError, match="region of interest"):
        learn_skill(Demonstration(t=demo.t, T_base_tcp=demo.T_base_tcp, task=far))


def test_gripper_events_from_width_signal():
    w = np.r_[
        np.full(50, 0.08),
        np.linspace(0.08, 0.015, 30),
        np.full(100, 0.015),
        np.linspace(0.015, 0.08, 20),
        np.full(30, 0.08),
    ]
    w = w + np.random.default_rng(0).normal(0, 2e-5, len(w))
    ev = detect_gripper_events(w)
    assert [e.action for e in ev] == [GripperAction.GRASP, GripperAction.RELEASE]
    assert abs(ev[0].index - 50) <= 2 and abs(ev[1].index - 180) <= 2
    assert ev[0].width_m == pytest.approx(0.015, abs=5e-4)
    assert detect_gripper_events(np.full(100, 0.04)) == []


@pytest.mark.parametrize("angle_deg", [15.0, -30.0])
def test_a_tilted_grasp_keeps_the_tcp_path_and_turns_the_hand_about_its_closing_axis(scoop, angle_deg):
    demo, new, _ = scoop
    skill = learn_skill(demo)
    angle = np.radians(angle_deg)
    plan, tilted = transfer(skill, new), transfer(tilt_grasp(skill, angle), new)
    for w, t in zip(plan.waypoints, tilted.waypoints, strict=True):
        assert (t.object_name, t.action, t.enters_phase) == (w.object_name, w.action, w.enters_phase)
        assert np.allclose(t.T_base_tcp.translation, w.T_base_tcp.translation, atol=1e-12)  # the TCP's path
        # in the hand's own frame, about its y (closing) axis, by the angle; the
        # reference poses are orthonormal to 1e-7
        rel = w.T_base_tcp.inverse() * t.T_base_tcp
        assert np.allclose(rel.rotation, pin.utils.rotate("y", angle), atol=1e-6)
    untilted = transfer(tilt_grasp(skill, 0.0), new)
    assert all(
        np.allclose(a.T_base_tcp.homogeneous, b.T_base_tcp.homogeneous, atol=1e-12)
        for a, b in zip(untilted.waypoints, plan.waypoints, strict=True)
    )
