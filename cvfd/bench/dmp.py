"""The Cartesian DMP baseline: one dynamical movement primitive per demonstrated stretch.

The standard way to generalise one demonstration to new object poses (Ude et al.
2014, ``movement_primitives.dmp.CartesianDMP``): fit a DMP to the demonstrated TCP
poses, give it the new start and goal, roll it out. "One primitive per object phase",
refined so that every gripper action happens at rest where the demonstration did it:

**Stretches.** The demonstration's samples are cut at every gripper event and at its
end: stretch ``k`` runs from sample ``e[k-1]`` (``0`` for the first) to ``e[k]``, both
included, where ``e`` are the event indices followed by the last sample (a transplant:
start -> grasp, grasp -> release, release -> end). If the last event is the last
sample, there is no final stretch. A stretch's *action* is the event it ends at (none
for the last), with the width the demonstration settled at: the ``gripper_width_m`` of
the skill's key pose at that sample (the event's own width if no key pose is there).

**The stretch's object** (whose pose moves its goal), decided from the end sample ``e``:

1. the object phase that has a key pose at sample ``e`` (always the case for a
   gripper event: learn_skill makes events key poses and refuses events outside
   every ROI; usually also for the last sample);
2. otherwise the nearest object whose ROI sphere (the phase's ``radius_m`` around the
   object's demonstrated pose) holds the demonstrated TCP position at ``e``;
3. otherwise (the demonstration ends in free space) the last phase with a key pose at
   or before ``e``, i.e. the object the hand dealt with last, else the first phase.

**Each stretch's DMP.** ``CartesianDMP(execution_time=1)`` imitates the stretch's TCP
poses on normalised time ``(t - t_a) / (t_e - t_a)``, then is configured with
``start`` = where the previous stretch ended (the robot's TCP ``model.fk(q_start)`` for
the first) and ``goal`` = the demonstrated end pose moved with its object,
``T'_w_obj T_base_obj^-1 T_base_tcp[e]``. The open-loop rollout (step ``dt``) is thinned
to poses at most ``max_step_m`` / ``max_step_rad`` apart; since a DMP reaches its goal
only asymptotically, the goal itself is the last pose (the residual left by the
rollout is kept in :attr:`DmpStretch.residual_m` / ``residual_rad``).
:func:`cvfd.bench.motion.plan_pose_sequences` then follows the poses with the same
RMRC, time scaling and 1 kHz check as cvfd.

DMP poses are ``[x, y, z, qw, qx, qy, qz]`` (scalar-first quaternion, pytransform3d's
convention); cvfd's :func:`cvfd.screw.se3.pose_to_xyz_quat` is scalar-last, so the
conversion here goes through rotation matrices and flips signs for continuity.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from cvfd.errors import ConfigError, TransferError
from cvfd.bench.motion import PoseStretch, plan_pose_sequences
from cvfd.planning.planner import MotionPlan
from cvfd.planning.robot_model import PandaModel
from cvfd.planning.sclerp_rmrc import RmrcConfig
from cvfd.planning.timescale import TimeScalingConfig
from cvfd.skill.demonstration import Demonstration, TaskInstance
from cvfd.skill.gripper_events import GripperAction
from cvfd.skill.skill import ObjectPhase, Skill


@dataclass(frozen=True)
class DmpConfig:
    """Options of the DMP baseline (SI units).

    Attributes
    ----------
    n_weights_per_dim : int
        Basis functions of each DMP's forcing term per dimension (3 position, 3
        rotation).
    dt : float
        Step of the open-loop rollout in normalised time (the stretch lasts 1), so
        ``1 / dt`` steps per stretch before thinning.
    max_step_m, max_step_rad : float
        The rollout is thinned to TCP poses at most this far apart (m, rad).
    min_samples : int
        A stretch needs at least this many demonstration samples to fit a DMP.
    regularization : float
        Ridge coefficient of the weight regression (``imitate``); 0 = plain least squares.
    """

    n_weights_per_dim: int = 20
    dt: float = 0.002
    max_step_m: float = 0.005
    max_step_rad: float = float(np.radians(3.0))
    min_samples: int = 10
    regularization: float = 0.0

    def __post_init__(self) -> None:
        def need(ok: bool, what: str) -> None:
            if not ok:
                raise ConfigError(f"DMP baseline: {what}")

        n = self.n_weights_per_dim
        need(
            isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n >= 2,
            f"n_weights_per_dim must be an integer >= 2, got {n!r}",
        )
        need(
            np.isfinite(self.dt) and 0.0 < self.dt <= 0.1,
            f"dt must be in (0, 0.1] (normalised time; the stretch lasts 1), got {self.dt}",
        )
        need(np.isfinite(self.max_step_m) and self.max_step_m > 0.0, f"max_step_m must be > 0, got {self.max_step_m}")
        need(
            np.isfinite(self.max_step_rad) and self.max_step_rad > 0.0,
            f"max_step_rad must be > 0, got {self.max_step_rad}",
        )
        m = self.min_samples
        need(
            isinstance(m, (int, np.integer)) and not isinstance(m, bool) and m >= 3,
            f"min_samples must be an integer >= 3, got {m!r}",
        )
        need(
            np.isfinite(self.regularization) and self.regularization >= 0.0,
            f"regularization must be >= 0, got {self.regularization}",
        )


@dataclass(frozen=True)
class DmpStretch:
    """One stretch of the DMP baseline: demonstration samples ``first..last`` (both
    included), its object, the gripper action at its end, the DMP's start and goal
    (world frame), the thinned rollout (``poses``, from start to goal), and how far the
    rollout's last state was from the goal (m, rad) before the goal was appended."""

    first: int
    last: int
    object_name: str
    action: GripperAction | None
    gripper_width_m: float | None
    T_base_start: pin.SE3
    T_base_goal: pin.SE3
    poses: tuple[pin.SE3, ...]
    residual_m: float
    residual_rad: float

    def to_pose_stretch(self) -> PoseStretch:
        return PoseStretch(self.poses, self.object_name, self.action, self.gripper_width_m)


