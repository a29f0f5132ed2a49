"""The cell's fixed furniture — the table, the sapling tray and its pods, the collection
tray — as one set of numbers and the boxes they make.

One definition for two users: cvfd's cell model (:class:`cvfd.daemon.settings.CellConfig`
is a :class:`CellLayout` with the planner's options added) and the simulator's world
(``sim_backend.workcell.WorkcellLayout`` is one with the check board added). A tray
resized in one is resized in both; ``tests/test_cell_layout.py`` checks that the
simulator's meshes fill exactly the boxes cvfd plans around.

Frames and units: the robot's base frame, z up, metres. A box is
``(name, centre (3,), extents (3,))``: an axis-aligned block, full sizes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cvfd.errors import ConfigError, DataError

Box = tuple[str, np.ndarray, np.ndarray]


@dataclass(frozen=True)
class CellLayout:
    """Where the furniture stands and how big it is (base frame, m).

    Attributes
    ----------
    table_top_z_m : float
        Height of the table the robot and the trays stand on.
    table_centre_xy_m : [x, y]
        Centre of the table's top.
    table_extents_m : [x, y, thickness]
        The table's size.
    sapling_tray_position_m : [x, y, z]
        The sapling tray's centre cell: the top of the pod in it.
    sapling_rows, sapling_cols : int
        Cells along the base's x and y (odd: a cell at the position); cells are numbered
        row by row from the smallest x and y.
    sapling_pitch_x_m, sapling_pitch_y_m : float
        Cell spacing along x and y; wider along y, where the fingers close.
    sapling_tray_rim_m : float
        The tray's block reaches this far beyond its outer rows and columns of cells
        (counted from ``rows * pitch_x`` by ``cols * pitch_y``).
    pod_protrusion_m : float
        How far a pod's top stands above the tray's top: room for the fingers.
    pod_width_m, pod_height_m : float
        A pod's size (square, its widest at the top).
    collection_tray_position_m : [x, y, z]
        The centre of the collection tray's opening.
    collection_tray_extents_m : [x, y, depth]
        Its outer size; its floor rests on the table.
    collection_tray_wall_m : float
        The thickness of its walls and floor: a harvest's hand goes into its opening.
    """

    table_top_z_m: float = 0.0
    table_centre_xy_m: tuple = (0.30, 0.0)
    table_extents_m: tuple = (1.3, 1.5, 0.04)
    sapling_tray_position_m: tuple = (0.40, -0.35, 0.10)
    sapling_rows: int = 7
    sapling_cols: int = 3
    sapling_pitch_x_m: float = 0.04
    sapling_pitch_y_m: float = 0.065
    sapling_tray_rim_m: float = 0.02
    pod_protrusion_m: float = 0.025
    pod_width_m: float = 0.015
    pod_height_m: float = 0.04
    collection_tray_position_m: tuple = (0.40, 0.38, 0.10)
    collection_tray_extents_m: tuple = (0.20, 0.24, 0.10)
    collection_tray_wall_m: float = 0.005

    def __post_init__(self) -> None:
        for name, n in (
            ("table_centre_xy_m", 2),
            ("table_extents_m", 3),
            ("sapling_tray_position_m", 3),
            ("collection_tray_position_m", 3),
            ("collection_tray_extents_m", 3),
        ):
            object.__setattr__(self, name, _vector(name, getattr(self, name), n))
        for name in ("sapling_rows", "sapling_cols"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 100:
                raise ConfigError(f"cell.{name}: expected an integer 1..100, got {v!r}")
        for name, low, high in (
            ("sapling_pitch_x_m", 0.0, 1.0),
            ("sapling_pitch_y_m", 0.0, 1.0),
            ("pod_width_m", 0.0, 0.2),
            ("pod_height_m", 0.0, 0.2),
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not low < v <= high:
                raise ConfigError(f"cell.{name}: expected ({low:g}, {high:g}] m, got {v!r}")
        for name in ("sapling_tray_rim_m", "pod_protrusion_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 0.2:
                raise ConfigError(f"cell.{name}: expected 0..0.2 m, got {v!r}")
        if min(self.table_extents_m) <= 0.0 or min(self.collection_tray_extents_m) <= 0.0:
            raise ConfigError("cell.table_extents_m and cell.collection_tray_extents_m: sizes must be > 0 m")
        w, (ex, ey, depth) = self.collection_tray_wall_m, self.collection_tray_extents_m
        if (
            isinstance(w, bool)
            or not isinstance(w, (int, float))
            or not (0.0 < w and 2 * w < min(ex, ey) and w < depth)
        ):
            raise ConfigError(
                f"cell.collection_tray_wall_m: expected a thickness > 0 m that leaves the tray "
                f"({ex:g} x {ey:g} x {depth:g} m) an opening, got {w!r}"
            )
        if self.pod_protrusion_m >= self.pod_height_m:
            raise ConfigError(
                f"cell.pod_protrusion_m ({self.pod_protrusion_m} m) must be less than the pod's "
                f"height ({self.pod_height_m} m): the pods stand in pockets of the tray"
            )
        if self.sapling_tray_position_m[2] - self.pod_protrusion_m <= self.table_top_z_m:
            raise ConfigError(
                "cell.sapling_tray_position_m: the tray's top (the pods' tops less pod_protrusion_m) "
                "must be above the table's top"
            )

    # -------------------------------------------------------------- the sapling tray
    @property
    def n_pod_cells(self) -> int:
        return self.sapling_rows * self.sapling_cols

    def pod_cell_offset_m(self, cell: int) -> np.ndarray:
        """(3,) offset of cell ``cell``'s centre from the tray's centre cell (m; z 0)."""
        if isinstance(cell, bool) or not isinstance(cell, (int, np.integer)) or not 0 <= cell < self.n_pod_cells:
            raise DataError(f"the sapling tray has cells 0..{self.n_pod_cells - 1}, not {cell!r}")
        row, col = divmod(int(cell), self.sapling_cols)
        return np.array(
            [
                (row - (self.sapling_rows - 1) / 2) * self.sapling_pitch_x_m,
                (col - (self.sapling_cols - 1) / 2) * self.sapling_pitch_y_m,
                0.0,
            ]
        )

    def pod_top_m(self, cell: int) -> np.ndarray:
        """(3,) the top of the pod in cell ``cell`` as commissioned (its middle)."""
        return np.asarray(self.sapling_tray_position_m) + self.pod_cell_offset_m(cell)

    @property
    def sapling_tray_top_z_m(self) -> float:
        return float(self.sapling_tray_position_m[2] - self.pod_protrusion_m)

    @property
    def sapling_tray_footprint_m(self) -> tuple[float, float]:
        """The tray block's size along x and y (m)."""
        return (
            self.sapling_rows * self.sapling_pitch_x_m + 2 * self.sapling_tray_rim_m,
            self.sapling_cols * self.sapling_pitch_y_m + 2 * self.sapling_tray_rim_m,
        )

    def sapling_tray_box(self, with_pods: bool = True) -> Box:
        """The tray block from the table up: to its pods' tops (``with_pods``: the pods
        it holds inside the box), else to its own top."""
        top = self.sapling_tray_position_m[2] if with_pods else self.sapling_tray_top_z_m
        ex, ey = self.sapling_tray_footprint_m
        height = top - self.table_top_z_m
        centre = np.array(
            [self.sapling_tray_position_m[0], self.sapling_tray_position_m[1], self.table_top_z_m + height / 2]
        )
        return "sapling_tray", centre, np.array([ex, ey, height])

    def pod_box(self, cell: int) -> Box:
        """The pod in cell ``cell`` where it was commissioned: its widest, full height."""
        top = self.pod_top_m(cell)
        return (
            f"pod in tray cell {cell}",
            top - np.array([0.0, 0.0, self.pod_height_m / 2]),
            np.array([self.pod_width_m, self.pod_width_m, self.pod_height_m]),
        )

    # ---------------------------------------------------------- the collection tray
    def collection_tray_box(self) -> Box:
        """The collection tray's outer block, from its opening down."""
        c, e = np.asarray(self.collection_tray_position_m), np.asarray(self.collection_tray_extents_m)
        return "collection_tray", c - np.array([0.0, 0.0, e[2] / 2]), e

    def collection_tray_walls(self) -> list[Box]:
        """The collection tray as its floor and four walls: what a hand reaching into
        its opening may not touch. Their union is :meth:`collection_tray_box` less the
        inside."""
        (cx, cy, top), (ex, ey, depth) = self.collection_tray_position_m, self.collection_tray_extents_m
        w = self.collection_tray_wall_m
        wall_z, wall_h = top - (depth - w) / 2, depth - w  # the walls stand on the floor
        return [
            ("collection_tray/floor", np.array([cx, cy, top - depth + w / 2]), np.array([ex, ey, w])),
            ("collection_tray/wall -x", np.array([cx - (ex - w) / 2, cy, wall_z]), np.array([w, ey, wall_h])),
            ("collection_tray/wall +x", np.array([cx + (ex - w) / 2, cy, wall_z]), np.array([w, ey, wall_h])),
            ("collection_tray/wall -y", np.array([cx, cy - (ey - w) / 2, wall_z]), np.array([ex - 2 * w, w, wall_h])),
            ("collection_tray/wall +y", np.array([cx, cy + (ey - w) / 2, wall_z]), np.array([ex - 2 * w, w, wall_h])),
        ]

    def table_box(self) -> Box:
        """The table, its top at ``table_top_z_m``."""
        e = np.asarray(self.table_extents_m)
        return (
            "table",
            np.array([self.table_centre_xy_m[0], self.table_centre_xy_m[1], self.table_top_z_m - e[2] / 2]),
            e,
        )

    def furniture_boxes(self) -> list[Box]:
        """The trays (the sapling tray with its pods) and the table."""
        return [self.sapling_tray_box(), self.collection_tray_box(), self.table_box()]

    def layout(self) -> CellLayout:
        """The geometry alone (a subclass's options left out)."""
        from dataclasses import fields

        return CellLayout(**{f.name: getattr(self, f.name) for f in fields(CellLayout)})


def _vector(name: str, value, n: int) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        out = ()
    if len(out) != n or isinstance(value, (str, bytes)) or not all(np.isfinite(out)):
        raise ConfigError(f"cell.{name}: expected {n} finite numbers (m), got {value!r}")
    return out
