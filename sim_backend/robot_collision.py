"""The simulated Panda's collision geometry and checks (for :class:`sim_backend.robot.SimRobot`).

:class:`ArmCollision` places the URDF's collision geometry of links 1-7, the hand and the fingers (at the width the
gripper set) by forward kinematics, and tests it, with the objects the hand holds, against
:meth:`World.collision_objects`: broad phase on axis-aligned boxes in numpy, narrow phase ``coal.collide`` on the
overlapping pairs only. ``panda_link0`` is not tested (the base is bolted down). :func:`joint_travel`,
:func:`commands_within_bound` and :func:`step_within_bound` bound the motion of any point of the arm between two
checks. SI units (rad, m).

Design notes: docs/design/simulated-robot.md
"""

from __future__ import annotations

from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin

from cvfd.errors import ConfigError
from cvfd.planning.robot_model import FINGER_JOINTS, panda_description_files
from cvfd.skill.demonstration import TCP_FRAME
from sim_backend.hand import FingerGeometry
from sim_backend.world import World

#: Joints of the arm (the model's first 7 configuration entries).
ARM_DOF = 7
#: The frame the gripper, the camera and held objects are placed in.
HAND_FRAME = "panda_hand"
#: Links whose geometry is never tested against the world (the base is bolted down).
STATIC_LINKS = ("panda_link0",)


@dataclass(frozen=True)
class Contact:
    """A robot part touching a world object at ``t_s`` (simulated time, s)."""

    t_s: float
    robot_part: str
    world_object: str


@dataclass(frozen=True)
class HeldContact:
    """An object held by the gripper touching a world object at ``t_s`` (s)."""

    t_s: float
    held_object: str
    world_object: str


@dataclass(frozen=True)
class Bodies:
    """The boxes checked against the world: the arm's G geometries, then H held
    objects. ``centre``, ``half`` (B, 3) in each body's frame, ``half_diag`` (B,),
    ``distal`` (7, B): moved by arm joint i; ``T_hand_held`` (H, 4, 4)."""

    geometries: list
    centre: np.ndarray
    half: np.ndarray
    half_diag: np.ndarray
    distal: np.ndarray
    held_names: list[str]
    held_geometries: list
    T_hand_held: np.ndarray


# -------------------------------------------------------------------------- geometry


def _obb_to_aabb(T: np.ndarray, centre: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box (lo, hi), each (..., 3), of local boxes ``centre``/``half``
    (..., 3) placed by homogeneous transforms ``T`` (..., 4, 4)."""
    R = T[..., :3, :3]
    c = np.einsum("...ij,...j->...i", R, centre) + T[..., :3, 3]
    h = np.einsum("...ij,...j->...i", np.abs(R), half)
    return c - h, c + h


def _local_box(geometry) -> tuple[np.ndarray, np.ndarray]:
    """Centre and half extents (3,) of a coal geometry's box in its own frame."""
    geometry.computeLocalAABB()
    lo = np.array(geometry.aabb_local.min_, dtype=float)
    hi = np.array(geometry.aabb_local.max_, dtype=float)
    return (lo + hi) / 2.0, (hi - lo) / 2.0


def _coal_transform(T: np.ndarray) -> coal.Transform3s:
    return coal.Transform3s(np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]))


