"""The daemon's own options (the ``[daemon]`` and ``[cell]`` sections of the
configuration) and :class:`CvfdConfig`, the whole configuration: one field per section.

Units are in the names (``_m`` metres, ``_s`` seconds). The cell geometry is what cvfd
knows of the workcell's furniture without looking: where the sapling tray's cells and
the collection tray are (measured once when the cell is commissioned).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np
import pinocchio as pin

from cvfd.skill.demonstration import TaskKind
from cvfd.calibration.drift import MountCheckConfig
from cvfd.cell.layout import CellLayout
from cvfd.bus.transport import BusConfig
from cvfd.errors import ConfigError, DataError
from cvfd.hal.factory import HalConfig
from cvfd.cell.panel import PANELS_DIR
from cvfd.perception.panel_registration import PanelRegistrationConfig
from cvfd.perception.segmenters import PerceptionConfig
from cvfd.perception.slot_contents import ContentsConfig
from cvfd.planning.execute import GripperSettings
from cvfd.planning.sclerp_rmrc import RmrcConfig
from cvfd.planning.timescale import TimeScalingConfig
from cvfd.skill.skill import SkillConfig


def _positive(where: str, **values: float) -> None:
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise ConfigError(f"{where}.{name}: expected a finite number > 0, got {value!r}")


@dataclass(frozen=True)
class DaemonConfig:
    """How the daemon runs.

    Attributes
    ----------
    store_path : str
        The SQLite store (panels, slots, tasks, demonstrations, events).
    data_dir : str
        Demonstration files (``demonstrations/``) and captures (``captures/``).
    panels_dir : str
        Where panel spec names resolve: ``<panels_dir>/<spec>.toml`` ("" = the specs
        shipped in ``config/panels``).
    max_retakes : int
        Retakes from the next view pose after a perception refusal, per slot.
    grasp_retries : int
        Retries with the next pod after a failed grasp, per slot.
    push_retries : int
        Recovery motions per slot when the pod is seen resting on the slot's rim after
        a transplant: taken again and pushed in along the axis, then looked at again.
    pod_alternatives : int
        Where the fingers picking the tray's next pod would touch the tray or a
        neighbouring pod (at every turn and tilt), that many other pods still in the
        tray are tried in turn, in the tray's order, before the slot is refused.
    camera_timeouts_to_fault : int
        Consecutive frames that never came before the camera counts as silent (fault).
    watchdog_period_s : float
        How often the devices are checked and the status re-published.
    alert_after_s : float
        In fault or e-stop longer than this, an alert is raised (event and status).
    save_captures : bool
        Keep every image the pipeline used (colour PNG, depth as 16-bit mm PNG).
    task_logs : bool
        Write a Foxglove log per task (``data_dir/task_logs/<panel>/<task_id>.mcap``:
        the commanded joints, the TCP path, the pictures, the slot pose; see
        :mod:`cvfd.daemon.task_log`). On in ``cvfd sim``.
    reuse_views : bool
        Estimate the other slots of the job that one image shows well enough (near the
        image centre, a confident fit) and skip their own view move: fewer camera moves
        per panel, at some cost in accuracy (off-axis views).
    reuse_max_offset : float
        A neighbour counts as in view when its mouth projects within this fraction of
        the image's half-width from the image centre.
    reuse_max_axis_sigma_rad, reuse_max_position_sigma_m : float
        The neighbour's fit must be at least this certain to be used.
    direct_moves : bool
        Between tasks, back out of the panel and go straight to the next view pose, and
        plan each task from its view pose, instead of passing the ready pose each time
        (faster; the ready pose stays the fallback when a direct move cannot be planned).
    plan_ahead : bool
        With ``direct_moves``: while a task's motion runs, plan the camera's move to the
        next slot's view from where the motion will end (on a thread of its own, with
        its own robot model); used if the arm ends there, else planned afresh.
    place_during_pick : bool
        With ``plan_ahead``: a transplant's arm goes for the pod as soon as the pick is
        planned (from the tube's last grasp tilt, once a slot of the tube has planned);
        the place is planned meanwhile on the plan-ahead thread and the grasp waits for
        it. Where the place does not plan at that tilt, the arm goes back the way it
        came, the hand still open, and the whole task is planned afresh there.
    view_retreat_m : float
        With ``direct_moves``: how far the hand backs out along its axis after a task
        before it heads for the next view pose (m).
    look_self_motion_rad : float
        The camera's move from the collection tray to the look at a harvested slot ends
        where its joint line is fastest on the arm's self-motion at the view (the elbow
        swung, the camera held), up to this far each way (rad, 0..pi; ``[planning]
        goal_self_motion_rad`` for that move); the next harvest starts there. 0: where
        the screw lands, as every other camera move.
    """

    store_path: str = "/var/lib/cvfd/cvfd.sqlite"
    data_dir: str = "/var/lib/cvfd"
    panels_dir: str = ""
    max_retakes: int = 3
    grasp_retries: int = 1
    push_retries: int = 1
    pod_alternatives: int = 3
    camera_timeouts_to_fault: int = 3
    watchdog_period_s: float = 1.0
    alert_after_s: float = 300.0
    save_captures: bool = True
    task_logs: bool = False
    direct_moves: bool = True
    view_retreat_m: float = 0.10
    look_self_motion_rad: float = 1.5
    plan_ahead: bool = True
    place_during_pick: bool = True
    reuse_views: bool = False
    reuse_max_offset: float = 0.6
    reuse_max_axis_sigma_rad: float = 0.02
    reuse_max_position_sigma_m: float = 0.0005

    def __post_init__(self) -> None:
        for name in ("store_path", "data_dir"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise ConfigError(f"daemon.{name}: expected a path")
        for name in ("max_retakes", "grasp_retries", "push_retries", "pod_alternatives"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 10:
                raise ConfigError(f"daemon.{name}: expected an integer 0..10, got {v!r}")
        v = self.camera_timeouts_to_fault
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 100:
            raise ConfigError(f"daemon.camera_timeouts_to_fault: expected an integer 1..100, got {v!r}")
        v = self.look_self_motion_rad
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= np.pi:
            raise ConfigError(f"daemon.look_self_motion_rad: expected 0..pi rad, got {v!r}")
        _positive(
            "daemon",
            watchdog_period_s=self.watchdog_period_s,
            alert_after_s=self.alert_after_s,
            reuse_max_offset=self.reuse_max_offset,
            view_retreat_m=self.view_retreat_m,
            reuse_max_axis_sigma_rad=self.reuse_max_axis_sigma_rad,
            reuse_max_position_sigma_m=self.reuse_max_position_sigma_m,
        )

    def panel_spec_path(self, spec_name: str) -> Path:
        """The file of panel spec ``spec_name``; DataError if there is none."""
        folder = Path(self.panels_dir) if self.panels_dir else PANELS_DIR
        path = folder / f"{spec_name}.toml"
        if not path.is_file():
            known = sorted(p.stem for p in folder.glob("*.toml")) if folder.is_dir() else []
            raise DataError(f"unknown panel spec {spec_name!r}: no file {path}; known specs: {known}")
        return path


def _angles_deg(name: str, angles, limit_deg: float, max_count: int) -> tuple[float, ...]:
    """``cell.<name>`` as a tuple of 1 to ``max_count`` angles within +-``limit_deg`` (deg)."""
    if (
        not isinstance(angles, (list, tuple))
        or not 1 <= len(angles) <= max_count
        or not all(
            isinstance(a, (int, float)) and not isinstance(a, bool) and -limit_deg <= a <= limit_deg for a in angles
        )
    ):
        raise ConfigError(
            f"cell.{name}: expected 1 to {max_count} angles in [-{limit_deg:g}, {limit_deg:g}] deg, got {angles!r}"
        )
    return tuple(float(a) for a in angles)


@dataclass(frozen=True)
class CellConfig(CellLayout):
    """The cell's furniture (:class:`cvfd.cell.layout.CellLayout`: the trays, their pods
    and the table, base frame, m, z up) and how cvfd plans around it.

    Attributes
    ----------
    free_moves_in_joint_space : bool
        Free-space moves with an empty hand take the straight joint-space line (faster)
        where it keeps ``collision_margin_m`` from the panel (spec, nominal pose), the
        trays and the table; otherwise they follow a screw as demonstrated.
    collision_margin_m : float
        Clearance such a move keeps (m): it covers the conveyor's stopping error.
    check_task_against_panel : bool
        Before a task moves, check its demonstrated motion at the slot against the
        panel's other collars and its tubes, placed where the slot estimate puts the
        panel, and its pod phase against the sapling tray and the pods left in it: a
        slot where the hand would touch something is skipped with the reason (instead
        of a collision reflex and a call for the operator).
    task_check_margin_m : float
        Clearance that check asks for (m); 0: no contact. It covers the slot
        estimate's error: a plan that passes by less is refused, and the next turn or
        grasp tilt is tried.
    slot_turns_deg : tuple of float
        The slots are round bores: where the demonstration, done at the hand's
        demonstrated roll about the slot axis, cannot be planned (a neighbouring collar
        in the way, a joint limit, out of reach), it is tried turned about that axis by
        each of these angles in order (deg; the first is usually 0: as demonstrated).
        ``[0.0]``: never turned.
    grasp_tilts_deg : tuple of float
        The fingers hold a round pod or stem at any tilt in the plane of their pads: at
        each turn, the task is also tried with the hand tilted about its closing axis
        (through the TCP) by each of these angles in order (deg, within +-45; the first
        is usually 0: as demonstrated). The pod still goes in along the slot axis; the
        hand's body and the wrist are elsewhere: on the default panel's 60 deg tubes
        the demonstrated attitude touches the collar above, tilted by +15 deg it clears
        it. ``[0.0]``: never tilted.
    other_ways_in : bool
        Where no turn or tilt plans because the free-space move into a phase (the carry
        to the slot, the way to the tray) would touch the cell, try those candidates
        again with other ways in: the move checked against the panel where the slot
        estimate puts it, at ``task_check_margin_m`` (as the demonstrated screws there
        are), instead of the nominal panel at ``collision_margin_m``; then by way of each
        standoff of ``approach_standoffs_m``. The demonstrated screws are unchanged.
    approach_standoffs_m : tuple of float
        The standoffs of ``other_ways_in``: the phase's first key pose moved back by each
        of these distances (m, each in (0, 0.3], at most 4) along the phase's first
        demonstrated motion, then straight in along that line.
    join_inside_roi : bool
        Where the arm already stands inside an object's region of interest when a task
        sets out for it (the camera looked at the neighbouring slot from in front of the
        panel), the free-space move joins the demonstration's first screw there at its
        point nearest the hand, instead of going out to where the demonstration entered
        the region and coming back in (:mod:`cvfd.planning.phase_entry`); where that way
        is not clear, the demonstration's own entry. False: always the demonstration's.
    pod_seated_depth_m : float
        How deep a seated pod's top lies inside the slot's mouth, along the axis (m): a
        property of the pods and the tubes' seats, where the camera looks for it after
        a transplant.
    stem_diameter_m, grown_stem_out_m, sapling_stem_out_m : float
        The plants' stems (m): their diameter, and how far they stand out of the mouth
        along the slot axis when grown (at harvest) and as saplings (once transplanted).
        The stems of the panel's other slots that may hold a plant are obstacles in the
        task's check (:meth:`panel_model`): on the low slots of closely spaced panels a
        grown plant's stem above stood in the hand's way.
    max_off_axis_in_collar_m : float
        How far the point held at the mouth may leave the slot axis while it is less than
        the collar's length out of it (m): a demonstration whose pull (or push) leaves the
        axis sooner is refused on that tube before anything moves. 4 mm: a 15 mm pod in
        the narrowest (25 mm) bore has 5 mm each side, 1 mm kept for the slot estimate.
    """

    free_moves_in_joint_space: bool = True
    collision_margin_m: float = 0.03
    check_task_against_panel: bool = True
    task_check_margin_m: float = 0.005
    slot_turns_deg: tuple = (0.0, 30.0, -30.0, 60.0, -60.0, 90.0, -90.0)
    grasp_tilts_deg: tuple = (0.0, 15.0, -15.0, 30.0, -30.0, -5.0, 5.0, -10.0, 10.0, -20.0, 20.0)
    other_ways_in: bool = True
    approach_standoffs_m: tuple = (0.03, 0.06)
    join_inside_roi: bool = True
    pod_seated_depth_m: float = 0.02
    stem_diameter_m: float = 0.008
    grown_stem_out_m: float = 0.03
    sapling_stem_out_m: float = 0.01
    max_off_axis_in_collar_m: float = 0.004

    def __post_init__(self) -> None:
        super().__post_init__()
        standoffs = self.approach_standoffs_m
        if (
            not isinstance(standoffs, (list, tuple))
            or len(standoffs) > 4
            or not all(isinstance(d, (int, float)) and not isinstance(d, bool) and 0.0 < d <= 0.3 for d in standoffs)
        ):
            raise ConfigError(f"cell.approach_standoffs_m: expected up to 4 distances in (0, 0.3] m, got {standoffs!r}")
        object.__setattr__(self, "approach_standoffs_m", tuple(float(d) for d in standoffs))
        object.__setattr__(self, "slot_turns_deg", _angles_deg("slot_turns_deg", self.slot_turns_deg, 180.0, 24))
        object.__setattr__(self, "grasp_tilts_deg", _angles_deg("grasp_tilts_deg", self.grasp_tilts_deg, 45.0, 12))
        if not 0.0 <= self.task_check_margin_m <= 0.05:
            raise ConfigError(f"cell.task_check_margin_m: expected 0..0.05 m, got {self.task_check_margin_m!r}")
        for name in ("stem_diameter_m", "grown_stem_out_m", "sapling_stem_out_m", "max_off_axis_in_collar_m"):
            if not 0.0 < getattr(self, name) <= 0.2:
                raise ConfigError(f"cell.{name}: expected (0, 0.2] m, got {getattr(self, name)!r}")
        if not 0.0 < self.pod_seated_depth_m <= 0.1:
            raise ConfigError(f"cell.pod_seated_depth_m: expected (0, 0.1] m, got {self.pod_seated_depth_m!r}")
        if not 0.0 <= self.collision_margin_m <= 0.2:
            raise ConfigError(f"cell.collision_margin_m: expected 0..0.2 m, got {self.collision_margin_m!r}")

    @property
    def ways_in(self) -> tuple[float, ...] | None:
        """What planning's ``other_ways_in`` gets: the standoffs (m), or None when off."""
        return self.approach_standoffs_m if self.other_ways_in else None

    @property
    def slot_turns_rad(self) -> tuple[float, ...]:
        return tuple(float(np.radians(t)) for t in self.slot_turns_deg)

    @property
    def grasp_tilts_rad(self) -> tuple[float, ...]:
        return tuple(float(np.radians(t)) for t in self.grasp_tilts_deg)

    def T_base_pod(self, cell: int) -> pin.SE3:
        """Pose of the pod in sapling-tray cell ``cell`` (its top, z up)."""
        return pin.SE3(np.eye(3), self.pod_top_m(cell))

    @property
    def T_base_collection_tray(self) -> pin.SE3:
        return pin.SE3(np.eye(3), np.asarray(self.collection_tray_position_m))

    def cell_model(self, model, spec):
        """What cvfd knows of the cell's obstacles without looking, for its free-space
        moves: ``spec``'s panel at its nominal pose, the trays and the table
        (:meth:`obstacles`), kept ``collision_margin_m`` away
        (:class:`cvfd.planning.cell_model.CellModel` of ``model``, a ``PandaModel``)."""
        from cvfd.planning.cell_model import CellModel, CollisionConfig, panel_obstacles

        return CellModel(
            model, panel_obstacles(spec) + self.obstacles(), CollisionConfig(margin_m=self.collision_margin_m)
        )

    def stems(self, kind: str, planted: Iterable):
        """The stems (:class:`cvfd.planning.cell_model.Stems`) of the slots in ``planted``
        (those that may hold a plant) as a task of ``kind`` finds them: grown at a
        harvest, saplings at a transplant."""

        from cvfd.planning.cell_model import Stems

        out = self.grown_stem_out_m if kind == TaskKind.HARVEST else self.sapling_stem_out_m
        return Stems(frozenset(tuple(s) for s in planted), out, self.stem_diameter_m)

    def panel_model(self, model, spec, slot_id, T_base_slot: pin.SE3 | None, stems=None):
        """The panel's other collars, its tubes and the ``stems`` of its other slots
        (:meth:`stems`; default none) where the estimate ``T_base_slot`` of ``slot_id``
        puts them, kept ``task_check_margin_m`` away: what the task's motion at the slot
        is checked against. None if that check is off or the slot is not seen."""
        from cvfd.planning.cell_model import CellModel, CollisionConfig, panel_obstacles, panel_pose_from_slot

        if not self.check_task_against_panel or T_base_slot is None:
            return None
        T_panel = panel_pose_from_slot(spec, slot_id, T_base_slot)
        # The held pod goes into its slot's bore, through its tube's wall.
        return CellModel(
            model,
            panel_obstacles(spec, T_panel, skip=(tuple(slot_id),), stems=stems),
            CollisionConfig(margin_m=self.task_check_margin_m),
            held_may_touch=frozenset({f"tube{slot_id[0]}"}),
        )

    def tray_model(self, model, taking: int, left: Iterable[int] | None = None):
        """The sapling tray's block and the pods still in it when the pod of cell
        ``taking`` is picked (``left``: the cells still holding one besides it; default
        those after it, the tray emptied in order), at their commissioned cells, kept
        ``task_check_margin_m`` away: what the pod's phase of a transplant is checked
        against (the held pod may touch the block: it leaves its pocket). None if the
        task check is off."""
        from cvfd.planning.cell_model import CellModel, CollisionConfig, box

        if not self.check_task_against_panel:
            return None
        cells = range(taking + 1, self.n_pod_cells) if left is None else sorted(set(left) - {taking})
        boxes = [self.sapling_tray_box(with_pods=False)] + [self.pod_box(c) for c in cells]
        return CellModel(
            model,
            [box(*b) for b in boxes],
            CollisionConfig(margin_m=self.task_check_margin_m),
            held_may_touch=frozenset({boxes[0][0]}),
        )

    def collection_tray_model(self, model):
        """The collection tray's floor and walls (:meth:`CellLayout.collection_tray_walls`),
        kept ``task_check_margin_m`` away: what a harvest's way to the tray and its motion
        there are checked against (the hand goes into its opening, where the free moves'
        solid block would stop it). None if the task check is off."""
        from cvfd.planning.cell_model import CellModel, CollisionConfig, box

        if not self.check_task_against_panel:
            return None
        return CellModel(
            model, [box(*b) for b in self.collection_tray_walls()], CollisionConfig(margin_m=self.task_check_margin_m)
        )

    @property
    def pod_size_m(self) -> tuple[float, float]:
        """(width, height) of a pod (m): what the hand holds in a transplant."""
        return self.pod_width_m, self.pod_height_m

    def obstacles(self) -> list:
        """The trays and the table (:meth:`CellLayout.furniture_boxes`) as
        :class:`cvfd.planning.cell_model.Obstacle` boxes: the sapling tray up to its
        pods' tops, the collection tray down from its opening."""
        from cvfd.planning.cell_model import box

        return [box(*b) for b in self.furniture_boxes()]


@dataclass(frozen=True)
class CvfdConfig:
    """Everything cvfd is configured with: one field per section of the TOML file
    (:func:`cvfd.config.load_config` maps the sections onto the fields; ``skill`` holds
    ``[segmentation]``, ``[roi]`` and ``[gripper_events]``). The daemon, the bench and
    the simulator's run read the same object."""

    skill: SkillConfig = field(default_factory=SkillConfig)
    planning: RmrcConfig = field(default_factory=RmrcConfig)
    time_scaling: TimeScalingConfig = field(default_factory=TimeScalingConfig)
    hal: HalConfig = field(default_factory=HalConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    daemon: DaemonConfig = field(default_factory=DaemonConfig)
    cell: CellConfig = field(default_factory=CellConfig)
    zenoh: BusConfig = field(default_factory=BusConfig)
    gripper: GripperSettings = field(default_factory=GripperSettings)
    observe: ContentsConfig = field(default_factory=ContentsConfig)
    mount_check: MountCheckConfig = field(default_factory=MountCheckConfig)
    panel_registration: PanelRegistrationConfig = field(default_factory=PanelRegistrationConfig)
