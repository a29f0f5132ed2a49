"""The daemon's own options: the ``[daemon]`` and ``[cell]`` sections of the configuration.

Units are in the names (``_m`` metres, ``_s`` seconds). The cell geometry is what cvfd
knows of the workcell's furniture without looking: where the sapling tray's cells and
the collection tray are (measured once when the cell is commissioned).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from cvfd.errors import ConfigError, DataError
from cvfd.panel import PANELS_DIR


def _positive(where: str, **values: float) -> None:
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise ConfigError(f"{where}.{name}: expected a finite number > 0, got {value!r}")


def _point(where: str, name: str, value) -> tuple[float, float, float]:
    try:
        p = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        p = ()
    if len(p) != 3 or not all(math.isfinite(v) for v in p):
        raise ConfigError(f"{where}.{name}: expected [x, y, z] in metres, got {value!r}")
    return p  # type: ignore[return-value]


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
    camera_timeouts_to_fault : int
        Consecutive frames that never came before the camera counts as silent (fault).
    watchdog_period_s : float
        How often the devices are checked and the status re-published.
    alert_after_s : float
        In fault or e-stop longer than this, an alert is raised (event and status).
    save_captures : bool
        Keep every image the pipeline used (colour PNG, depth as 16-bit mm PNG).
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
    view_retreat_m : float
        With ``direct_moves``: how far the hand backs out along its axis after a task
        before it heads for the next view pose (m).
    """

    store_path: str = "/var/lib/cvfd/cvfd.sqlite"
    data_dir: str = "/var/lib/cvfd"
    panels_dir: str = ""
    max_retakes: int = 3
    grasp_retries: int = 1
    push_retries: int = 1
    camera_timeouts_to_fault: int = 3
    watchdog_period_s: float = 1.0
    alert_after_s: float = 300.0
    save_captures: bool = True
    direct_moves: bool = True
    view_retreat_m: float = 0.10
    plan_ahead: bool = True
    reuse_views: bool = False
    reuse_max_offset: float = 0.6
    reuse_max_axis_sigma_rad: float = 0.02
    reuse_max_position_sigma_m: float = 0.0005

    def __post_init__(self) -> None:
        for name in ("store_path", "data_dir"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise ConfigError(f"daemon.{name}: expected a path")
        for name in ("max_retakes", "grasp_retries", "push_retries"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 10:
                raise ConfigError(f"daemon.{name}: expected an integer 0..10, got {v!r}")
        v = self.camera_timeouts_to_fault
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 100:
            raise ConfigError(f"daemon.camera_timeouts_to_fault: expected an integer 1..100, got {v!r}")
        _positive("daemon", watchdog_period_s=self.watchdog_period_s, alert_after_s=self.alert_after_s,
                  reuse_max_offset=self.reuse_max_offset, view_retreat_m=self.view_retreat_m, reuse_max_axis_sigma_rad=self.reuse_max_axis_sigma_rad,
                  reuse_max_position_sigma_m=self.reuse_max_position_sigma_m)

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
    if (not isinstance(angles, (list, tuple)) or not 1 <= len(angles) <= max_count
            or not all(isinstance(a, (int, float)) and not isinstance(a, bool) and -limit_deg <= a <= limit_deg
                       for a in angles)):
        raise ConfigError(f"cell.{name}: expected 1 to {max_count} angles in [-{limit_deg:g}, {limit_deg:g}] deg, "
                          f"got {angles!r}")
    return tuple(float(a) for a in angles)


@dataclass(frozen=True)
class CellConfig:
    """The cell's furniture in the robot's base frame (m), z up.

    Attributes
    ----------
    sapling_tray_position_m : [x, y, z]
        The sapling tray's centre cell: the top of the pod in it.
    sapling_rows, sapling_cols : int
        Cells along the base's x and y; cells are numbered row by row from the
        smallest x and y.
    sapling_pitch_x_m, sapling_pitch_y_m : float
        Cell spacing along x and y.
    collection_tray_position_m : [x, y, z]
        The centre of the collection tray's opening.
    collection_tray_extents_m : [x, y, depth]
        Its outer size (m).
    table_top_z_m : float
        Height of the table the robot and the trays stand on.
    free_moves_in_joint_space : bool
        Free-space moves with an empty hand take the straight joint-space line (faster)
        where it keeps ``collision_margin_m`` from the panel (spec, nominal pose), the
        trays and the table; otherwise they follow a screw as demonstrated.
    collision_margin_m : float
        Clearance such a move keeps (m): it covers the conveyor's stopping error.
    check_task_against_panel : bool
        Before a task moves, check its demonstrated motion at the slot against the
        panel's other collars and its tubes, placed where the slot estimate puts the
        panel: a slot where the hand would touch a neighbour is skipped with the reason
        (instead of a collision reflex and a call for the operator).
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
    pod_seated_depth_m : float
        How deep a seated pod's top lies inside the slot's mouth, along the axis (m): a
        property of the pods and the tubes' seats, where the camera looks for it after
        a transplant.
    pod_width_m, pod_height_m : float
        A pod's size (m; square, its widest at the top): the tray's pods are obstacles
        for the fingers picking their neighbour, and a held pod moves with the hand.
    """

    sapling_tray_position_m: tuple = (0.40, -0.35, 0.10)
    sapling_rows: int = 7
    sapling_cols: int = 3
    sapling_pitch_x_m: float = 0.04
    sapling_pitch_y_m: float = 0.065
    collection_tray_position_m: tuple = (0.40, 0.38, 0.10)
    collection_tray_extents_m: tuple = (0.20, 0.24, 0.10)
    table_top_z_m: float = 0.0
    free_moves_in_joint_space: bool = True
    collision_margin_m: float = 0.03
    check_task_against_panel: bool = True
    task_check_margin_m: float = 0.005
    slot_turns_deg: tuple = (0.0, 30.0, -30.0, 60.0, -60.0, 90.0, -90.0)
    grasp_tilts_deg: tuple = (0.0, 15.0, -15.0, 30.0, -30.0, -5.0, 5.0, -10.0, 10.0, -20.0, 20.0)
    pod_seated_depth_m: float = 0.02
    pod_width_m: float = 0.015
    pod_height_m: float = 0.04

    def __post_init__(self) -> None:
        object.__setattr__(self, "slot_turns_deg", _angles_deg("slot_turns_deg", self.slot_turns_deg, 180.0, 24))
        object.__setattr__(self, "grasp_tilts_deg", _angles_deg("grasp_tilts_deg", self.grasp_tilts_deg, 45.0, 12))
        if not 0.0 <= self.task_check_margin_m <= 0.05:
            raise ConfigError(f"cell.task_check_margin_m: expected 0..0.05 m, got {self.task_check_margin_m!r}")
        for name in ("pod_width_m", "pod_height_m"):
            if not 0.0 < getattr(self, name) <= 0.2:
                raise ConfigError(f"cell.{name}: expected (0, 0.2] m, got {getattr(self, name)!r}")
        if not 0.0 < self.pod_seated_depth_m <= 0.1:
            raise ConfigError(f"cell.pod_seated_depth_m: expected (0, 0.1] m, got {self.pod_seated_depth_m!r}")
        if not 0.0 <= self.collision_margin_m <= 0.2:
            raise ConfigError(f"cell.collision_margin_m: expected 0..0.2 m, got {self.collision_margin_m!r}")
        for name in ("sapling_tray_position_m", "collection_tray_position_m", "collection_tray_extents_m"):
            object.__setattr__(self, name, _point("cell", name, getattr(self, name)))
        for name in ("sapling_rows", "sapling_cols"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 100:
                raise ConfigError(f"cell.{name}: expected an integer 1..100, got {v!r}")
        _positive("cell", sapling_pitch_x_m=self.sapling_pitch_x_m, sapling_pitch_y_m=self.sapling_pitch_y_m)

    @property
    def slot_turns_rad(self) -> tuple[float, ...]:
        return tuple(float(np.radians(t)) for t in self.slot_turns_deg)

    @property
    def grasp_tilts_rad(self) -> tuple[float, ...]:
        return tuple(float(np.radians(t)) for t in self.grasp_tilts_deg)

    @property
    def n_pod_cells(self) -> int:
        return self.sapling_rows * self.sapling_cols

    def T_base_pod(self, cell: int) -> pin.SE3:
        """Pose of the pod in sapling-tray cell ``cell`` (its top, z up)."""
        if isinstance(cell, bool) or not isinstance(cell, (int, np.integer)) or not 0 <= cell < self.n_pod_cells:
            raise DataError(f"the sapling tray has cells 0..{self.n_pod_cells - 1}, not {cell!r}")
        row, col = divmod(int(cell), self.sapling_cols)
        offset = np.array([(row - (self.sapling_rows - 1) / 2) * self.sapling_pitch_x_m,
                           (col - (self.sapling_cols - 1) / 2) * self.sapling_pitch_y_m, 0.0])
        return pin.SE3(np.eye(3), np.asarray(self.sapling_tray_position_m) + offset)

    @property
    def T_base_collection_tray(self) -> pin.SE3:
        return pin.SE3(np.eye(3), np.asarray(self.collection_tray_position_m))

    def cell_model(self, model, spec):
        """What cvfd knows of the cell's obstacles without looking, for its free-space
        moves: ``spec``'s panel at its nominal pose, the trays and the table
        (:meth:`obstacles`), kept ``collision_margin_m`` away
        (:class:`cvfd.planning.cell_model.CellModel` of ``model``, a ``PandaModel``)."""
        from cvfd.planning.cell_model import CellModel, CollisionConfig, panel_obstacles

        return CellModel(model, panel_obstacles(spec) + self.obstacles(), CollisionConfig(margin_m=self.collision_margin_m))

    def panel_model(self, model, spec, slot_id, T_base_slot: pin.SE3 | None):
        """The panel's other collars and its tubes where the estimate ``T_base_slot`` of
        ``slot_id`` puts them, kept ``task_check_margin_m`` away: what the task's motion at
        the slot is checked against. None if that check is off or the slot is not seen."""
        from cvfd.planning.cell_model import CellModel, CollisionConfig, panel_obstacles, panel_pose_from_slot

        if not self.check_task_against_panel or T_base_slot is None:
            return None
        T_panel = panel_pose_from_slot(spec, slot_id, T_base_slot)
        # The held pod goes into its slot's bore, through its tube's wall.
        return CellModel(model, panel_obstacles(spec, T_panel, skip=(tuple(slot_id),)),
                         CollisionConfig(margin_m=self.task_check_margin_m),
                         held_may_touch=frozenset({f"tube{slot_id[0]}"}))

    def tray_model(self, model, taking: int):
        """The pods still in the sapling tray when the pod of cell ``taking`` is picked
        (those of the cells after it: the tray is emptied in order), as boxes at their
        commissioned cells, kept ``task_check_margin_m`` away: what the pod's phase of a
        transplant is checked against. None if the task check is off."""
        from cvfd.planning.cell_model import CellModel, CollisionConfig, box

        if not self.check_task_against_panel:
            return None
        pods = [box(f"pod in tray cell {c}", self.T_base_pod(c).act(np.array([0.0, 0.0, -self.pod_height_m / 2])),
                    (self.pod_width_m, self.pod_width_m, self.pod_height_m)) for c in range(taking + 1, self.n_pod_cells)]
        return CellModel(model, pods, CollisionConfig(margin_m=self.task_check_margin_m))

    @property
    def pod_size_m(self) -> tuple[float, float]:
        """(width, height) of a pod (m): what the hand holds in a transplant."""
        return self.pod_width_m, self.pod_height_m

    def obstacles(self) -> list:
        """The trays and the table as boxes (:class:`cvfd.planning.cell_model.Obstacle`):
        the sapling tray up to its pods' tops, the collection tray down from its opening."""
        from cvfd.planning.cell_model import box

        z0 = self.table_top_z_m
        tray = np.asarray(self.sapling_tray_position_m)
        size = np.array([self.sapling_rows * self.sapling_pitch_x_m, self.sapling_cols * self.sapling_pitch_y_m,
                         tray[2] - z0])
        collect = np.asarray(self.collection_tray_position_m)
        extents = np.asarray(self.collection_tray_extents_m)
        return [box("sapling_tray", [tray[0], tray[1], z0 + size[2] / 2], size),
                box("collection_tray", [collect[0], collect[1], collect[2] - extents[2] / 2], extents),
                box("table", [0.30, 0.0, z0 - 0.02], [1.3, 1.5, 0.04])]
