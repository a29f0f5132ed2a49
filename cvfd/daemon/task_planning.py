"""A slot's task motion as the daemon plans it, and the reachability map of a panel spec.

:func:`plan_slot_task` is the one place the daemon turns (skill, slot pose, pod) into a
checked motion: the task's objects, the tray and collection-tray models, the turns and
tilts to try. :func:`reachability_map` runs it for every slot of a spec at its nominal
pose from the ready pose, before any panel arrives (``cvfd panel check``): the farmer
learns which slots the active demonstrations serve and where a second demonstration is
needed. Both share the code, so the map says what a job would do with a panel that
stopped where its spec says (a panel off its pose, registered, moves the slots; the
map's verdict near the edge of reach may then differ).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Mapping, Sequence

import numpy as np
import pinocchio as pin

from cvfd.skill.demonstration import TaskKind
from cvfd.daemon.settings import CvfdConfig
from cvfd.daemon.store import TASK_KINDS
from cvfd.errors import DataError, PlanningError
from cvfd.cell.panel import PanelSpec, SlotId
from cvfd.planning.cell_model import CellModel
from cvfd.planning.planner import MotionPlan, plan_task
from cvfd.planning.robot_model import Q_READY, PandaModel
from cvfd.skill.held_path import check_straight_in_collar
from cvfd.skill.skill import Skill, SkillConfig, TaskPart, learn_skill

if TYPE_CHECKING:
    from cvfd.skill.demonstration import Demonstration

#: How much a radian of difference between two slots' axes counts against a
#: demonstration's fit, in metres of distance between their mouths (m/rad).
FIT_M_PER_RAD = 0.2


@dataclass(frozen=True)
class TaughtSkill:
    """One active demonstration of a task: its store id, its skill, and the slot pose it
    was taught on (``T_base_slot``, base frame; None if it had none)."""

    demonstration_id: int
    skill: Skill
    T_base_slot: pin.SE3 | None = None


def taught_skill(demonstration_id: int, demo: "Demonstration", config: SkillConfig = SkillConfig()) -> TaughtSkill:
    """The :class:`TaughtSkill` of a demonstration (learned with ``config``): its slot is
    the task instance's ``slot`` object."""
    return TaughtSkill(demonstration_id, learn_skill(demo, config), demo.task.objects.get("slot"))


def demonstration_fit(taught: TaughtSkill, T_base_slot: pin.SE3) -> float:
    """How far ``T_base_slot`` lies from the slot ``taught`` was shown on: distance of the
    mouths (m) plus :data:`FIT_M_PER_RAD` per radian between the axes (lower fits
    better; infinite when the demonstration has no slot)."""
    if taught.T_base_slot is None:
        return float("inf")
    d = float(np.linalg.norm(taught.T_base_slot.translation - T_base_slot.translation))
    cos = float(np.clip(taught.T_base_slot.rotation[:, 2] @ T_base_slot.rotation[:, 2], -1.0, 1.0))
    return d + FIT_M_PER_RAD * float(np.arccos(cos))


def by_fit(taught: Sequence[TaughtSkill], T_base_slot: pin.SE3) -> list[TaughtSkill]:
    """``taught`` best fitting first (:func:`demonstration_fit`; ties in the given order)."""
    return sorted(taught, key=lambda t: demonstration_fit(t, T_base_slot))


def plan_with_demonstrations(
    taught: Sequence[TaughtSkill], T_base_slot: pin.SE3, plan_one: Callable[[TaughtSkill], MotionPlan]
) -> tuple[TaughtSkill, MotionPlan]:
    """Try ``plan_one`` with each demonstration, the best fitting to ``T_base_slot``
    first, and return the first that plans with its motion. When none does, raises the
    best-fitting one's PlanningError (its type, e.g. a tray refusal, kept) with each
    other's reason appended; DataError where no demonstration is given."""
    if not taught:
        raise DataError("no active demonstration to plan with")
    errors: list[tuple[TaughtSkill, PlanningError]] = []
    for t in by_fit(taught, T_base_slot):
        try:
            return t, plan_one(t)
        except PlanningError as e:
            errors.append((t, e))
    first, error = errors[0]
    if len(errors) == 1:
        raise error
    others = "; ".join(f"demonstration {t.demonstration_id}: {e}" for t, e in errors[1:])
    error.args = (f"demonstration {first.demonstration_id} (the best fit): {error}. Also tried {others}",)
    raise error


