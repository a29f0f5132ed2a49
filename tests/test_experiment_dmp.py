"""The Cartesian DMP baseline (cvfd.bench.dmp) on the simulated farmer's demonstrations."""

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

from cvfd.errors import ConfigError, PlanningError, TransferError
from cvfd.bench.dmp import DmpConfig, _phase_of, dmp_stretches, plan_dmp
from cvfd.planning.robot_model import Q_READY, PandaModel
from cvfd.skill.demonstration import TaskInstance
from cvfd.skill.gripper_events import GripperAction, GripperEvent
from cvfd.skill.skill import learn_skill
from sim_backend.farmer import Farmer

GRASP, RELEASE = GripperAction.GRASP, GripperAction.RELEASE


def _distance(A: pin.SE3, B: pin.SE3) -> tuple[float, float]:
    """Translation (m) and rotation angle (rad) between two poses."""
    return float(np.linalg.norm(A.translation - B.translation)), float(
        np.linalg.norm(pin.log3(A.rotation.T @ B.rotation))
    )


def _moved(demo, name: str, task: TaskInstance, index: int) -> pin.SE3:
    """The demonstrated TCP pose at ``index`` moved with object ``name``."""
    return task.objects[name] * demo.task.objects[name].inverse() * demo.T_base_tcp[index]


@pytest.fixture(scope="module")
def model():
    return PandaModel()


@pytest.fixture(scope="module")
def farmer(model):
    return Farmer(model, seed=0)


@pytest.fixture(scope="module")
def transplant(farmer):
    L = farmer.layout
    demo = farmer.transplant(L.pod_pose(), L.slot_pose(0.0, 0.32))
    return demo, learn_skill(demo)


@pytest.fixture(scope="module")
def new_task(farmer):
    L = farmer.layout
    return TaskInstance({"pod": L.pod_pose(0.04, 0.0), "slot": L.slot_pose(0.075, 0.39)})


@pytest.fixture(scope="module")
def new_plan(transplant, new_task, model):
    demo, skill = transplant
    return plan_dmp(demo, skill, new_task, model, Q_READY)


def test_stretches_end_at_the_events_and_follow_the_phases(transplant, new_task, model):
    demo, skill = transplant
    stretches = dmp_stretches(demo, skill, new_task, model.fk(Q_READY))
    grasp, release = (e.index for e in skill.events)
    assert [(s.first, s.last) for s in stretches] == [(0, grasp), (grasp, release), (release, demo.n_samples - 1)]
    assert [s.object_name for s in stretches] == ["pod", "slot", "slot"]
    assert [s.action for s in stretches] == [GRASP, RELEASE, None]
    assert stretches[0].gripper_width_m == pytest.approx(_taught_width(skill, GRASP))
    assert stretches[1].gripper_width_m == pytest.approx(_taught_width(skill, RELEASE))
    cfg = DmpConfig()
    for prev, s in zip([None] + stretches[:-1], stretches):
        # Chained: each starts where the previous one ends; thinned to the step limits.
        T0 = model.fk(Q_READY) if prev is None else prev.T_base_goal
        assert _distance(s.poses[0], T0) == pytest.approx((0.0, 0.0), abs=1e-9)
        assert _distance(s.poses[-1], s.T_base_goal) == pytest.approx((0.0, 0.0), abs=1e-9)
        steps = [_distance(a, b) for a, b in zip(s.poses[:-2], s.poses[1:-1])]
        assert max(d for d, _ in steps) <= cfg.max_step_m + 1e-9
        assert max(a for _, a in steps) <= cfg.max_step_rad + 1e-6


def _taught_width(skill, action) -> float:
    return next(kp.gripper_width_m for ph in skill.phases for kp in ph.key_poses if kp.action == action)


