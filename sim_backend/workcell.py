"""The simulated workcell: one :class:`~sim_backend.world.World` with the table, the
sapling tray and its pods, the collection tray, an arrived panel, and the plants in its
slots.

Values that must agree elsewhere (checked by ``tests/test_panel_world.py``):

- :attr:`WorkcellLayout.sapling_tray_position_m` (the centre cell's pod top) equals
  ``sim_backend.farmer.Layout.pod_tray_position_m``, and the tray's cell pitch is what
  the farmer's ``Layout.pod_pose(dx, dy)`` offsets must step by;
- :attr:`WorkcellLayout.collection_tray_position_m` (centre of the tray's opening)
  equals ``Layout.collection_tray_position_m``;
- :data:`sim_backend.objects.POD_SEATED_DEPTH_M` equals ``Layout.insertion_depth_m``;
- the default panel's slot mouths lie near ``Layout.panel_x_m`` (0.55 m); its slot
  angles vary by tube (45 and 60 deg): pass the true slot pose to the farmer rather
  than ``Layout.slot_pose``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pinocchio as pin

from cvfd.cell.layout import CellLayout
from cvfd.errors import DataError
from cvfd.cell.panel import DEFAULT_PANEL_PATH, PanelSpec, SlotId, load_panel_spec, slot_name
from sim_backend.objects import (
    Plant,
    PlantShape,
    SaplingTray,
    T_slot_pod_seated,
    add_plant,
    make_collection_tray,
    make_pod,
    make_table,
    regrow_plant,
)
from sim_backend.panel_world import (
    PanelArrival,
    PanelTruth,
    add_panel_to_world,
    arrive,
    collar_name,
    remove_panel_from_world,
    tube_name,
)
from sim_backend.world import World, WorldObject


@dataclass(frozen=True)
class WorkcellLayout(CellLayout):
    """Where the fixed furniture stands, base frame (m): cvfd's
    :class:`~cvfd.cell.layout.CellLayout` (the same numbers cvfd's ``[cell]`` defaults
    have: one definition), and the check board.

    Attributes
    ----------
    check_board : str or None
        The small ChArUco board fixed on the table for cvfd's check of the camera's
        mount (``BoardSpec.parse`` text; None: no board), the centre of its printed face
        (m) and the turn of its x from the base's x (deg); it lies face up, its plate on
        the table. Must agree with cvfd's ``[mount_check]`` defaults.
    """

    check_board: str | None = "6x5,0.02,0.015,DICT_5X5_50"
    check_board_centre_m: tuple[float, float, float] = (0.35, 0.16, 0.005)
    check_board_yaw_deg: float = 90.0


#: The world object of the fixed board (never the calibration board's name).
CHECK_BOARD_NAME = "check_board"


def check_board_plate(layout: "WorkcellLayout") -> WorldObject:
    """The fixed board of ``layout`` lying face up on the table (its plate from the table
    up to the printed face)."""
    from cvfd.calibration.target import BoardSpec
    from sim_backend.calibration_board import board_plate, sim_board_pose

    assert layout.check_board is not None, "called only for a layout with a check board"
    board = BoardSpec.parse(layout.check_board)
    T_base_board = sim_board_pose(board, layout.check_board_centre_m, np.radians(layout.check_board_yaw_deg))
    return board_plate(
        board, T_base_board, layout.check_board_centre_m[2] - layout.table_top_z_m, name=CHECK_BOARD_NAME
    )


def _translation(p) -> pin.SE3:
    return pin.SE3(np.eye(3), np.asarray(p, dtype=float))


@dataclass
class Workcell:
    """The whole simulated cell. Build with :meth:`build`.

    Attributes
    ----------
    world : World
        Every object (the devices and the judge read it).
    layout : WorkcellLayout
    panel : PanelTruth
        The panel now at the workstation: ground truth, sim only.
    sapling_tray : SaplingTray
    T_base_collection_tray : pin.SE3
        Centre of the collection tray's opening, z up.
    arrival : PanelArrival
        How panels arrive (stopping error, manufacturing scatter).
    rng : numpy Generator
        Draws the arrivals: the first arrival is ``arrive(spec, rng)``'s.
    plant_rng : numpy Generator
        Draws the plants' shapes (spawned from ``rng``: planting does not change the
        arrivals that follow).
    plants : dict SlotId -> Plant
        The plants now in the panel's slots.
    pods_in_slots : dict SlotId -> str
        Name of the pod seated in each planted slot.
    """

    world: World
    layout: WorkcellLayout
    panel: PanelTruth
    sapling_tray: SaplingTray
    T_base_collection_tray: pin.SE3
    arrival: PanelArrival
    rng: np.random.Generator
    plant_rng: np.random.Generator
    plants: dict[SlotId, Plant] = field(default_factory=dict)
    pods_in_slots: dict[SlotId, str] = field(default_factory=dict)
    plant_shape: PlantShape = field(default_factory=PlantShape)

    @classmethod
    def build(
        cls,
        spec: PanelSpec | str | Path | None = None,
        *,
        seed: int = 0,
        rng: np.random.Generator | None = None,
        arrival: PanelArrival = PanelArrival(),
        layout: WorkcellLayout = WorkcellLayout(),
        pod_position_sigma_m: float = 0.0,
    ) -> Workcell:
        """A workcell with a fresh panel arrival of ``spec`` (a spec, a spec file, or
        None for ``config/panels/default.toml``), drawn from ``rng`` (default:
        ``np.random.default_rng(seed)``), and a full sapling tray whose pods sit in their
        pockets scattered by ``pod_position_sigma_m`` (m, x and y; 0: in the middle)."""
        if spec is None:
            spec = DEFAULT_PANEL_PATH
        if not isinstance(spec, PanelSpec):
            spec = load_panel_spec(spec)
        rng = rng if rng is not None else np.random.default_rng(seed)
        plant_rng = rng.spawn(1)[0]  # does not advance rng's own stream
        # A second child: the pods' scatter changes neither the arrivals nor the plants.
        pod_rng = rng.spawn(1)[0]
        world = World()
        L = layout
        table_pose = _translation([L.table_centre_xy_m[0], L.table_centre_xy_m[1], L.table_top_z_m])
        world.add(make_table(table_pose, L.table_extents_m))
        tray = SaplingTray(
            _translation(L.sapling_tray_position_m),
            rows=L.sapling_rows,
            cols=L.sapling_cols,
            pitch_x_m=L.sapling_pitch_x_m,
            pitch_y_m=L.sapling_pitch_y_m,
            base_height_m=L.sapling_tray_position_m[2] - L.table_top_z_m,
            rim_m=L.sapling_tray_rim_m,
        )
        tray.scatter_pods(pod_rng, pod_position_sigma_m)
        tray.add_to_world(world)
        T_collect = _translation(L.collection_tray_position_m)
        world.add(make_collection_tray(T_collect, L.collection_tray_extents_m, wall_m=L.collection_tray_wall_m))
        if L.check_board is not None:
            world.add(check_board_plate(L))
        truth = arrive(spec, rng, arrival)
        add_panel_to_world(world, truth)
        return cls(world, layout, truth, tray, T_collect, arrival, rng, plant_rng)

    # The panel ---------------------------------------------------------------------------
    @property
    def spec(self) -> PanelSpec:
        return self.panel.spec

    def slot_ids(self) -> list[SlotId]:
        return self.spec.slot_ids()

    def slot_pose(self, slot_id: SlotId) -> pin.SE3:
        """TRUE ``T_base_slot`` of ``slot_id`` (ground truth: sim and judge only)."""
        return self.panel.T_base_slot(slot_id)

    def new_arrival(self, spec: PanelSpec | None = None) -> PanelTruth:
        """The panel (with its plants and seated pods) leaves; the next one arrives
        (``spec``, or the same spec again), with fresh stopping error and scatter."""
        for sid in list(self.plants):
            self.remove_plant(sid)
        for sid in list(self.pods_in_slots):
            self.world.remove(self.pods_in_slots.pop(sid))
        remove_panel_from_world(self.world, self.panel)
        self.panel = arrive(spec or self.spec, self.rng, self.arrival)
        add_panel_to_world(self.world, self.panel)
        return self.panel

    def redock(self, T_shift: pin.SE3) -> PanelTruth:
        """The same panel comes back (its plants and pods with it), docked ``T_shift``
        away from where it stood: ``T_base_new = T_shift * T_base_old`` for the panel,
        its tubes, collars, seated pods and plants. Returns the new truth."""
        old = self.panel
        slots = {sid: replace(st, T_base_slot=T_shift * st.T_base_slot) for sid, st in old.slots.items()}
        self.panel = PanelTruth(
            old.spec, T_shift * old.T_base_panel, tuple(T_shift * T for T in old.T_base_tube), slots
        )
        moving = [tube_name(i) for i in range(len(old.spec.tubes))]
        moving += [collar_name(sid) for sid in old.slots]
        moving += list(self.pods_in_slots.values())
        moving += [n for plant in self.plants.values() for n in (plant.stem_name, plant.foliage_name)]
        for name in moving:
            if name in self.world.objects:
                self.world.move(name, T_shift * self.world.objects[name].T_base_obj)
        return self.panel

    # Plants ------------------------------------------------------------------------------
    def plant(self, slot_id: SlotId, growth: float = 0.0, pod_name: str | None = None) -> Plant:
        """Put a plant of ``growth`` (0 = sapling, 1 = ready) into ``slot_id``, growing
        from the pod seated there: ``pod_name`` if a pod was already brought there (by a
        transplant), else a new seated pod ``tube{i}/slot{j}/pod``. Names:
        ``tube{i}/slot{j}/stem`` and ``.../foliage``."""
        T_slot = self.slot_pose(slot_id)
        if slot_id in self.plants:
            raise DataError(f"slot {slot_id} already holds a plant")
        prefix = slot_name(slot_id)
        if pod_name is None:
            pod_name = f"{prefix}/pod"
            self.world.add(make_pod(pod_name, T_slot * T_slot_pod_seated()))
        elif pod_name not in self.world.objects:
            raise DataError(f"no pod named {pod_name!r} in the world")
        self.pods_in_slots[slot_id] = pod_name
        plant = add_plant(self.world, T_slot, growth, prefix, self.plant_shape, self.plant_rng)
        self.plants[slot_id] = plant
        return plant

    def plant_all(self, growth: float = 0.0) -> None:
        """A plant in every empty slot (harvesting scenarios)."""
        for sid in self.slot_ids():
            if sid not in self.plants:
                self.plant(sid, growth)

    def grow(self, growth: float, slot_ids: list[SlotId] | None = None) -> None:
        """Set the growth (0..1) of the plants in ``slot_ids`` (default: all)."""
        for sid in self.plants if slot_ids is None else slot_ids:
            if sid not in self.plants:
                raise DataError(f"slot {sid} holds no plant")
            self.plants[sid] = regrow_plant(self.world, self.plants[sid], growth, self.plant_shape, self.plant_rng)

    def remove_plant(self, slot_id: SlotId) -> Plant:
        """Take a plant's stem and foliage out of the world (and out of the record);
        its pod stays (``pods_in_slots``)."""
        if slot_id not in self.plants:
            raise DataError(f"slot {slot_id} holds no plant")
        plant = self.plants.pop(slot_id)
        self.world.remove(plant.stem_name)
        self.world.remove(plant.foliage_name)
        return plant

    # Lookup ------------------------------------------------------------------------------
    def objects_at_slot(self, slot_id: SlotId) -> list[WorldObject]:
        """The collar, and the pod, stem and foliage if the slot is planted."""
        self.spec.tube_of(slot_id)
        names = [collar_name(slot_id)]
        if slot_id in self.pods_in_slots:
            names.append(self.pods_in_slots[slot_id])
        if slot_id in self.plants:
            names += [self.plants[slot_id].stem_name, self.plants[slot_id].foliage_name]
        return [self.world.objects[n] for n in names if n in self.world.objects]

    def objects_by_slot(self) -> dict[SlotId, list[WorldObject]]:
        """:meth:`objects_at_slot` of every slot."""
        return {sid: self.objects_at_slot(sid) for sid in self.slot_ids()}
