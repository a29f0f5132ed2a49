"""A task's outcome, from what cvfd observed: the hand's widths and the camera's look.

A task succeeds only when it is seen to: a transplant when the camera sees the pod
seated in the slot; a harvest when the hand held the plant until it let go over the
collection tray, and the camera, where it can see the slot, sees it empty. Everything
else is a failure with its own verdict, and nothing unobserved passes: a transplant
whose slot could not be looked at or read is :attr:`Verdict.UNOBSERVABLE`.

A harvest's slot is often hidden: the foliage of the plants above hangs in front of
it (on the default panel's 60 degree tubes from every view the camera can take until
the tube's top slot is reached). There the hand is the observer: a stem-sized grip
that held from the pull to the tray and opened there is :attr:`Verdict.PLANT_TO_TRAY`
(a success, its evidence saying the slot was not seen); a camera that does see the
slot and finds it not empty overrules the hand.

Hand evidence (:class:`~cvfd.planning.execute.ReleaseRecord`): the opening just before
a release is what the fingers still held (an object lost on the way lets them close on
nothing: a width well below the grasp's); an opening that stopped short of the one
asked for means something blocks the fingers (the pod may still be in them).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

from cvfd.perception.slot_contents import SlotContents, SlotLook
from cvfd.planning.execute import ExecutionReport


class Verdict(str, enum.Enum):
    SEATED = "seated"
    ON_RIM = "on_rim"
    MISSING = "missing"
    DROPPED = "dropped"
    STILL_HELD = "still_held"
    TOUCHED = "touched"
    SLOT_EMPTY = "slot_empty"
    PLANT_TO_TRAY = "plant_to_tray"
    SLOT_NOT_EMPTY = "slot_not_empty"
    PLANT_LOST = "plant_lost"
    UNOBSERVABLE = "unobservable"


#: The verdicts that are a task's success.
SUCCESS = frozenset({Verdict.SEATED, Verdict.SLOT_EMPTY, Verdict.PLANT_TO_TRAY})


@dataclass(frozen=True)
class TaskOutcome:
    """``verdict``; ``reason`` in words for a person; ``evidence``: the numbers it rests
    on (JSON-ready: the hand's widths in m, the look's bands and depths); ``look``: the
    camera's look (None if none could be made)."""

    verdict: Verdict
    reason: str
    evidence: dict = field(default_factory=dict)
    look: SlotLook | None = None

    @property
    def success(self) -> bool:
        return self.verdict in SUCCESS

    @property
    def recoverable(self) -> bool:
        """A pod on the rim whose place the look measured: it may be pushed in."""
        return self.verdict is Verdict.ON_RIM and self.look is not None and self.look.pod_offset_m is not None


def hand_evidence(report: ExecutionReport) -> dict:
    """The execution's gripper record as JSON-ready numbers (m), and where the robot
    felt a contact (the phases: ``pod``, ``slot``, ...)."""
    return {
        "grasps": [{"held": g.held, "width_m": round(g.width_m, 5)} for g in report.grasps],
        "releases": [
            {
                "width_before_m": round(r.width_before_m, 5),
                "target_m": round(r.target_m, 5),
                "width_after_m": round(r.width_after_m, 5),
            }
            for r in report.releases
        ],
        "contacts_felt": list(report.contacts_felt),
    }


def _evidence(report: ExecutionReport, look: SlotLook | None, look_error: str | None) -> dict:
    out: dict[str, Any] = {"hand": hand_evidence(report)}
    if look is not None:
        out["look"] = look.evidence()
    if look_error:
        out["look_error"] = look_error
    return out


def _held_then_lost(report: ExecutionReport, tolerance_m: float) -> tuple[bool, bool, str]:
    """(lost on the way, still held after the release, words) from the last grasp and
    the last release."""
    if not report.grasps or not report.releases:
        return False, False, ""
    held, release = report.grasps[-1].width_m, report.releases[-1]
    lost = release.width_before_m < held - tolerance_m
    stuck = release.width_after_m < release.target_m - tolerance_m
    words = (
        f"the fingers held {held * 1e3:.1f} mm, were at {release.width_before_m * 1e3:.1f} mm before "
        f"letting go and opened to {release.width_after_m * 1e3:.1f} mm of {release.target_m * 1e3:.1f} mm"
    )
    return lost, stuck, words