# -- pose conversions (scalar-first quaternions, as movement_primitives wants) -----------


def _to_pqs(poses) -> np.ndarray:
    """(N, 7) ``[x, y, z, qw, qx, qy, qz]`` with sign-continuous quaternions."""
    out = np.empty((len(poses), 7))
    for i, T in enumerate(poses):
        q = pin.Quaternion(np.asarray(T.rotation))
        q.normalize()
        out[i, :3] = T.translation
        out[i, 3:] = (q.w, q.x, q.y, q.z)
        if i > 0 and np.dot(out[i, 3:], out[i - 1, 3:]) < 0.0:
            out[i, 3:] *= -1.0
    return out


def _from_pq(v: np.ndarray) -> pin.SE3:
    w, x, y, z = v[3:] / np.linalg.norm(v[3:])
    return pin.SE3(pin.Quaternion(w, x, y, z).toRotationMatrix(), np.array(v[:3], dtype=float))


def _aligned(q: np.ndarray, ref: np.ndarray) -> np.ndarray:
    return -q if np.dot(q, ref) < 0.0 else q


def _distance(A: pin.SE3, B: pin.SE3) -> tuple[float, float]:
    """Translation (m) and rotation angle (rad) between two poses."""
    dR = A.rotation.T @ B.rotation
    angle = float(np.arccos(np.clip(0.5 * (np.trace(dR) - 1.0), -1.0, 1.0)))
    return float(np.linalg.norm(B.translation - A.translation)), angle