def test_on_the_demonstrated_task_it_reproduces_the_demonstration(transplant, model):
    demo, skill = transplant
    assert _distance(model.fk(Q_READY), demo.T_base_tcp[0])[0] < 1e-3  # the farmer starts at Q_READY
    plan = plan_dmp(demo, skill, demo.task, model, Q_READY)
    ends = [e.index for e in skill.events] + [demo.n_samples - 1]
    assert len(plan.steps) == len(ends)
    for step, idx in zip(plan.steps, ends):
        d, a = _distance(model.fk(step.path.q[-1]), demo.T_base_tcp[idx])
        assert d < 2e-3 and a < np.radians(0.5)
    # The primitives (20 weights) follow the demonstrated path, not just its ends (about
    # 1 cm at worst, where the hand rests before moving off: a DMP smooths pauses).
    stretches = dmp_stretches(demo, skill, demo.task, model.fk(Q_READY))
    for s in stretches:
        demo_P = np.array([T.translation for T in demo.T_base_tcp[s.first : s.last + 1]])
        worst = max(float(np.min(np.linalg.norm(demo_P - T.translation, axis=1))) for T in s.poses)
        assert worst < 0.015, (s.object_name, worst)


def test_on_a_new_task_each_stretch_ends_at_its_transferred_goal(transplant, new_task, new_plan, model):
    demo, skill = transplant
    grasp, release = (e.index for e in skill.events)
    goals = [
        _moved(demo, "pod", new_task, grasp),
        _moved(demo, "slot", new_task, release),
        _moved(demo, "slot", new_task, demo.n_samples - 1),
    ]
    assert [s.action for s in new_plan.steps] == [GRASP, RELEASE, None]
    assert [s.object_name for s in new_plan.steps] == ["pod", "slot", "slot"]
    assert [s.gripper_width_m for s in new_plan.steps][:2] == pytest.approx([0.015, 0.08], abs=1e-3)
    for step, goal in zip(new_plan.steps, goals):
        d, a = _distance(model.fk(step.path.q[-1]), goal)
        assert d < 1e-3 and a < np.radians(0.5)
    # The stretches join: each step starts where the previous one ended.
    assert np.allclose(new_plan.steps[0].path.q[0], Q_READY)
    for a, b in zip(new_plan.steps[:-1], new_plan.steps[1:]):
        assert np.allclose(a.path.q[-1], b.path.q[0])


def test_the_motion_passes_the_1khz_check(new_plan):
    assert new_plan.report.ok
    assert new_plan.report.rate_hz == pytest.approx(1000.0)
    assert np.isfinite(new_plan.trajectory.duration) and 1.0 < new_plan.trajectory.duration < 120.0
    assert all(not s.path.on_screw for s in new_plan.steps)
    assert all(s.path.label.startswith("dmp") for s in new_plan.steps)


def test_harvest_transfers_to_another_slot(farmer, model):
    L = farmer.layout
    demo = farmer.harvest(L.slot_pose(0.0, 0.32), L.tray_pose())
    skill = learn_skill(demo)
    task = TaskInstance({"slot": L.slot_pose(-0.075, 0.39), "tray": L.tray_pose()})
    plan = plan_dmp(demo, skill, task, model, Q_READY)
    grasp, release = (e.index for e in skill.events)
    assert [s.action for s in plan.steps] == [GRASP, RELEASE, None]
    assert [s.object_name for s in plan.steps] == ["slot", "tray", "tray"]
    goals = [
        _moved(demo, "slot", task, grasp),
        _moved(demo, "tray", task, release),
        _moved(demo, "tray", task, demo.n_samples - 1),
    ]
    for step, goal in zip(plan.steps, goals):
        d, a = _distance(model.fk(step.path.q[-1]), goal)
        assert d < 1e-3 and a < np.radians(0.5)
    assert plan.report.ok and np.isfinite(plan.trajectory.duration)