def transplant_outcome(
    report: ExecutionReport, look: SlotLook | None, tolerance_m: float, look_error: str | None = None
) -> TaskOutcome:
    """The outcome of a transplant whose motion ended (``report.completed``): the pod
    seated, on the rim, missing from the slot (dropped on the way when the hand says
    so), still in the fingers, or unobservable. ``tolerance_m``: how far a width may
    differ from another and count as the same (the grasp's epsilon)."""
    evidence = _evidence(report, look, look_error)
    lost, stuck, hand = _held_then_lost(report, tolerance_m)
    if stuck:
        return TaskOutcome(Verdict.STILL_HELD, f"the pod may still be in the fingers: {hand}", evidence, look)
    if look is None:
        return TaskOutcome(
            Verdict.UNOBSERVABLE, f"the slot could not be looked at after the task: {look_error}", evidence, look
        )
    if look.contents is SlotContents.SEATED and "slot" in report.contacts_felt:
        return TaskOutcome(
            Verdict.TOUCHED,
            "pod seen seated, but the robot felt a contact at the slot on the way "
            "in: the pod may have scraped the rim (crooked or damaged); look at it",
            evidence,
            look,
        )
    if look.contents is SlotContents.SEATED:
        seat_m = look.depth_m["seat"]
        assert seat_m is not None, "a seated verdict needs a share > 0 of the probe's points at the seat"
        return TaskOutcome(
            Verdict.SEATED, f"pod seated (seen in the slot at {seat_m * 1e3:.0f} mm inside the mouth)", evidence, look
        )
    if look.contents is SlotContents.ON_RIM:
        top = look.depth_m.get("standing", look.depth_m.get("front"))
        return TaskOutcome(
            Verdict.ON_RIM,
            f"pod not seated: something stands in the slot's mouth, its top {-top * 1e3:.0f} mm out of it"
            if top is not None and top < 0
            else "pod not seated: it stops short of its seat",
            evidence,
            look,
        )
    if look.contents is SlotContents.EMPTY:
        if lost:
            return TaskOutcome(Verdict.DROPPED, f"pod dropped on the way, the slot is empty: {hand}", evidence, look)
        return TaskOutcome(Verdict.MISSING, "pod not in the slot: the bore is empty", evidence, look)
    return TaskOutcome(
        Verdict.UNOBSERVABLE,
        "the look into the slot could not be read: " + ("; ".join(look.notes) or "no verdict"),
        evidence,
        look,
    )


def harvest_outcome(
    report: ExecutionReport, look: SlotLook | None, tolerance_m: float, look_error: str | None = None
) -> TaskOutcome:
    """The outcome of a harvest whose motion ended (see the module docstring): the plant
    held until it was let go over the tray, and the slot seen empty or hidden; else the
    plant lost on the way, the slot seen not empty, or, without the hand's record,
    unobservable (see :func:`transplant_outcome` for ``tolerance_m``)."""
    evidence = _evidence(report, look, look_error)
    lost, stuck, hand = _held_then_lost(report, tolerance_m)
    if not report.grasps or not report.releases:
        return TaskOutcome(Verdict.UNOBSERVABLE, "the hand's record has no grasp and release", evidence, look)
    if lost:
        return TaskOutcome(Verdict.PLANT_LOST, f"the plant was lost before the tray: {hand}", evidence, look)
    if stuck:
        return TaskOutcome(Verdict.STILL_HELD, f"the plant may still be in the fingers: {hand}", evidence, look)
    if look is not None and look.contents in (SlotContents.SEATED, SlotContents.ON_RIM):
        what = "the pod is still seated" if look.contents is SlotContents.SEATED else "something stands in its mouth"
        return TaskOutcome(Verdict.SLOT_NOT_EMPTY, f"the slot is not empty after the harvest: {what}", evidence, look)
    if look is not None and look.contents is SlotContents.EMPTY:
        return TaskOutcome(
            Verdict.SLOT_EMPTY, "plant held to the tray and let go there; slot seen empty", evidence, look
        )
    hidden = look_error or "; ".join(look.notes) if look is not None else look_error
    return TaskOutcome(
        Verdict.PLANT_TO_TRAY,
        f"plant held to the tray and let go there; the slot itself not seen ({hidden or 'hidden'})",
        evidence,
        look,
    )