def _thinned(Y: np.ndarray, max_step_m: float, max_step_rad: float) -> list[pin.SE3]:
    """Rollout states (N, 7) as poses, keeping a state whenever the next one would be
    farther than the limits from the last kept one; first and last always kept."""
    P, Q = Y[:, :3], Y[:, 3:] / np.linalg.norm(Y[:, 3:], axis=1, keepdims=True)
    keep = [0]
    for i in range(1, len(Y)):
        j = keep[-1]
        d = np.linalg.norm(P[i] - P[j])
        a = 2.0 * np.arccos(np.clip(abs(np.dot(Q[i], Q[j])), 0.0, 1.0))
        if (d > max_step_m or a > max_step_rad) and i - 1 > j:
            keep.append(i - 1)
    if keep[-1] != len(Y) - 1:
        keep.append(len(Y) - 1)
    return [_from_pq(Y[i]) for i in keep]


# -- which object each stretch belongs to ----------------------------------------------------


def _phase_of(skill: Skill, demo: Demonstration, index: int) -> ObjectPhase:
    """The stretch rule of the module doc: key pose at ``index``, else ROI, else last engaged."""
    for phase in skill.phases:
        if any(kp.sample_index == index for kp in phase.key_poses):
            return phase
    p = demo.T_base_tcp[index].translation
    inside = [
        (float(np.linalg.norm(p - demo.task.objects[ph.object_name].translation)), n, ph)
        for n, ph in enumerate(skill.phases)
    ]
    inside = [c for c in inside if c[0] <= c[2].radius_m]
    if inside:
        return min(inside, key=lambda c: (c[0], c[1]))[2]
    before = [ph for ph in skill.phases if any(kp.sample_index <= index for kp in ph.key_poses)]
    if before:
        return max(before, key=lambda ph: max(kp.sample_index for kp in ph.key_poses if kp.sample_index <= index))
    return skill.phases[0]


def _check_inputs(demo: Demonstration, skill: Skill, task: TaskInstance) -> None:
    if not skill.phases:
        raise TransferError(
            "the skill has no object phases, so no stretch can be tied to an object; "
            "learn it again from a demonstration with its task objects"
        )
    needed = skill.object_names
    lacking = [n for n in needed if n not in demo.task.objects]
    if lacking:
        raise TransferError(
            f"the demonstration has no pose for {lacking} (it has {demo.task.names}); the DMP baseline moves "
            f"each stretch's goal with its object from where it was demonstrated, so it needs the poses of "
            f"{needed}: import the demonstration with --objects"
        )
    missing = [n for n in needed if n not in task.objects]
    if missing:
        raise TransferError(
            f"the new task instance has no pose for {missing}; the skill needs {needed}, got {task.names}"
        )
    n = demo.n_samples
    bad = sorted(
        {e.index for e in skill.events if not 0 <= e.index < n}
        | {kp.sample_index for ph in skill.phases for kp in ph.key_poses if not 0 <= kp.sample_index < n}
    )
    if bad:
        raise TransferError(
            f"the skill refers to samples {bad[:5]} but the demonstration has {n} samples (0..{n - 1}); "
            "pass the demonstration the skill was learned from"
        )


# -- the baseline ----------------------------------------------------------------------


