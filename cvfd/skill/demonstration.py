"""A kinesthetic demonstration and the task instance it was shown on.

A demonstration holds what a real workstation records while the farmer guides the arm:
timestamps, joint angles, the gripper's width, and the TCP poses (forward kinematics
of the Panda to ``panda_hand_tcp``). A demonstration imported from a motion tracker
has poses only: no joints and no gripper signal.

Shapes and units: ``t`` (N,) s, strictly increasing; ``q`` (N, 7) rad or None;
``gripper_width`` (N,) m or None; ``T_base_tcp`` N poses (SE3), robot base frame.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import pinocchio as pin

from cvfd.errors import DemonstrationError
from cvfd.screw.batch import poses_to_arrays


#: Joint names of the arm, in the order of ``Demonstration.q``'s columns.
ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
#: The frame whose poses a demonstration records: between the fingertips, where the
#: pod or stem is held (see :mod:`cvfd.skill.segmentation` for why this point).
TCP_FRAME = "panda_hand_tcp"


class ArmKinematics(Protocol):
    """What the skill layer needs of a robot model (``cvfd.planning.PandaModel`` is one):
    forward kinematics to :data:`TCP_FRAME` and the joint position limits."""

    limits: Any  # has q_min and q_max, arrays (7,) in rad

    def fk(self, q: np.ndarray) -> pin.SE3: ...


class TaskKind(enum.StrEnum):
    """What a demonstration shows and what a robot task does; the member is its value
    wherever a string is expected (the store, JSON, messages)."""

    TRANSPLANT = "transplant"
    HARVEST = "harvest"
    OTHER = "other"


@dataclass(frozen=True)
class TaskInstance:
    """Poses of the task objects by name (``pod``, ``slot``, ``tray``, ...), robot base frame.

    May be empty: a motion recorded without its objects can be segmented, not transferred."""

    objects: dict[str, pin.SE3]

    def __post_init__(self) -> None:
        for name, T in self.objects.items():
            if not isinstance(name, str) or not name:
                raise DemonstrationError(f"object names must be non-empty strings, got {name!r}")
            if not isinstance(T, pin.SE3):
                raise DemonstrationError(f"object {name!r}: pose must be a pinocchio SE3")

    @property
    def names(self) -> list[str]:
        return list(self.objects)

    def moved(self, name: str, T_new_old: pin.SE3) -> "TaskInstance":
        """A copy with object ``name`` moved by ``T_new_old`` (left multiplication)."""
        if name not in self.objects:
            raise DemonstrationError(f"no object {name!r} in the task instance ({self.names})")
        objects = dict(self.objects)
        objects[name] = T_new_old * objects[name]
        return TaskInstance(objects)


@dataclass(frozen=True)
class Demonstration:
    """One demonstration; validated on construction (raises DemonstrationError)."""

    t: np.ndarray
    T_base_tcp: tuple[pin.SE3, ...]
    task: TaskInstance
    kind: TaskKind = TaskKind.OTHER
    q: np.ndarray | None = None
    gripper_width: np.ndarray | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=float)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "T_base_tcp", tuple(self.T_base_tcp))
        n = len(t)
        if t.ndim != 1 or n < 2:
            raise DemonstrationError(f"a demonstration needs at least 2 samples, got {n}")
        if not np.all(np.isfinite(t)):
            raise DemonstrationError("timestamps contain NaN or infinity")
        if np.any(np.diff(t) <= 0.0):
            k = int(np.argmax(np.diff(t) <= 0.0))
            raise DemonstrationError(
                f"timestamps must strictly increase; sample {k + 1} (t = {t[k + 1]:.6f} s) "
                f"does not come after sample {k} (t = {t[k]:.6f} s)"
            )
        if len(self.T_base_tcp) != n:
            raise DemonstrationError(f"{len(self.T_base_tcp)} TCP poses for {n} timestamps")
        P, Q = poses_to_arrays(self.T_base_tcp)
        if not (np.all(np.isfinite(P)) and np.all(np.isfinite(Q))):
            raise DemonstrationError("TCP poses contain NaN or infinity")
        if self.q is not None:
            q = np.asarray(self.q, dtype=float)
            if q.shape != (n, 7):
                raise DemonstrationError(f"joint angles must have shape ({n}, 7), got {q.shape}")
            if not np.all(np.isfinite(q)):
                raise DemonstrationError("joint angles contain NaN or infinity")
            object.__setattr__(self, "q", q)
        if self.gripper_width is not None:
            w = np.asarray(self.gripper_width, dtype=float)
            if w.shape != (n,):
                raise DemonstrationError(f"gripper widths must have shape ({n},), got {w.shape}")
            if not np.all(np.isfinite(w)) or np.any(w < 0.0):
                raise DemonstrationError("gripper widths must be finite and >= 0 m")
            object.__setattr__(self, "gripper_width", w)
        object.__setattr__(self, "kind", TaskKind(self.kind))

    @property
    def n_samples(self) -> int:
        return len(self.t)

    @property
    def duration(self) -> float:
        """Seconds from first to last sample."""
        return float(self.t[-1] - self.t[0])

    def positions(self) -> np.ndarray:
        """TCP positions, shape (N, 3), metres."""
        return np.array([T.translation for T in self.T_base_tcp])
