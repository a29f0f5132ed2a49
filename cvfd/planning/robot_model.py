"""The Panda's kinematic and collision model (pinocchio + example-robot-data, coal).

The URDF and meshes are files of the installed ``example-robot-data`` distribution
(version 6 ships no Python loader); they are found through ``importlib.metadata``,
never through the network or a fixed path. The finger joints are locked
(``buildReducedModel``), which leaves the 7-DoF arm. The TCP is ``panda_hand_tcp``:
the point between the fingertips, where the pod or stem is held.

Jacobians are in the TCP's LOCAL frame (body twist ``[v, w]``, pinocchio's order),
which matches ``log6(T_base_tcp^-1 T_base_goal)``, the body error the planner corrects.
"""

from __future__ import annotations

import importlib.metadata
from functools import cached_property
from pathlib import Path

import numpy as np
import pinocchio as pin

from cvfd.errors import ConfigError
from cvfd.planning.limits import PANDA_LIMITS, JointLimits
from cvfd.skill.demonstration import TCP_FRAME

_ERD = "example-robot-data"
_PANDA_DIR = "cmeel.prefix/share/example-robot-data/robots/panda_description"
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")

#: Franka's "ready" configuration: elbow up, hand pointing down (rad).
Q_READY = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])


def panda_description_files() -> tuple[Path, Path, Path]:
    """Paths of the Panda URDF, its SRDF, and the ``package://`` root for meshes."""
    try:
        dist = importlib.metadata.distribution(_ERD)
    except importlib.metadata.PackageNotFoundError as e:
        raise ConfigError(
            f"the Python package {_ERD!r} is not installed; it carries the Panda's URDF. "
            "Run the README's set-up command."
        ) from e
    # locate_file is typed as returning a SimplePath; an installed wheel's is a pathlib.Path.
    urdf = Path(str(dist.locate_file(f"{_PANDA_DIR}/urdf/panda.urdf")))
    srdf = Path(str(dist.locate_file(f"{_PANDA_DIR}/srdf/panda.srdf")))
    share = Path(str(dist.locate_file("cmeel.prefix/share")))
    if not urdf.is_file():
        raise ConfigError(f"{_ERD} is installed but has no Panda URDF at {urdf}")
    return urdf, srdf, share


class PandaModel:
    """7-DoF Panda arm with the hand, fingers locked at ``finger_width_m``.

    Not thread-safe: one ``pin.Data`` per instance; make one model per thread.
    """

    def __init__(self, finger_width_m: float = 0.04, limits: JointLimits = PANDA_LIMITS):
        #: The fingers' opening the collision model has (m).
        self.finger_width_m = float(finger_width_m)
        urdf, self._srdf, self._share = panda_description_files()
        self._urdf = urdf
        full = pin.buildModelFromUrdf(str(urdf))
        q_full = pin.neutral(full)
        for name in FINGER_JOINTS:
            jid = full.getJointId(name)
            q_full[full.joints[jid].idx_q] = finger_width_m / 2.0
        self._full = full
        self._q_full_locked = q_full
        lock = [full.getJointId(n) for n in FINGER_JOINTS]
        self.model = pin.buildReducedModel(full, lock, q_full)
        self.data = self.model.createData()
        self.tcp_id = self.model.getFrameId(TCP_FRAME)
        self.limits = limits
        if self.model.nq != 7:
            raise ConfigError(f"expected a 7-DoF arm after locking the fingers, got {self.model.nq}")

    @property
    def nq(self) -> int:
        return self.model.nq

    def fk(self, q: np.ndarray) -> pin.SE3:
        """``T_base_tcp`` for joint angles ``q`` (7,), rad."""
        pin.framesForwardKinematics(self.model, self.data, q)
        return pin.SE3(self.data.oMf[self.tcp_id])  # copy: oMf is overwritten by the next call

    def fk_frame(self, q: np.ndarray, frame: str) -> pin.SE3:
        """``T_base_frame`` of any frame of the model (``panda_hand``, ``panda_link8``...)."""
        fid = self.model.getFrameId(frame)
        if fid >= self.model.nframes:
            raise ConfigError(f"the Panda model has no frame {frame!r}")
        pin.framesForwardKinematics(self.model, self.data, q)
        return pin.SE3(self.data.oMf[fid])

    def fk_jacobian(self, q: np.ndarray) -> tuple[pin.SE3, np.ndarray]:
        """``T_base_tcp`` and the (6, 7) body Jacobian of the TCP (LOCAL frame)."""
        # computeJointJacobians also runs forward kinematics (computeFrameJacobian does
        # not leave the joint placements in data, so the frame could not be placed).
        pin.computeJointJacobians(self.model, self.data, q)
        T = pin.updateFramePlacement(self.model, self.data, self.tcp_id)
        J = pin.getFrameJacobian(self.model, self.data, self.tcp_id, pin.LOCAL)
        return pin.SE3(T), J

    @cached_property
    def collision(self) -> tuple[pin.GeometryModel, pin.GeometryData]:
        """Collision geometry of the reduced arm with the self-collision pairs that the
        SRDF does not disable (coal, through pinocchio). Loaded on first use (~10 ms)."""
        geom_full = pin.buildGeomFromUrdf(self._full, str(self._urdf), pin.COLLISION, package_dirs=[str(self._share)])
        lock = [self._full.getJointId(n) for n in FINGER_JOINTS]
        _, geom = pin.buildReducedModel(self._full, geom_full, lock, self._q_full_locked)
        geom.addAllCollisionPairs()
        if self._srdf.is_file():
            pin.removeCollisionPairs(self.model, geom, str(self._srdf))
        return geom, pin.GeometryData(geom)

    def self_collision(self, q: np.ndarray) -> bool:
        """True if the arm touches itself at ``q``."""
        geom, gdata = self.collision
        return bool(pin.computeCollisions(self.model, self.data, geom, gdata, q, True))