def plan_slot_task(
    model: PandaModel,
    q_start: np.ndarray,
    skill: Skill,
    settings: CvfdConfig,
    T_base_slot: pin.SE3,
    cell: CellModel | None,
    panel: CellModel | None,
    pod_cell: int | None,
    cells_left: Sequence[int] = (),
    turns_rad: Sequence[float] | None = None,
    first: tuple[float, float] | None = None,
    collar_length_m: float | None = None,
    part: TaskPart = TaskPart.WHOLE,
    tilts_rad: Sequence[float] | None = None,
) -> MotionPlan:
    """The task's motion from joint angles ``q_start`` (7,) rad to slot ``T_base_slot``:
    a transplant of the pod in sapling-tray cell ``pod_cell`` (``cells_left``: the cells
    still holding a pod besides it), or a harvest into the collection tray when
    ``pod_cell`` is None. ``cell``: the free moves' obstacles; ``panel``: the panel's
    collars and tubes around the slot (``CellConfig.panel_model``); ``turns_rad``: the
    rolls about the slot axis to try (default ``[cell] slot_turns_rad``), each with every
    grasp tilt; ``first``: a (turn, tilt) to try first; ``collar_length_m``: the slot's
    collar (m), checked first (:func:`check_straight_in_collar`); ``part``: the whole
    task, or its pick or place (:func:`~cvfd.planning.planner.plan_task`; the place from
    ``q_start`` where the pick ends); ``tilts_rad``: the grasp tilts to try (default
    ``[cell] grasp_tilts_rad``). Raises PlanningError (with every candidate's
    reason) or DataError."""
    cell_cfg = settings.cell
    if collar_length_m is not None:
        check_straight_in_collar(skill, collar_length_m, cell_cfg.max_off_axis_in_collar_m)
    if pod_cell is None:
        objects = {"slot": T_base_slot, "tray": cell_cfg.T_base_collection_tray}
        tray, collection = None, cell_cfg.collection_tray_model(model)
    else:
        objects = {"pod": cell_cfg.T_base_pod(pod_cell), "slot": T_base_slot}
        tray, collection = cell_cfg.tray_model(model, pod_cell, left=list(cells_left)), None
    return plan_task(
        model,
        q_start,
        skill,
        objects,
        settings.planning,
        settings.time_scaling,
        cell=cell,
        panel=panel,
        turns_rad=cell_cfg.slot_turns_rad if turns_rad is None else turns_rad,
        tilts_rad=cell_cfg.grasp_tilts_rad if tilts_rad is None else tilts_rad,
        first=first,
        tray=tray,
        pod_size_m=cell_cfg.pod_size_m,
        collection=collection,
        other_ways_in=cell_cfg.ways_in,
        part=part,
        join_inside_roi=cell_cfg.join_inside_roi,
    )


@dataclass(frozen=True)
class SlotReach:
    """Whether the active demonstration of ``kind`` plans for ``slot_id`` from the ready
    pose: with which roll about the slot axis and grasp tilt (rad), and in how long
    (s); or why not (``reason``)."""

    slot_id: SlotId
    kind: str
    demonstration_id: int
    plannable: bool
    reason: str = ""
    turn_rad: float | None = None
    tilt_rad: float | None = None
    planning_s: float = 0.0

    def to_json(self) -> dict:
        return {
            "slot": list(self.slot_id),
            "kind": self.kind,
            "demonstration_id": self.demonstration_id,
            "plannable": self.plannable,
            "reason": self.reason,
            "turn_deg": None if self.turn_rad is None else float(np.degrees(self.turn_rad)),
            "tilt_deg": None if self.tilt_rad is None else float(np.degrees(self.tilt_rad)),
            "planning_s": self.planning_s,
        }


