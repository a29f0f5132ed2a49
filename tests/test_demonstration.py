import numpy as np
import pinocchio as pin
import pytest

from cvfd.errors import DemonstrationError
from cvfd.skill.demonstration import Demonstration, TaskInstance

POSE = pin.SE3.Identity()
TASK = TaskInstance({"pod": POSE})


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(t=[], T_base_tcp=[]), "at least 2 samples"),
        (dict(t=[0.0], T_base_tcp=[POSE]), "at least 2 samples"),
        (dict(t=[0.0, 0.0, 0.1], T_base_tcp=[POSE] * 3), "strictly increase"),
        (dict(t=[0.0, np.nan], T_base_tcp=[POSE] * 2), "NaN"),
        (dict(t=[0.0, 0.1], T_base_tcp=[POSE]), "1 TCP poses for 2"),
        (dict(t=[0.0, 0.1], T_base_tcp=[POSE] * 2, q=np.zeros((2, 6))), "shape"),
        (dict(t=[0.0, 0.1], T_base_tcp=[POSE] * 2, q=np.full((2, 7), np.nan)), "NaN"),
        (dict(t=[0.0, 0.1], T_base_tcp=[POSE] * 2, gripper_width=[0.01, -0.01]), "finite and >= 0"),
    ],
)
def test_bad_demonstrations_are_refused(kwargs, message):
    with pytest.raises(DemonstrationError, match=message):
        Demonstration(task=TASK, **kwargs)


def test_task_instance_moved_and_unknown_object():
    T = pin.SE3(np.eye(3), np.array([0.1, 0, 0]))
    moved = TASK.moved("pod", T)
    assert np.allclose(moved.objects["pod"].translation, [0.1, 0, 0])
    assert np.allclose(TASK.objects["pod"].translation, 0)  # the original is untouched
    with pytest.raises(DemonstrationError, match="no object 'slot'"):
        TASK.moved("slot", T)
