"""The options of the time scaling (:func:`cvfd.planning.timescale.time_scale`), one typed
config object with units and defaults; :mod:`cvfd.planning.timescale` re-exports it.

Units: seconds, rad; the limits' fractions are unitless.
"""

from __future__ import annotations

from dataclasses import dataclass

from cvfd.planning.blend import BlendConfig
from cvfd.planning.limits import CONTROL_PERIOD_S

#: The parameterisations :func:`cvfd.planning.timescale.spline_knots` knows.
PARAMETERISATIONS = ("path", "arc_length")


@dataclass(frozen=True)
class TimeScalingConfig:
    """Options of :func:`time_scale`.

    Attributes
    ----------
    speed_factor : float, in (0, 1], default 0.5
        Fraction of the robot's dynamic limits the trajectory may use: velocity,
        acceleration and jerk limits all become ``v * f``, ``a * f``, ``j * f``
        (the positions are untouched). The duration grows by somewhat less than
        ``1 / f`` where acceleration or jerk, not velocity, dominates.
    safety_margin : float, in (0, 1], default 0.98
        Fraction of the (speed-scaled) limits the profile plans to reach, so that the
        finite-difference check at 1 kHz passes despite sampling and rounding. The
        trajectory is *verified* against the speed-scaled limits without the margin.
        With ``tighten`` each law is measured at 1 kHz, so 2 % of room is enough: on
        176 tasks of the default and 8 random panels every plan at 0.98 was 1.3-2.3 %
        shorter than at 0.95 (none slowed by the check's retries). The robot's
        physical reserve is the speed factor (a real cell runs at most
        ``[hal.franka] max_speed_factor``), not this.
    control_period_s : float, default :data:`CONTROL_PERIOD_S` (0.001 s)
        Period of the command stream: segment durations are rounded up to whole
        multiples of it and the verification samples at
        ``1 / control_period_s``.
    tighten : bool, default True
        After the conservative chain-rule bound, measure the peaks the segment's command
        stream actually reaches (finite differences at the control rate, as verified)
        and compress its time law uniformly in time (``s_d k``, ``s_dd k^2``,
        ``s_ddd k^3``) until the tightest joint quantity meets the margin.
    tighten_passes : int, default 4
        At most this many measurements per segment (the finite differences do not
        scale exactly like ``k, k^2, k^3``, so a compression may miss the margin either
        way); the fastest measured rates within the margin are kept, and the passes
        stop once they are within ``tighten_tolerance`` of it.
    tighten_tolerance : float, default 0.01
        Relative distance to the margin at which tightening stops.
    max_retries : int, default 4
        How often a segment that fails the 1 kHz verification is slowed and re-planned
        before :class:`TrajectoryLimitError` is raised.
    retry_time_factor : float, in (0, 1), default 0.9
        Uniform time compression factor of one retry (at most; a retry slows the
        segment by more when its measured excess asks for it).
    still_tolerance_rad : float, default 1e-9
        A path whose joints all stay within this of their first waypoint (rad) is
        "no motion": a zero-duration segment.
    join_tolerance_rad : float, default 1e-6
        Largest joint jump allowed between the end of one path and the start of the
        next (rad); the segments are executed back to back.
    join_dwell_periods : int, default 2
        Control periods the robot holds still between two segments (2 ms by default).
        Two periods keep every finite-difference stencil (velocity 2 commands, jerk 4)
        from spanning the motions of both segments, so each segment meets the limits in
        the stream exactly as it was measured alone; with 0 the segments touch and a
        jerk peak across a join is left to the verification and its retries.
    bound_grid : int, default 12
        Candidate values per axis when splitting the joint limits between the terms of
        the chain rule (see :func:`path_rate_limits`).
    parameterisations : tuple of str, default ("arc_length",)
        The parameters of each segment's curve its time law is planned along (see
        :func:`~cvfd.planning.timescale.spline_knots`); the fastest is kept. With the TOPP-RA law the parameter
        hardly matters (the law follows the curve, not its parameter): on 12 plans of
        the benchmark's slowest trials, adding ``"path"`` changed no motion's duration
        by more than 0.1 % and doubled the time scaling's cost.
    topp_law : bool, default True
        Also plan each segment with the time-optimal law under the velocity and
        acceleration limits (TOPP-RA), smoothed to the jerk limit
        (:mod:`cvfd.planning.topp_law`), and keep it where it is the fastest.
    topp_gridpoints : int, default 100
        Parameters along the segment at which TOPP-RA enforces the limits (>= 10),
        spaced evenly along the joints' arc length; between them the 1 kHz measurement
        and compression keep the law within the limits. On 12 of the benchmark's
        slowest plans, 100 points made the motions 0.2 % longer on average than 200
        (2 % at most) for two thirds of the time scaling's cost (about 5 ms a segment
        on this machine). TOPP-RA is skipped where the single law is within
        :data:`~cvfd.planning.timescale.TOPP_GAIN_FACTOR` of a lower bound (a straight joint line).
    topp_jerk_share : float, in (0, 1], default 0.8
        Share of the jerk limit the smoothed acceleration jumps of the TOPP-RA law may
        use; the rest is left to the chain rule's other jerk terms.
    blend_joins : bool, default True
        Where the caller allows it (no gripper action at a key pose), pass the join of two
        segments without stopping: one curve and one TOPP-RA law over both
        (:mod:`cvfd.planning.blend`), the corner rounded within the tolerances below.
    blend_tolerance_m, blend_tolerance_rad : float, default 3e-4 m, 3.5e-3 rad
        How far the rounded corner may leave the segments' own curves (TCP position,
        rotation angle): 0.3 mm and 0.2 degrees.
    blend_axis_tolerance_m, blend_axis_tolerance_rad : float, default 1e-4 m, 1e-3 rad
        The same between two demonstrated screws, where a slot's or a tray's axis matters
        (the ScLERP planner's own waypoint tolerance).
    """

    speed_factor: float = 0.5
    safety_margin: float = 0.98
    control_period_s: float = CONTROL_PERIOD_S
    tighten: bool = True
    tighten_passes: int = 4
    tighten_tolerance: float = 0.01
    max_retries: int = 4
    retry_time_factor: float = 0.9
    still_tolerance_rad: float = 1e-9
    join_tolerance_rad: float = 1e-6
    join_dwell_periods: int = 2
    bound_grid: int = 12
    parameterisations: tuple = ("arc_length",)
    topp_law: bool = True
    topp_gridpoints: int = 100
    topp_jerk_share: float = 0.8
    blend_joins: bool = True
    blend_tolerance_m: float = 3e-4
    blend_tolerance_rad: float = 3.5e-3
    blend_axis_tolerance_m: float = 1e-4
    blend_axis_tolerance_rad: float = 1e-3

    @property
    def blending(self) -> BlendConfig:
        """The options of :func:`cvfd.planning.blend.blend_joins` these give."""
        return BlendConfig(
            self.blend_joins,
            self.blend_tolerance_m,
            self.blend_tolerance_rad,
            self.blend_axis_tolerance_m,
            self.blend_axis_tolerance_rad,
        )

    def __post_init__(self) -> None:
        def need(ok: bool, what: str) -> None:
            if not ok:
                raise ValueError(f"time scaling: {what}")

        need(0.0 < self.speed_factor <= 1.0, f"speed_factor must be in (0, 1], got {self.speed_factor}")
        need(0.0 < self.safety_margin <= 1.0, f"safety_margin must be in (0, 1], got {self.safety_margin}")
        need(self.control_period_s > 0.0, f"control_period_s must be > 0, got {self.control_period_s}")
        need(self.tighten_passes >= 1, f"tighten_passes must be >= 1, got {self.tighten_passes}")
        need(0.0 < self.tighten_tolerance < 1.0, f"tighten_tolerance must be in (0, 1), got {self.tighten_tolerance}")
        need(self.max_retries >= 0, f"max_retries must be >= 0, got {self.max_retries}")
        need(0.0 < self.retry_time_factor < 1.0, f"retry_time_factor must be in (0, 1), got {self.retry_time_factor}")
        need(self.still_tolerance_rad >= 0.0, f"still_tolerance_rad must be >= 0, got {self.still_tolerance_rad}")
        need(self.join_tolerance_rad >= 0.0, f"join_tolerance_rad must be >= 0, got {self.join_tolerance_rad}")
        need(self.join_dwell_periods >= 0, f"join_dwell_periods must be >= 0, got {self.join_dwell_periods}")
        need(self.bound_grid >= 2, f"bound_grid must be >= 2, got {self.bound_grid}")
        object.__setattr__(self, "parameterisations", tuple(self.parameterisations))
        need(
            len(self.parameterisations) > 0 and set(self.parameterisations) <= set(PARAMETERISATIONS),
            f"parameterisations must be some of {list(PARAMETERISATIONS)}, got {list(self.parameterisations)}",
        )
        need(isinstance(self.topp_law, bool), f"topp_law must be true or false, got {self.topp_law!r}")
        need(
            int(self.topp_gridpoints) == self.topp_gridpoints and self.topp_gridpoints >= 10,
            f"topp_gridpoints must be an integer >= 10, got {self.topp_gridpoints}",
        )
        need(0.0 < self.topp_jerk_share <= 1.0, f"topp_jerk_share must be in (0, 1], got {self.topp_jerk_share}")
        need(isinstance(self.blend_joins, bool), f"blend_joins must be true or false, got {self.blend_joins!r}")
        try:
            self.blending
        except ValueError as e:
            need(False, str(e))