def reachability_map(
    spec: PanelSpec,
    skills: Mapping[str, Sequence[TaughtSkill]],
    settings: CvfdConfig,
    model: PandaModel | None = None,
    pod_cell: int = 0,
    slots: Sequence[SlotId] | None = None,
) -> list[SlotReach]:
    """Plan every slot of ``spec`` (or ``slots``) at its nominal pose from the ready pose
    with the demonstrations of each kind in ``skills`` (kind -> its active ones), as a
    job would (:func:`plan_with_demonstrations`: the best fitting first): the
    transplant with the pod of ``pod_cell`` and a full tray, the harvest into the
    collection tray, every other slot holding a plant (the worst a slot meets: their
    stems are obstacles, :meth:`CellConfig.stems`). One :class:`SlotReach` per (kind, slot), kinds in ``skills``'
    order; its ``demonstration_id`` is the one that served the slot (refused: the best
    fitting one)."""
    unknown = [k for k in skills if k not in TASK_KINDS]
    if unknown:
        raise DataError(f"reachability: unknown task kind(s) {unknown}; known: {list(TASK_KINDS)}")
    model = model or PandaModel()
    cell = settings.cell.cell_model(model, spec)
    full_tray = [c for c in range(settings.cell.n_pod_cells) if c != pod_cell]
    out = []
    for kind, taught in skills.items():
        for sid in slots if slots is not None else spec.slot_ids():
            T = spec.nominal_slot_pose(sid)
            # The worst the slot will meet: every other slot holding a plant.
            panel = settings.cell.panel_model(model, spec, sid, T, settings.cell.stems(kind, spec.slot_ids()))

            def plan_one(t: TaughtSkill) -> MotionPlan:
                return plan_slot_task(
                    model,
                    Q_READY,
                    t.skill,
                    settings,
                    T,
                    cell,
                    panel,
                    pod_cell if kind == TaskKind.TRANSPLANT else None,
                    full_tray,
                    collar_length_m=spec.tube_of(sid).collar_length_m,
                )

            t0 = time.perf_counter()
            try:
                used, motion = plan_with_demonstrations(taught, T, plan_one)
            except (PlanningError, DataError) as e:
                best = by_fit(taught, T)[0].demonstration_id if taught else -1
                out.append(SlotReach(sid, kind, best, False, str(e), planning_s=time.perf_counter() - t0))
                continue
            out.append(
                SlotReach(
                    sid,
                    kind,
                    used.demonstration_id,
                    True,
                    turn_rad=motion.turn_rad,
                    tilt_rad=motion.tilt_rad,
                    planning_s=time.perf_counter() - t0,
                )
            )
    return out


def render_map(spec: PanelSpec, reach: list[SlotReach]) -> str:
    """The map as text: per task kind, the tubes as columns and the slots as rows (top
    slot first, as the panel stands), ``ok`` (or ``#ID``, the demonstration that serves
    it, when several were tried) or ``--``; then each refusal's reason."""
    lines = []
    for kind in dict.fromkeys(r.kind for r in reach):
        mine = {r.slot_id: r for r in reach if r.kind == kind}
        demos = sorted({r.demonstration_id for r in mine.values()})
        several = len(demos) > 1
        served = sum(r.plannable for r in mine.values())
        which = f"demonstration{'s' if several else ''} {', '.join(str(d) for d in demos)}"
        lines.append(
            f"{kind} ({which}): {served} of {len(mine)} slots of panel {spec.name!r}"
            + (" (each served slot shows the demonstration that serves it)" if several else "")
        )
        lines.append("  slot " + "".join(f"{'tube ' + str(i):>8}" for i in range(len(spec.tubes))))
        for j in reversed(range(max(t.n_slots for t in spec.tubes))):
            cells = []
            for i in range(len(spec.tubes)):
                r = mine.get((i, j))
                if r is None:  # no such slot in this tube (or not mapped)
                    cells.append("")
                else:
                    cells.append((f"#{r.demonstration_id}" if several else "ok") if r.plannable else "--")
            lines.append(f"  {j:>4} " + "".join(f"{c:>8}" for c in cells))
        for r in mine.values():
            if not r.plannable:
                lines.append(f"  slot ({r.slot_id[0]}, {r.slot_id[1]}): {r.reason}")
    return "\n".join(lines)