class _WorldSnapshot:
    """The world's collision objects with their base-frame boxes, valid for one
    ``World.version`` (rebuilt when something else moved)."""

    def __init__(self, world: World, box_cache: dict[str, tuple[object, np.ndarray, np.ndarray]]):
        self.names: list[str] = []
        self.geometries: list[object] = []
        self.transforms: list[coal.Transform3s] = []
        lo, hi = [], []
        for name, geometry, T_base_obj in world.collision_objects():
            cached = box_cache.get(name)
            if cached is None or cached[0] is not geometry:
                cached = (geometry, *_local_box(geometry))
                box_cache[name] = cached
            T = T_base_obj.homogeneous
            a, b = _obb_to_aabb(T, cached[1], cached[2])
            self.names.append(name)
            self.geometries.append(geometry)
            self.transforms.append(_coal_transform(T))
            lo.append(a)
            hi.append(b)
        self.lo = np.array(lo).reshape(-1, 3)
        self.hi = np.array(hi).reshape(-1, 3)

    def overlapping(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Indices (M, 2) of (query box, world object) pairs whose boxes overlap;
        ``lo``, ``hi`` (Q, 3) the query boxes."""
        if not len(self.names) or not len(lo):
            return np.zeros((0, 2), dtype=int)
        # Coarse pass on the union of the query boxes: most of the world is far away.
        near = ((self.lo <= hi.max(axis=0)) & (self.hi >= lo.min(axis=0))).all(axis=1).nonzero()[0]
        if not len(near):
            return np.zeros((0, 2), dtype=int)
        hit = ((lo[:, None, :] <= self.hi[near][None]) & (hi[:, None, :] >= self.lo[near][None])).all(axis=2)
        pairs = np.argwhere(hit)
        pairs[:, 1] = near[pairs[:, 1]]
        return pairs


class _ArmGeometry:
    """The collision geometry of links 1-7, hand and fingers, on the full model."""

    def __init__(self, model: pin.Model, geom_model: pin.GeometryModel):
        keep = [g for g in geom_model.geometryObjects if model.frames[g.parentFrame].name not in STATIC_LINKS]
        self.link_names = [model.frames[g.parentFrame].name for g in keep]
        self.geometries = [g.geometry for g in keep]
        self.joint_ids = sorted({int(g.parentJoint) for g in keep})  # joints whose placement is read
        slot = {j: i for i, j in enumerate(self.joint_ids)}
        self.joint_slot = np.array([slot[int(g.parentJoint)] for g in keep])
        self.arm_joint_slot = np.array([slot[j] for j in range(1, ARM_DOF + 1)])
        for j in range(1, ARM_DOF + 1):
            if model.joints[j].shortname() != "JointModelRZ":
                raise ConfigError(f"the Panda model's joint {j} does not turn about its z axis")
        self.T_joint_geom = np.array([g.placement.homogeneous for g in keep])  # (G, 4, 4)
        boxes = [_local_box(g.geometry) for g in keep]
        self.centre = np.array([c for c, _ in boxes])  # (G, 3) in the geometry frames
        self.half = np.array([h for _, h in boxes])  # (G, 3)
        self.half_diag = np.linalg.norm(self.half, axis=1)  # (G,)
        # distal[i, g]: geometry g moves when arm joint i + 1 turns (serial chain; the
        # finger joints 8, 9 hang off joint 7).
        parent = np.array([int(g.parentJoint) for g in keep])
        self.distal = parent[None, :] >= np.arange(1, ARM_DOF + 1)[:, None]  # (7, G)


# ---------------------------------------------------------------------- the checks


class ArmCollision:
    """The Panda's collision geometry (the URDF's, fingertips sized by ``fingers``),
    placed by forward kinematics and tested against a :class:`World`.

    Caches the world's boxes until ``World.version`` changes and each object's local
    box while its geometry stays the same object."""

    def __init__(self, fingers: FingerGeometry):
        urdf, _, share = panda_description_files()
        self._model = pin.buildModelFromUrdf(str(urdf))
        self._data = self._model.createData()
        geom = pin.buildGeomFromUrdf(self._model, str(urdf), pin.COLLISION, package_dirs=[str(share)])
        fingers.apply(self._model, geom)
        self.arm = _ArmGeometry(self._model, geom)
        self._finger_idx_q = [self._model.joints[self._model.getJointId(n)].idx_q for n in FINGER_JOINTS]
        self._hand_joint, self._T_joint_hand = self._frame_on_joint(HAND_FRAME)
        _, T_joint_tcp = self._frame_on_joint(TCP_FRAME)
        self._hand_slot = self.arm.joint_ids.index(self._hand_joint)
        #: ``panda_hand_tcp`` (between the fingertips) in the ``panda_hand`` frame (4, 4).
        self.T_hand_tcp = np.linalg.solve(self._T_joint_hand, T_joint_tcp)
        self._q_full = pin.neutral(self._model)

        self._box_cache: dict[str, tuple[object, np.ndarray, np.ndarray]] = {}
        self._snapshot: _WorldSnapshot | None = None
        self._snapshot_version = -1
        self._req = coal.CollisionRequest()
        self._res = coal.CollisionResult()

    def _frame_on_joint(self, frame: str) -> tuple[int, np.ndarray]:
        fid = self._model.getFrameId(frame)
        f = self._model.frames[fid]
        return int(f.parentJoint), np.array(f.placement.homogeneous)

    def placements(self, q: np.ndarray, finger_width_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Collision geometry poses (G, 4, 4), ``T_base_hand`` (4, 4) and the poses of
        the joints the geometry hangs on (J, 4, 4, in ``_ArmGeometry.joint_ids`` order)
        at ``q`` (7,) rad, the fingers ``finger_width_m`` apart."""
        qf = self._q_full
        qf[:ARM_DOF] = q
        half = finger_width_m / 2.0
        for i in self._finger_idx_q:
            qf[i] = half
        pin.forwardKinematics(self._model, self._data, qf)
        oMi = self._data.oMi
        T_joint = np.array([oMi[j].homogeneous for j in self.arm.joint_ids])
        T_geom = T_joint[self.arm.joint_slot] @ self.arm.T_joint_geom
        T_hand = T_joint[self._hand_slot] @ self._T_joint_hand
        return T_geom, T_hand, T_joint

    def _world_snapshot(self, world: World) -> _WorldSnapshot:
        if self._snapshot is None or world.version != self._snapshot_version:
            self._snapshot = _WorldSnapshot(world, self._box_cache)
            self._snapshot_version = world.version
        return self._snapshot

    def move_held(self, world: World, T_base_hand: np.ndarray, attached: dict[str, np.ndarray]) -> None:
        """Held objects (name -> ``T_hand_obj`` (4, 4)) follow the hand; the snapshot
        stays valid (they are not in it)."""
        if not attached:
            return
        fresh = world.version == self._snapshot_version
        for name, T_hand_obj in attached.items():
            world.move(name, pin.SE3(T_base_hand @ T_hand_obj))
        if fresh:
            self._snapshot_version = world.version

    def _collide(self, snapshot: _WorldSnapshot, geometry, T: np.ndarray, w: int) -> bool:
        self._res.clear()
        return (
            coal.collide(
                geometry, _coal_transform(T), snapshot.geometries[w], snapshot.transforms[w], self._req, self._res
            )
            > 0
        )

    def bodies(self, world: World, attached: dict[str, np.ndarray]) -> Bodies:
        """What moves with the arm for the collision checks: the arm's geometry and the
        held objects ``attached`` (name -> ``T_hand_obj``; fixed during one stream: the
        gripper does not act meanwhile)."""
        arm = self.arm
        names = list(attached)
        if not names:
            return Bodies(arm.geometries, arm.centre, arm.half, arm.half_diag, arm.distal, [], [], np.zeros((0, 4, 4)))
        held = [world.objects[n] for n in names]
        boxes = [self._held_box(o) for o in held]
        return Bodies(
            geometries=arm.geometries + [o.coal_geometry() for o in held],
            centre=np.concatenate([arm.centre, np.array([c for c, _ in boxes])]),
            half=np.concatenate([arm.half, np.array([h for _, h in boxes])]),
            half_diag=np.concatenate([arm.half_diag, np.linalg.norm([h for _, h in boxes], axis=1)]),
            distal=np.concatenate([arm.distal, np.ones((ARM_DOF, len(held)), dtype=bool)], axis=1),
            held_names=names,
            held_geometries=[o.coal_geometry() for o in held],
            T_hand_held=np.array([attached[n] for n in names]),
        )

    def check(
        self,
        world: World,
        q: np.ndarray,
        finger_width_m: float,
        t_s: float,
        bodies: Bodies,
        held_log: list[HeldContact],
    ) -> tuple[list[Contact], np.ndarray]:
        """Test the arm at ``q`` (fingers ``finger_width_m`` apart, and what it holds)
        against ``world``; log the held objects' contacts.

        Returns the robot's contacts with the world (empty: free) and, for the motion
        bound of the next interval, ``r`` (7,) m: for each arm joint, an upper bound
        of the distance from its axis to any point of what it moves."""
        T_geom, T_hand, T_joint = self.placements(q, finger_width_m)
        snapshot = self._world_snapshot(world)
        arm = self.arm
        G = len(arm.geometries)
        T_all = np.concatenate([T_geom, T_hand @ bodies.T_hand_held]) if bodies.held_names else T_geom
        lo, hi = _obb_to_aabb(T_all, bodies.centre, bodies.half)  # (B, 3) each

        contacts: list[Contact] = []
        for b, w in snapshot.overlapping(lo, hi):
            if not self._collide(snapshot, bodies.geometries[b], T_all[b], w):
                continue
            if b < G:
                contact = Contact(t_s, arm.link_names[b], snapshot.names[w])
                if contact not in contacts:
                    contacts.append(contact)
            else:
                held_log.append(HeldContact(t_s, bodies.held_names[b - G], snapshot.names[w]))

        # Distances from the joint axes: each box's centre plus its half diagonal
        # bounds every point of it.
        axes = T_joint[arm.arm_joint_slot]  # (7, 4, 4): joint i turns about its z axis
        rel = ((lo + hi) / 2.0)[None] - axes[:, None, :3, 3]  # (7, B, 3)
        along = np.einsum("jbk,jk->jb", rel, axes[:, :3, 2])
        off_axis = np.sqrt(np.maximum(np.einsum("jbk,jbk->jb", rel, rel) - along * along, 0.0)) + bodies.half_diag
        radius = np.where(bodies.distal, off_axis, 0.0).max(axis=1)
        return contacts, radius

    def _held_box(self, obj) -> tuple[np.ndarray, np.ndarray]:
        """Centre and half extents (3,) of a held object's box in its own frame (cached)."""
        geometry = obj.coal_geometry()
        cached = self._box_cache.get(obj.name)
        if cached is None or cached[0] is not geometry:
            cached = (geometry, *_local_box(geometry))
            self._box_cache[obj.name] = cached
        return cached[1], cached[2]


