"""The held point's path at the slot: a demonstration that pulls (or pushes) crooked
inside a tube's collar is refused on that tube before anything moves."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from cvfd.errors import PlanningError
from cvfd.skill.demonstration import TaskKind
from cvfd.skill.gripper_events import GripperAction, GripperEvent
from cvfd.skill.held_path import check_straight_in_collar, held_point_path, straight_out_m
from cvfd.skill.segmentation import Segmentation
from cvfd.skill.skill import ObjectPhase, Skill, TaughtKeyPose

#: The hand along the slot axis, fingers across the panel (the farmer's grip).
R_SLOT_TCP = pin.utils.rotate("z", np.pi / 2)
GRIP_M = -0.013  # the TCP at the grip, out of the mouth along the axis (m)


def _at(x_m: float, z_m: float) -> pin.SE3:
    return pin.SE3(R_SLOT_TCP, np.array([x_m, 0.0, z_m]))


def harvest(end_of_pull_x_m: float) -> Skill:
    """Grip the stem, pull out 80 mm ending ``end_of_pull_x_m`` beside the axis, then up."""
    keys = (
        TaughtKeyPose(10, _at(0.0, -0.08)),
        TaughtKeyPose(20, _at(0.0, GRIP_M), GripperAction.GRASP, 0.008),
        TaughtKeyPose(30, _at(end_of_pull_x_m, -0.08)),
        TaughtKeyPose(40, _at(0.2, -0.15)),
    )
    seg = Segmentation(indices=(0, 10, 20, 30, 40), poses=(pin.SE3.Identity(),) * 5)
    return Skill(
        TaskKind.HARVEST, (ObjectPhase("slot", 0.3, keys),), seg, (GripperEvent(20, GripperAction.GRASP, 0.008),)
    )


def transplant(start_of_push_x_m: float) -> Skill:
    """From 80 mm out (``start_of_push_x_m`` beside the axis) push the pod in, let go, back."""
    keys = (
        TaughtKeyPose(10, _at(start_of_push_x_m, -0.08)),
        TaughtKeyPose(20, _at(0.0, GRIP_M), GripperAction.RELEASE, 0.08),
        TaughtKeyPose(30, _at(0.0, -0.08)),
    )
    seg = Segmentation(indices=(0, 10, 20, 30), poses=(pin.SE3.Identity(),) * 4)
    return Skill(
        TaskKind.TRANSPLANT, (ObjectPhase("slot", 0.3, keys),), seg, (GripperEvent(20, GripperAction.RELEASE, 0.08),)
    )


def test_a_straight_pull_keeps_the_held_point_on_the_axis_until_its_end():
    path, action = held_point_path(harvest(0.0))
    assert action is GripperAction.GRASP
    assert np.allclose(path[0], 0.0, atol=1e-12)  # the stem's point at the mouth, where it was gripped
    assert straight_out_m(harvest(0.0), 0.004) == pytest.approx(0.08 + GRIP_M, abs=1e-6)  # 67 mm


def test_a_crooked_pull_leaves_the_axis_where_its_line_says():
    # The pull's line: 9.6 mm beside the axis after 67 mm out, so 4 mm off at 28 mm out.
    reach = straight_out_m(harvest(0.0096), 0.004)
    assert reach == pytest.approx(0.004 / 0.0096 * 0.067, abs=0.002)
    check_straight_in_collar(harvest(0.0096), 0.025, 0.004)  # a short collar: the pod is out by then
    with pytest.raises(PlanningError, match="pull out of the slot .* 44 mm collar"):
        check_straight_in_collar(harvest(0.0096), 0.0435, 0.004)


def test_a_crooked_push_is_checked_back_from_the_release():
    assert straight_out_m(transplant(0.0), 0.004) == pytest.approx(0.067, abs=1e-6)
    with pytest.raises(PlanningError, match="push into the slot"):
        check_straight_in_collar(transplant(0.012), 0.03, 0.004)


def test_a_skill_that_holds_nothing_at_the_slot_is_not_limited():
    skill = harvest(0.0)
    keys = tuple(TaughtKeyPose(k.sample_index, k.T_obj_tcp) for k in skill.phases[0].key_poses)
    empty = Skill(skill.kind, (ObjectPhase("slot", 0.3, keys),), skill.segmentation, ())
    assert straight_out_m(empty, 0.004) == float("inf")
    assert held_point_path(empty)[0].shape == (0, 3)


def test_the_daemon_and_the_bench_refuse_a_crooked_pull_before_planning():
    from cvfd.daemon.task_planning import plan_slot_task
    from cvfd.daemon.settings import CvfdConfig
    from cvfd.bench.baselines import PlanningOptions, plan_cvfd
    from cvfd.planning.robot_model import Q_READY, PandaModel
    from cvfd.skill.demonstration import TaskInstance

    model, T_slot = PandaModel(), pin.SE3(pin.utils.rotate("y", np.radians(135)), np.array([0.55, 0.0, 0.3]))
    with pytest.raises(PlanningError, match="44 mm collar"):
        plan_slot_task(model, Q_READY, harvest(0.0096), CvfdConfig(), T_slot, None, None, None, collar_length_m=0.0435)
    task = TaskInstance({"slot": T_slot, "tray": pin.SE3(np.eye(3), np.array([0.3, 0.4, 0.1]))})
    with pytest.raises(PlanningError, match="44 mm collar"):
        plan_cvfd(None, harvest(0.0096), task, model, Q_READY, PlanningOptions(collar_length_m=0.0435))