def test_stretch_object_rule_without_a_key_pose_at_the_end(transplant):
    demo, skill = transplant
    last = demo.n_samples - 1
    assert _phase_of(skill, demo, last).object_name == "slot"  # rule 1: its key pose
    # Rule 2: no key pose there, but the end lies in the slot's ROI.
    stripped = dataclasses.replace(
        skill,
        phases=tuple(
            dataclasses.replace(ph, key_poses=tuple(kp for kp in ph.key_poses if kp.sample_index != last))
            for ph in skill.phases
        ),
    )
    assert _phase_of(stripped, demo, last).object_name == "slot"
    # Rule 3: outside every ROI: the object the hand dealt with last.
    tiny = dataclasses.replace(stripped, phases=tuple(dataclasses.replace(ph, radius_m=1e-4) for ph in stripped.phases))
    assert _phase_of(tiny, demo, last).object_name == "slot"
    assert _phase_of(tiny, demo, 300).object_name == "pod"  # before any key pose of the pod: the first phase


def test_n_weights_override_and_more_weights_track_closer(transplant, model):
    demo, skill = transplant

    def worst(n):
        s = dmp_stretches(demo, skill, demo.task, model.fk(Q_READY), DmpConfig(n_weights_per_dim=n))[1]
        P = np.array([T.translation for T in demo.T_base_tcp[s.first : s.last + 1]])
        return max(float(np.min(np.linalg.norm(P - T.translation, axis=1))) for T in s.poses)

    assert worst(40) < worst(8)
    with pytest.raises(ConfigError, match="n_weights_per_dim"):
        plan_dmp(demo, skill, demo.task, model, Q_READY, n_weights_per_dim=1)


# -- bad input ---------------------------------------------------------------------------


def test_demonstration_without_the_objects(transplant, new_task, model):
    demo, skill = transplant
    bare = dataclasses.replace(demo, task=TaskInstance({"pod": demo.task.objects["pod"]}))
    with pytest.raises(TransferError, match=r"demonstration has no pose for \['slot'\].*--objects"):
        plan_dmp(bare, skill, new_task, model, Q_READY)


def test_task_missing_an_object(transplant, farmer, model):
    demo, skill = transplant
    with pytest.raises(TransferError, match=r"new task instance has no pose for \['slot'\]"):
        plan_dmp(demo, skill, TaskInstance({"pod": farmer.layout.pod_pose()}), model, Q_READY)


def test_too_few_samples_in_a_stretch(transplant, model):
    demo, skill = transplant
    early = dataclasses.replace(skill, events=(GripperEvent(3, GRASP, 0.015),) + skill.events[1:])
    with pytest.raises(TransferError, match=r"stretch 0 \(samples 0\.\.3.*has 4 samples.*at least 10"):
        plan_dmp(demo, early, demo.task, model, Q_READY)


def test_skill_of_another_demonstration(transplant, model):
    demo, skill = transplant
    wrong = dataclasses.replace(skill, events=skill.events + (GripperEvent(demo.n_samples + 5, GRASP, 0.01),))
    with pytest.raises(TransferError, match="pass the demonstration the skill was learned from"):
        plan_dmp(demo, wrong, demo.task, model, Q_READY)


def test_unreachable_goal_is_a_planning_error(transplant, farmer, model):
    demo, skill = transplant
    slot = farmer.layout.slot_pose(0.0, 0.32)
    far = TaskInstance(
        {"pod": farmer.layout.pod_pose(), "slot": pin.SE3(slot.rotation, slot.translation + [1.5, 0, 0])}
    )
    with pytest.raises(PlanningError):
        plan_dmp(demo, skill, far, model, Q_READY)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n_weights_per_dim": 1}, "n_weights_per_dim"),
        ({"n_weights_per_dim": 2.5}, "n_weights_per_dim"),
        ({"dt": 0.0}, "dt"),
        ({"max_step_m": -0.001}, "max_step_m"),
        ({"max_step_rad": float("nan")}, "max_step_rad"),
        ({"min_samples": 2}, "min_samples"),
        ({"regularization": -1.0}, "regularization"),
    ],
)
def test_config_validation(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        DmpConfig(**kwargs)
