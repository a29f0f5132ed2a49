"""Joining the demonstration where the arm already stands inside an object's region of interest.

A phase's first key pose is where the demonstration entered the object's region of
interest (the sphere of :mod:`cvfd.skill.roi`): the free-space move goes there, and the
demonstrated screws take over. Where the arm already stands inside that sphere (after a
harvest the camera looked at the slot from in front of the panel, and the next slot is
a neighbour), going out to the demonstration's entry only to come back in along its
first screw is wasted motion (about 0.3 s a harvest). :func:`joined_entry` moves the
entry along the phase's first screw to its point nearest the TCP; the free-space move
goes there (checked against the cell and the phase's object as any way in), and the rest
of that screw is followed as demonstrated: the remainder of a constant screw from one of
its points is the same screw, so every motion from the join on is the demonstration's.

Units: m, rad; poses ``T_base_*`` in the robot base frame.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pinocchio as pin

from cvfd.skill.skill import PlanWaypoint

#: Points of the first screw compared (its share 0..1 in equal steps): a 0.12 m screw
#: is searched in 3 mm steps, finer than anything the free-space move's check resolves.
JOIN_SAMPLES = 41
#: A join this close to the entry (m) keeps the entry itself.
MIN_JOIN_M = 0.005


def screw_point(T_base_from: pin.SE3, T_base_to: pin.SE3, share: float) -> pin.SE3:
    """The pose ``share`` (0..1) of the way along the constant screw from ``T_base_from``
    to ``T_base_to`` (ScLERP)."""
    twist = pin.log6(T_base_from.inverse() * T_base_to).vector
    return T_base_from * pin.exp6(pin.Motion(share * twist))


def joined_entry(T_base_tcp: pin.SE3, entry: PlanWaypoint, following: PlanWaypoint) -> PlanWaypoint:
    """``entry`` (a phase's first key pose) moved along the demonstrated screw to
    ``following`` (the phase's next key pose) to the screw's point nearest the position
    of ``T_base_tcp`` (where the arm's TCP is when it sets out), where that TCP lies
    inside the phase's region of interest (``entry.roi_centre_m``, ``roi_radius_m``).

    Returned unchanged: a waypoint that does not enter a phase, one with a gripper
    action (it must be reached as taught), one whose phase has no later key pose, or
    whose ROI is not known; a TCP outside the ROI; a nearest point within
    :data:`MIN_JOIN_M` of the entry."""
    if (
        not entry.enters_phase
        or entry.action is not None
        or following.enters_phase
        or entry.roi_centre_m is None
        or np.linalg.norm(T_base_tcp.translation - entry.roi_centre_m) >= entry.roi_radius_m
    ):
        return entry
    shares = np.linspace(0.0, 1.0, JOIN_SAMPLES)
    points = [screw_point(entry.T_base_tcp, following.T_base_tcp, float(a)) for a in shares]
    distances = [float(np.linalg.norm(T.translation - T_base_tcp.translation)) for T in points]
    best = int(np.argmin(distances))
    if np.linalg.norm(points[best].translation - entry.T_base_tcp.translation) < MIN_JOIN_M:
        return entry
    return replace(entry, T_base_tcp=points[best])
