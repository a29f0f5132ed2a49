"""The simulated fingertips as a parameter (sim_backend.hand): the arm's collision
geometry, the gripper's pads and the bench follow them."""

from __future__ import annotations

import numpy as np
import pytest

from cvfd.errors import ConfigError
from cvfd.hal.types import FaultKind
from cvfd.planning.robot_model import Q_READY, PandaModel
from sim_backend.gripper import SimGripper
from sim_backend.hand import FingerGeometry
from sim_backend.robot import SimRobot, SimRobotConfig
from sim_backend.world import World
from test_sim_robot import POD_SIZE_M, T_ready_tcp, at_tcp, box_object, planned


@pytest.fixture(scope="module")
def model() -> PandaModel:
    return PandaModel()


def robot_with(fingers: FingerGeometry, *objects) -> SimRobot:
    world = World()
    for obj in objects:
        world.add(obj)
    return SimRobot(world, config=SimRobotConfig(fingers=fingers))


@pytest.mark.parametrize("extra_length_m", [0.0, 0.010, -0.005])
def test_fingertip_length_moves_where_the_fingers_touch_a_box_below(model, extra_length_m):
    # The box's top is 3 cm beyond the TCP; the standard tips reach 9.5 mm beyond it.
    robot = robot_with(
        FingerGeometry(extra_length_m=extra_length_m),
        box_object("box", (0.12, 0.12, 0.04), at_tcp(model, (0.0, 0.0, 0.05))),
    )
    result = robot.execute(planned(model, Q_READY, (0.0, 0.0, -0.10)))
    assert result.fault is not None and result.fault.kind == FaultKind.COLLISION.value
    drop_m = T_ready_tcp(model).translation[2] - robot.T_base_tcp().translation[2]
    expected = 0.0205 - extra_length_m
    assert expected - 0.0011 <= drop_m <= expected + 1e-9


def test_a_thicker_fingertip_hits_a_post_the_standard_one_passes(model):
    # Fingers open (80 mm): the left tip's outer face is 40 + 15.2 mm off the closing
    # plane. A post 3 mm outside it, swept past along the hand's x.
    post_y_m = 0.040 + 0.0152 + 0.003 + 0.001
    sweep = planned(model, Q_READY, T_ready_tcp(model).rotation @ np.array([0.06, 0.0, 0.0]))
    outcome = {}
    for extra in (0.0, 0.005):
        robot = robot_with(
            FingerGeometry(extra_thickness_m=extra),
            box_object("post", (0.002, 0.002, 0.007), at_tcp(model, (0.03, post_y_m, 0.0))),
        )
        outcome[extra] = robot.execute(sweep)
    assert outcome[0.0].completed, outcome[0.0].fault
    assert outcome[0.005].fault is not None and "post" in str(outcome[0.005].fault)


def test_longer_pads_grasp_a_pod_beyond_the_standard_fingertips(model):
    # A pod starting 10.5 mm beyond the TCP: past the standard pads (9.5 mm).
    held = {}
    for extra in (0.0, 0.010):
        world = World()
        world.add(box_object("pod0", POD_SIZE_M, at_tcp(model, (0.0, 0.0, 0.0105 + POD_SIZE_M[2] / 2)), kind="pod"))
        gripper = SimGripper(SimRobot(world, config=SimRobotConfig(fingers=FingerGeometry(extra_length_m=extra))))
        held[extra] = gripper.grasp(0.015, epsilon_inner_m=0.002, epsilon_outer_m=0.002).held
    assert held == {0.0: False, 0.010: True}


@pytest.mark.parametrize(
    "kw",
    [
        {"extra_thickness_m": -0.013},
        {"extra_length_m": -0.016},
        {"extra_length_m": float("nan")},
        {"extra_length_m": 0.2},
    ],
)
def test_finger_geometry_refuses_what_is_not_a_finger(kw):
    with pytest.raises(ValueError, match="finger geometry"):
        FingerGeometry(**kw)


def test_bench_config_names_a_bad_finger_geometry():
    from cvfd.bench.paper import BenchConfig

    assert BenchConfig(finger_extra_m=(0.01, 0.0)).fingers == FingerGeometry(0.01, 0.0)
    with pytest.raises(ConfigError, match="extra_thickness_m"):
        BenchConfig(finger_extra_m=(0.0, -0.02))
