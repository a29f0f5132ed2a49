"""Skills: one demonstration, segmented into constant screws, transferred to a new slot.

A :class:`Demonstration` (TCP poses in the base frame, joints, gripper width; read and
written as MCAP by :mod:`~cvfd.skill.demo_io`) is segmented
(:mod:`~cvfd.skill.segmentation`), its regions of interest and gripper events found,
and :func:`learn_skill` makes the :class:`Skill` that :func:`transfer` places on a new
task instance.
"""

from cvfd.skill.demo_io import read_demonstration, write_demonstration
from cvfd.skill.demonstration import Demonstration, TaskInstance, TaskKind
from cvfd.skill.skill import Skill, SkillConfig, learn_skill, transfer

__all__ = [
    "Demonstration",
    "Skill",
    "SkillConfig",
    "TaskInstance",
    "TaskKind",
    "learn_skill",
    "read_demonstration",
    "transfer",
    "write_demonstration",
]