# ------------------------------------------------------------ motion between checks
#
# A point at distance ``r_i`` from joint i's axis moves ``r_i |dq_i|`` when joint i
# turns ``dq_i``; ``r_i`` depends only on the joints after i, and changes by no more
# than the motion itself, so with the distances ``r`` measured at the last check
# (:meth:`ArmCollision.check`), ``sum_i |dq_i| (r_i + b) <= b`` keeps every point of
# the arm and of what it holds within ``b`` of where it was (``|dq_i|``: the joint's
# path length, summed over the commands in between).


def joint_travel(stream: np.ndarray) -> np.ndarray:
    """Each joint's path length (n, 7) rad from the first sample of ``stream`` (n, 7)
    to each sample."""
    return np.concatenate([np.zeros((1, ARM_DOF)), np.cumsum(np.abs(np.diff(stream, axis=0)), axis=0)])


def commands_within_bound(travel: np.ndarray, radius: np.ndarray, bound_m: float) -> int:
    """How many of the next commands can be passed before the next check: ``travel``
    (m, 7) the joints' path lengths from the last check to each of the next m commands,
    ``radius`` (7,) m as :meth:`ArmCollision.check` returned it, ``bound_m`` the
    largest motion allowed between two checks. 0: even the next command moves more."""
    fits = np.flatnonzero(travel @ (radius + bound_m) <= bound_m)
    # The bound grows with k: the fitting commands are the first ones.
    return int(fits[-1]) + 1 if len(fits) else 0


def step_within_bound(
    q_from: np.ndarray, q_to: np.ndarray, radius: np.ndarray, bound_m: float
) -> tuple[np.ndarray, bool]:
    """For a command that moves more than ``bound_m``: the next configuration to check
    on the straight joint-space way from ``q_from`` to ``q_to`` (7,) rad, at most
    ``bound_m`` further (``radius`` measured at ``q_from``), and whether it is ``q_to``."""
    remaining = q_to - q_from
    need = float(np.abs(remaining) @ (radius + bound_m))
    f = min(1.0, bound_m / need) if need > 0.0 else 1.0
    if f >= 1.0:
        return q_to.copy(), True
    return q_from + f * remaining, False
