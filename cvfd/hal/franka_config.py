"""Options of the Franka Panda / Franka Hand backend (``[hal.franka]`` in the config).

Kept apart from :mod:`cvfd.hal.franka` so that a configuration naming the real robot
can be read and checked on a machine without the driver installed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from cvfd.errors import ConfigError
from cvfd.typed_config import check_number

#: Drivers :mod:`cvfd.hal.franka` knows: panda-python (libfranka 0.9.2, the Panda /
#: FER) and pylibfranka (libfranka >= 0.15, the FR3 only).
DRIVERS = ("panda-python", "pylibfranka")
#: The Panda's rated payload (kg): the most the flange may carry besides the hand.
PANDA_PAYLOAD_KG = 3.0
#: Collision thresholds above this are refused (N, Nm): far above any contact the
#: arm should survive, so a larger number is a typo (libfranka accepts it silently).
MAX_COLLISION_THRESHOLD = 200.0
#: Largest distance between the trajectory's start and the arm that a config may
#: allow (rad): more than this would hide a plan made for another configuration.
MAX_START_TOLERANCE_RAD = 0.05
#: Joint stiffness above this is refused (Nm/rad): a guard against typos, over three
#: times libfranka's example values; the robot checks its own range on top.
MAX_JOINT_IMPEDANCE_NM_PER_RAD = 10000.0
#: Range of the gripper-width sampling rate while teaching (Hz).
GRIPPER_SAMPLE_HZ_RANGE = (1.0, 200.0)
#: Longest teaching session the joint log holds (s), 1 kHz samples of ~250 bytes.
MAX_GUIDING_S = 3600.0


def _floats(name: str, values, n: int) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"hal.franka.{name}: expected {n} numbers, got {values!r}") from e
    if len(out) != n or not all(math.isfinite(v) for v in out):
        raise ConfigError(f"hal.franka.{name}: expected {n} finite numbers, got {values!r}")
    return out


def _number(name: str, value, lo: float, hi: float, lo_open: bool = False) -> float:
    return check_number(f"hal.franka.{name}", value, lo, hi, low_open=lo_open)


@dataclass(frozen=True)
class FrankaConfig:
    """How to reach the arm and its hand, and how the arm guards itself.

    Attributes
    ----------
    robot_ip : str
        Address of the arm's controller on the FCI network (the robot's "shop floor"
        interface, not Desk's); required when ``hal.robot = "franka"``.
    driver : str
        ``"panda-python"`` (default; ``pip install panda-python``: libfranka 0.9.2,
        the Panda / FER) or ``"pylibfranka"`` (Franka's own binding of libfranka
        >= 0.15, which serves the FR3 only; cvfd has no FR3 backend yet).
    realtime : bool
        True: refuse to move unless the process gets realtime scheduling (libfranka's
        ``RealtimeConfig.kEnforce``; needs a PREEMPT_RT kernel and an rtprio limit).
        False (default): run at normal priority; a busy machine may then abort motions
        with ``communication_constraints_violation``.
    max_speed_factor : float
        The cap: the fraction in (0, 1] of the Panda's joint velocity, acceleration and
        jerk limits a trajectory may use (default 1.0: the published limits). A
        trajectory above it is refused before anything moves, never re-timed. Motions
        are planned at ``[time_scaling] speed_factor``, which must not exceed it
        (:func:`cvfd.config.load_config` refuses such a file).
    start_tolerance_rad : float
        Largest difference (rad, any joint) between a trajectory's first command and
        the arm's measured position; default 1e-3, at most 0.05. Within it the
        difference is faded out over ``start_blend_s`` (see :mod:`cvfd.hal.franka_motion`).
    start_blend_s : float
        Time (s) over which that start difference is blended out; default 0.2.
    joint_impedance_nm_per_rad : tuple of 7 floats
        Stiffness of the robot's internal joint impedance controller, which tracks the
        streamed positions (Nm/rad, per joint; 0 to 10000 here, the robot checks its
        own range).
        Default: libfranka's example values (3000, 3000, 3000, 2500, 2500, 2000, 2000).
    lower_torque_thresholds_nm, upper_torque_thresholds_nm : tuple of 7 floats
        Per joint (Nm): above the lower one the robot reports a contact, above the
        upper one its collision reflex stops the arm (``FaultKind.COLLISION``).
        Defaults: libfranka's example values (20, 20, 18, 18, 16, 14, 12) for both.
    lower_force_thresholds_n, upper_force_thresholds_n : tuple of 6 floats
        The same at the end effector: forces x, y, z (N), then torques about x, y, z
        (Nm). Defaults (20, 20, 20, 25, 25, 25) for both.
    load_mass_kg : float
        What the flange carries besides the Franka Hand (whose mass Desk's end-effector
        setting already holds): the wrist D415 and its mount. Default 0.0; at most
        the Panda's 3 kg payload.
    load_com_m : tuple of 3 floats
        Centre of mass of that load in the flange frame (m).
    load_inertia_kgm2 : tuple of 9 floats
        Its inertia tensor about its centre of mass, 3x3 row-major (kg m^2);
        symmetric, non-negative diagonal.
    gripper_sample_hz : float
        How often the hand's width is read while teaching (Hz, 1 to 200; default 50):
        the hand reports slowly and each read holds the interpreter, so a modest rate
        is interpolated onto the 1 kHz joint stream.
    max_guiding_s : float
        Longest teaching session recorded (s; default 600): the driver's joint log
        keeps this many seconds of 1 kHz samples, older ones are dropped.
    """

    robot_ip: str = ""
    driver: str = "panda-python"
    realtime: bool = False
    max_speed_factor: float = 1.0
    start_tolerance_rad: float = 1e-3
    start_blend_s: float = 0.2
    joint_impedance_nm_per_rad: tuple = (3000.0, 3000.0, 3000.0, 2500.0, 2500.0, 2000.0, 2000.0)
    lower_torque_thresholds_nm: tuple = (20.0, 20.0, 18.0, 18.0, 16.0, 14.0, 12.0)
    upper_torque_thresholds_nm: tuple = (20.0, 20.0, 18.0, 18.0, 16.0, 14.0, 12.0)
    lower_force_thresholds_n: tuple = (20.0, 20.0, 20.0, 25.0, 25.0, 25.0)
    upper_force_thresholds_n: tuple = (20.0, 20.0, 20.0, 25.0, 25.0, 25.0)
    load_mass_kg: float = 0.0
    load_com_m: tuple = (0.0, 0.0, 0.0)
    load_inertia_kgm2: tuple = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    gripper_sample_hz: float = 50.0
    max_guiding_s: float = 600.0

    def __post_init__(self) -> None:
        if not isinstance(self.robot_ip, str):
            raise ConfigError(f"hal.franka.robot_ip: expected a host name or address, got {self.robot_ip!r}")
        if self.driver not in DRIVERS:
            raise ConfigError(
                f"hal.franka.driver = {self.driver!r}: choose one of {list(DRIVERS)} (panda-python for the Panda / FER)"
            )
        if not isinstance(self.realtime, bool):
            raise ConfigError(f"hal.franka.realtime: expected true or false, got {self.realtime!r}")
        _number("max_speed_factor", self.max_speed_factor, 0.0, 1.0, lo_open=True)
        _number("start_tolerance_rad", self.start_tolerance_rad, 0.0, MAX_START_TOLERANCE_RAD)
        _number("start_blend_s", self.start_blend_s, 0.0, 10.0, lo_open=True)
        _number("load_mass_kg", self.load_mass_kg, 0.0, PANDA_PAYLOAD_KG)
        _number("gripper_sample_hz", self.gripper_sample_hz, *GRIPPER_SAMPLE_HZ_RANGE)
        _number("max_guiding_s", self.max_guiding_s, 1.0, MAX_GUIDING_S)
        for lower, upper, n in (
            ("lower_torque_thresholds_nm", "upper_torque_thresholds_nm", 7),
            ("lower_force_thresholds_n", "upper_force_thresholds_n", 6),
        ):
            lo, hi = _floats(lower, getattr(self, lower), n), _floats(upper, getattr(self, upper), n)
            if not all(0.0 < a <= b <= MAX_COLLISION_THRESHOLD for a, b in zip(lo, hi)):
                raise ConfigError(
                    f"hal.franka.{lower} / {upper}: each pair needs 0 < lower <= upper <= "
                    f"{MAX_COLLISION_THRESHOLD:g}, got {lo} and {hi}"
                )
            object.__setattr__(self, lower, lo)
            object.__setattr__(self, upper, hi)
        stiffness = _floats("joint_impedance_nm_per_rad", self.joint_impedance_nm_per_rad, 7)
        if not all(0.0 <= k <= MAX_JOINT_IMPEDANCE_NM_PER_RAD for k in stiffness):
            raise ConfigError(
                f"hal.franka.joint_impedance_nm_per_rad: each in [0, {MAX_JOINT_IMPEDANCE_NM_PER_RAD:g}] "
                f"Nm/rad, got {stiffness}"
            )
        object.__setattr__(self, "joint_impedance_nm_per_rad", stiffness)
        object.__setattr__(self, "load_com_m", _floats("load_com_m", self.load_com_m, 3))
        inertia = _floats("load_inertia_kgm2", self.load_inertia_kgm2, 9)
        symmetric = all(
            math.isclose(inertia[3 * i + j], inertia[3 * j + i], abs_tol=1e-9) for i in range(3) for j in range(3)
        )
        if not symmetric or min(inertia[0], inertia[4], inertia[8]) < 0.0:
            raise ConfigError(
                f"hal.franka.load_inertia_kgm2: a 3x3 inertia tensor (row-major) must be symmetric "
                f"with a non-negative diagonal, got {inertia}"
            )
        object.__setattr__(self, "load_inertia_kgm2", inertia)