def dmp_stretches(
    demo: Demonstration, skill: Skill, task: TaskInstance, T_base_start: pin.SE3, config: DmpConfig = DmpConfig()
) -> list[DmpStretch]:
    """The DMP rollouts of every stretch (see the module doc), from TCP pose ``T_base_start``.

    Raises
    ------
    TransferError
        The demonstration or the new task lacks an object the skill needs, the skill was
        not learned from ``demo``, or a stretch has fewer than ``config.min_samples``
        samples.
    """
    from movement_primitives.dmp import CartesianDMP  # heavy import; only for this baseline

    _check_inputs(demo, skill, task)
    n = demo.n_samples
    events = sorted(skill.events, key=lambda e: e.index)
    ends = [e.index for e in events]
    if not ends or ends[-1] != n - 1:
        ends.append(n - 1)
    event_at = {e.index: e for e in events}
    key_width = {
        kp.sample_index: kp.gripper_width_m for ph in skill.phases for kp in ph.key_poses if kp.action is not None
    }
    t = demo.t
    out: list[DmpStretch] = []
    first, T_from = 0, T_base_start
    for k, last in enumerate(ends):
        count = last - first + 1
        ev = event_at.get(last)
        what = f"the {ev.action.value} at sample {last}" if ev is not None else f"the end (sample {last})"
        if count < config.min_samples:
            raise TransferError(
                f"DMP stretch {k} (samples {first}..{last}, t = {t[first]:.2f}..{t[last]:.2f} s, ending at {what}) "
                f"has {count} samples; a DMP needs at least {config.min_samples}: record the demonstration with "
                "the arm moving (or resting) between gripper actions, or lower DmpConfig.min_samples"
            )
        phase = _phase_of(skill, demo, last)
        name = phase.object_name
        T_goal = task.objects[name] * demo.task.objects[name].inverse() * demo.T_base_tcp[last]

        Y = _to_pqs(demo.T_base_tcp[first : last + 1])
        tn = (t[first : last + 1] - t[first]) / (t[last] - t[first])
        dmp = CartesianDMP(execution_time=1.0, dt=config.dt, n_weights_per_dim=int(config.n_weights_per_dim))
        dmp.imitate(tn, Y, regularization_coefficient=config.regularization)
        start, goal = _to_pqs([T_from])[0], _to_pqs([T_goal])[0]
        # Start and goal quaternions in the demonstration's hemispheres (q and -q are the
        # same rotation; the DMP's quaternion error is sign-sensitive at the margins).
        start[3:], goal[3:] = _aligned(start[3:], Y[0, 3:]), _aligned(goal[3:], Y[-1, 3:])
        dmp.configure(start_y=start, goal_y=goal)
        _, Yr = dmp.open_loop()
        if not np.all(np.isfinite(Yr)):
            raise TransferError(
                f"DMP stretch {k} ({name}): the rollout diverged; try fewer weights "
                "(DmpConfig.n_weights_per_dim) or some regularization"
            )
        poses = _thinned(Yr, config.max_step_m, config.max_step_rad)
        poses[0] = T_from
        res_m, res_rad = _distance(poses[-1], T_goal)
        if len(poses) > 1 and res_m <= config.max_step_m and res_rad <= config.max_step_rad:
            poses[-1] = T_goal  # close: the goal takes the last rollout pose's place
        else:
            poses.append(T_goal)
        width = None
        if ev is not None:
            width = key_width.get(last, ev.width_m)
        out.append(
            DmpStretch(
                first,
                last,
                name,
                None if ev is None else ev.action,
                width,
                T_from,
                T_goal,
                tuple(poses),
                res_m,
                res_rad,
            )
        )
        first, T_from = last, T_goal
    return out


def plan_dmp(
    demo: Demonstration,
    skill: Skill,
    task: TaskInstance,
    model: PandaModel,
    q_start: np.ndarray,
    rmrc: RmrcConfig = RmrcConfig(),
    time_scaling: TimeScalingConfig = TimeScalingConfig(),
    n_weights_per_dim: int | None = None,
    config: DmpConfig = DmpConfig(),
) -> MotionPlan:
    """The Cartesian DMP baseline's motion for ``task`` from joint angles ``q_start``
    (7,) rad: one step per stretch (see the module doc), each ending at rest where its
    gripper action (``PlannedStep.action``) is due. ``n_weights_per_dim``, if given,
    overrides ``config.n_weights_per_dim``.

    Raises
    ------
    TransferError
        See :func:`dmp_stretches`.
    PlanningError
        A rollout pose cannot be reached, or the time-scaled motion breaks a limit at
        1 kHz (from :func:`~cvfd.bench.motion.plan_pose_sequences`).
    ConfigError
        ``n_weights_per_dim`` is out of range.
    """
    if n_weights_per_dim is not None:
        config = dataclasses.replace(config, n_weights_per_dim=n_weights_per_dim)
    q_start = np.asarray(q_start, dtype=float)
    stretches = dmp_stretches(demo, skill, task, model.fk(q_start), config)
    return plan_pose_sequences(
        model, q_start, [s.to_pose_stretch() for s in stretches], rmrc, time_scaling, label="dmp"
    )
