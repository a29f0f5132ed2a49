"""The workcell's other objects: pods, the sapling tray, the collection tray, the table,
and the plants that grow in the slots.

Every object is a :class:`~sim_backend.world.WorldObject` whose mesh comes from trimesh
primitives (boxes, cylinders, icospheres, a revolved profile) and manifold3d booleans,
watertight. Frames (metres, z up unless said otherwise):

``pod``
    Centre of the pod's top face, z up; the pod hangs below (z from -0.040 to 0).
``sapling tray``
    Centre of the grid of cells, at the height of the pods' tops, z up; cell
    ``index = row * cols + col``, row along the tray's x (row 0 at -x), col along y.
    A pod in its cell has ``T_tray_pod`` = translation to the cell (plus its scatter in
    the pocket, :meth:`SaplingTray.scatter_pods`), no rotation.
``collection tray``
    Centre of the open top (the opening), z up; the box hangs below.
``table``
    Centre of the table's top face, z up.
``plant``
    The slot frame it was planted in (z along the slot axis into the tube): the stem
    runs along -z out of the mouth; the foliage sits around the stem's tip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
import trimesh
from trimesh.creation import box, cylinder, icosphere, revolve

from cvfd.cell.layout import CellLayout
from cvfd.errors import DataError
from sim_backend.world import World, WorldObject

#: The furniture's sizes are cvfd's (one definition: cvfd.cell.layout); the simulated
#: cell is built from them.
_CELL = CellLayout()

# Pods ------------------------------------------------------------------------------------
#: Pod: square cross-section, 15 mm at its widest (the top, as in the paper), tapering
#: to 10 mm at the bottom, 40 mm high.
POD_TOP_WIDTH_M = _CELL.pod_width_m
POD_BOTTOM_WIDTH_M = 0.010
POD_HEIGHT_M = _CELL.pod_height_m
#: How deep the pod's top sits inside the slot's mouth, along the slot axis, once
#: transplanted (m). Must agree with ``sim_backend.farmer.Layout.insertion_depth_m``
#: (where the farmer's hand, holding the pod by its top, lets go).
POD_SEATED_DEPTH_M = 0.02
POD_COLOUR = (0.45, 0.30, 0.18)  # coir / peat


def pod_mesh(
    top_width_m: float = POD_TOP_WIDTH_M, bottom_width_m: float = POD_BOTTOM_WIDTH_M, height_m: float = POD_HEIGHT_M
) -> trimesh.Trimesh:
    """A square frustum in the pod frame: top face (``top_width_m`` square) at z = 0,
    bottom (``bottom_width_m``) at z = -``height_m``; sides along the frame's x and y."""
    if not 0.0 < bottom_width_m <= top_width_m or not height_m > 0.0:
        raise DataError(
            f"pod: need 0 < bottom width <= top width and height > 0, got {bottom_width_m}, {top_width_m}, {height_m}"
        )
    # A profile revolved in 4 sections is a square frustum; radii are half-diagonals.
    half_diagonal = 1.0 / math.sqrt(2.0)
    profile = [
        [0.0, -height_m],
        [bottom_width_m * half_diagonal, -height_m],
        [top_width_m * half_diagonal, 0.0],
        [0.0, 0.0],
    ]
    mesh = revolve(profile, sections=4)
    # revolve puts the corners on the axes; turn by 45 deg to put the faces there.
    mesh.apply_transform(pin.SE3(pin.utils.rotate("z", math.pi / 4), np.zeros(3)).homogeneous)
    return mesh


def make_pod(name: str, T_base_pod: pin.SE3) -> WorldObject:
    """A pod (kind ``pod``) at ``T_base_pod`` (frame at its top, z up)."""
    return WorldObject(name, "pod", pod_mesh(), pin.SE3(T_base_pod), POD_COLOUR)


def T_slot_pod_seated(depth_m: float = POD_SEATED_DEPTH_M) -> pin.SE3:
    """Pose of a fully inserted pod in the slot frame: its top ``depth_m`` inside the
    mouth on the axis, its z (up) against the slot's z (bottom first into the tube),
    its x along the slot's x."""
    return pin.SE3(pin.utils.rotate("x", math.pi), np.array([0.0, 0.0, depth_m]))


# Sapling tray ----------------------------------------------------------------------------
#: How far the pods' tops stand above the tray's top surface (m): room for the fingers.
POD_PROTRUSION_M = _CELL.pod_protrusion_m
#: Clearance of a cell's pocket around a pod's top width (m), and below its bottom.
POCKET_CLEARANCE_M = 0.002
POCKET_FLOOR_GAP_M = 0.001
#: Least gap a scattered pod keeps to its pocket's wall (m): it rests in the pocket, it
#: does not press into the wall (the scatter is clipped at the clearance less this).
POCKET_WALL_GAP_M = 0.0001
#: Rim of tray around the outer cells (m), and least material below the pockets (m).
TRAY_MARGIN_M = _CELL.sapling_tray_rim_m
MIN_TRAY_FLOOR_M = 0.005
SAPLING_TRAY_COLOUR = (0.15, 0.15, 0.16)  # black plastic


@dataclass
class SaplingTray:
    """A block with a grid of square pockets, each holding a pod, at a known pose.

    The fingers close along the base's y on a pod (hand pointing down), so cells are
    spaced wider along y (the open fingers must pass beside the neighbours).

    Attributes
    ----------
    T_base_tray : pin.SE3
        Tray frame (grid centre, at the pods' top height, z up) in the base frame.
    rows, cols : int
        Cells along the tray's x and y; odd counts put a cell at the tray frame.
    pitch_x_m, pitch_y_m : float
        Cell spacing along x and y (m).
    base_height_m : float
        Height of the tray frame above the surface the tray stands on (m).
    rim_m : float
        How far the block reaches beyond the outer cells' pitch (m).
    name, pod_prefix : str
        The tray's object name; pods are named ``{pod_prefix}{index}``.
    occupied : list of bool
        Which cells still hold their pod (all, at first).
    pod_offsets_m : list of (2,) arrays
        Where each cell's pod really sits in its pocket: its offset (m) along the tray's
        x and y from the cell's centre (all zero at first; :meth:`scatter_pods` draws
        them). The pocket leaves :data:`POCKET_CLEARANCE_M` around the pod, so a pod put
        in by hand is never exactly where the cell was commissioned.
    """

    T_base_tray: pin.SE3
    rows: int = 7
    cols: int = 3
    pitch_x_m: float = 0.04
    pitch_y_m: float = 0.065
    base_height_m: float = 0.10
    rim_m: float = TRAY_MARGIN_M
    name: str = "sapling_tray"
    pod_prefix: str = "pod"
    occupied: list[bool] = field(default_factory=list)
    pod_offsets_m: list[np.ndarray] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.rows < 1 or self.cols < 1:
            raise DataError(f"sapling tray: need rows, cols >= 1, got {self.rows}, {self.cols}")
        least = POD_TOP_WIDTH_M + 2 * POCKET_CLEARANCE_M
        if self.pitch_x_m < least or self.pitch_y_m < least:
            raise DataError(f"sapling tray: cell pitch must be >= {least} m, got {self.pitch_x_m}, {self.pitch_y_m}")
        if self.base_height_m < POD_HEIGHT_M + POCKET_FLOOR_GAP_M + MIN_TRAY_FLOOR_M:
            raise DataError(f"sapling tray: base_height_m {self.base_height_m} m leaves no room for the pockets")
        if not self.occupied:
            self.occupied = [True] * (self.rows * self.cols)
        if len(self.occupied) != self.rows * self.cols:
            raise DataError(f"sapling tray: occupied has {len(self.occupied)} cells, expected {self.rows * self.cols}")
        if not self.pod_offsets_m:
            self.pod_offsets_m = [np.zeros(2) for _ in range(self.rows * self.cols)]
        if len(self.pod_offsets_m) != self.rows * self.cols:
            raise DataError(
                f"sapling tray: pod_offsets_m has {len(self.pod_offsets_m)} cells, expected {self.rows * self.cols}"
            )

    @property
    def n_cells(self) -> int:
        return self.rows * self.cols

    def _check(self, index: int) -> None:
        if not 0 <= index < self.n_cells:
            raise DataError(f"sapling tray has cells 0..{self.n_cells - 1}, not {index}")

    def cell_offset_m(self, index: int) -> np.ndarray:
        """(3,) position of cell ``index``'s pod top in the tray frame (m)."""
        self._check(index)
        row, col = divmod(index, self.cols)
        return np.array(
            [(row - (self.rows - 1) / 2) * self.pitch_x_m, (col - (self.cols - 1) / 2) * self.pitch_y_m, 0.0]
        )

    def cell_pose(self, index: int) -> pin.SE3:
        """``T_base_pod`` of a pod sitting in the middle of cell ``index``'s pocket (what
        a cell is commissioned with)."""
        return self.T_base_tray * pin.SE3(np.eye(3), self.cell_offset_m(index))

    def pod_pose(self, index: int) -> pin.SE3:
        """``T_base_pod`` of the pod of cell ``index`` where it really sits in its pocket
        (:attr:`pod_offsets_m`; the cell pose when not scattered)."""
        dx, dy = self.pod_offsets_m[index] if 0 <= index < self.n_cells else (0.0, 0.0)
        return self.cell_pose(index) * pin.SE3(np.eye(3), np.array([dx, dy, 0.0]))

    def scatter_pods(self, rng: np.random.Generator, sigma_m: float) -> None:
        """Draw where each pod sits in its pocket (call before :meth:`add_to_world`, and
        again when the tray is refilled): Gaussian offsets along the tray's x and y of
        ``sigma_m`` (m), clipped so that the pod stays inside its pocket without touching
        its wall. ``sigma_m`` 0: every pod in the middle (no draws)."""
        if not (np.isfinite(sigma_m) and sigma_m >= 0.0):
            raise DataError(f"sapling tray: pod scatter sigma must be a finite number >= 0 m, got {sigma_m!r}")
        if sigma_m == 0.0:
            self.pod_offsets_m = [np.zeros(2) for _ in range(self.n_cells)]
            return
        # Drawn for every cell in a fixed order, so that an empty cell does not shift the
        # other pods' draws.
        reach = POCKET_CLEARANCE_M - POCKET_WALL_GAP_M
        draws = np.clip(rng.normal(0.0, sigma_m, size=(self.n_cells, 2)), -reach, reach)
        self.pod_offsets_m = [d for d in draws]

    def pod_name(self, index: int) -> str:
        self._check(index)
        return f"{self.pod_prefix}{index}"

    def pod_poses(self) -> dict[int, pin.SE3]:
        """``T_base_pod`` of every cell that still holds its pod, by cell index, where
        the pod really sits (:meth:`pod_pose`)."""
        return {i: self.pod_pose(i) for i in range(self.n_cells) if self.occupied[i]}

    def take(self, index: int) -> str:
        """Mark cell ``index`` empty and return the name of its pod (the object stays in
        the world: whoever took it moves it). Raises DataError for an empty cell."""
        self._check(index)
        if not self.occupied[index]:
            raise DataError(f"sapling tray cell {index} is empty")
        self.occupied[index] = False
        return self.pod_name(index)

    def remove_pod(self, world: World, index: int) -> None:
        """Take cell ``index``'s pod out of the world (fault injection: an empty cell)."""
        name = self.take(index)
        world.remove(name)

    @property
    def extents_xy_m(self) -> tuple[float, float]:
        """The tray block's size along the tray's x and y (m)."""
        return (self.rows * self.pitch_x_m + 2 * self.rim_m, self.cols * self.pitch_y_m + 2 * self.rim_m)

    def mesh(self) -> trimesh.Trimesh:
        """The tray block with its pockets, tray frame."""
        top = -POD_PROTRUSION_M
        floor = -POD_HEIGHT_M - POCKET_FLOOR_GAP_M
        ex, ey = self.extents_xy_m
        height = self.base_height_m + top
        block = box(extents=[ex, ey, height])
        block.apply_translation([0.0, 0.0, top - height / 2])
        pocket_width = POD_TOP_WIDTH_M + 2 * POCKET_CLEARANCE_M
        pocket_height = top - floor + POCKET_FLOOR_GAP_M  # pokes out of the top: no coincident faces
        pockets = []
        for i in range(self.n_cells):
            p = box(extents=[pocket_width, pocket_width, pocket_height])
            p.apply_translation(self.cell_offset_m(i) + np.array([0.0, 0.0, floor + pocket_height / 2]))
            pockets.append(p)
        return trimesh.boolean.difference([block, *pockets], engine="manifold")

    def add_to_world(self, world: World) -> list[WorldObject]:
        """Add the tray (kind ``sapling_tray``) and a pod (kind ``pod``) per occupied cell."""
        added = [
            world.add(
                WorldObject(self.name, "sapling_tray", self.mesh(), pin.SE3(self.T_base_tray), SAPLING_TRAY_COLOUR)
            )
        ]
        added += [world.add(make_pod(self.pod_name(i), T)) for i, T in self.pod_poses().items()]
        return added


# Collection tray and table ---------------------------------------------------------------
#: Wall and floor thickness of the collection tray (m).
COLLECTION_TRAY_WALL_M = _CELL.collection_tray_wall_m
COLLECTION_TRAY_COLOUR = (0.20, 0.35, 0.65)
TABLE_COLOUR = (0.55, 0.50, 0.45)


def collection_tray_mesh(
    extents_m: tuple[float, float, float], wall_m: float = COLLECTION_TRAY_WALL_M
) -> trimesh.Trimesh:
    """An open box, frame at the centre of its opening (z up): outer ``extents_m``
    (x, y, depth) in m, walls and floor ``wall_m`` thick."""
    ex, ey, depth = extents_m
    w = wall_m
    if not (ex > 2 * w and ey > 2 * w and depth > w):
        raise DataError(f"collection tray extents {extents_m} m too small for {w} m walls")
    outer = box(extents=[ex, ey, depth])
    outer.apply_translation([0.0, 0.0, -depth / 2])
    inner = box(extents=[ex - 2 * w, ey - 2 * w, depth])  # reaches past the top: opens it
    inner.apply_translation([0.0, 0.0, -depth / 2 + w])
    return trimesh.boolean.difference([outer, inner], engine="manifold")


def make_collection_tray(
    T_base_tray: pin.SE3,
    extents_m: tuple[float, float, float] = _CELL.collection_tray_extents_m,
    name: str = "collection_tray",
    wall_m: float = COLLECTION_TRAY_WALL_M,
) -> WorldObject:
    """The collection tray (kind ``tray``) at ``T_base_tray`` (centre of the opening)."""
    return WorldObject(
        name, "tray", collection_tray_mesh(extents_m, wall_m), pin.SE3(T_base_tray), COLLECTION_TRAY_COLOUR
    )


def make_table(
    T_base_table: pin.SE3, extents_m: tuple[float, float, float] = _CELL.table_extents_m, name: str = "table"
) -> WorldObject:
    """A table (kind ``table``): a box of ``extents_m`` (m) whose top face is centred at
    ``T_base_table``. The robot's base link stands on it: the collision reflex must
    skip the pair (base link, table)."""
    mesh = box(extents=list(extents_m))
    mesh.apply_translation([0.0, 0.0, -extents_m[2] / 2])
    return WorldObject(name, "table", mesh, pin.SE3(T_base_table), TABLE_COLOUR)


# Plants ----------------------------------------------------------------------------------
FOLIAGE_COLOUR = (0.13, 0.42, 0.12)
STEM_COLOUR = (0.55, 0.70, 0.35)


@dataclass(frozen=True)
class PlantShape:
    """Size of a plant between growth 0 (just transplanted) and 1 (ready to harvest);
    sizes grow linearly with growth. Lengths in m.

    Attributes
    ----------
    stem_diameter_m : float
        The stem the fingers grip at the mouth (8 mm).
    stem_root_depth_m : float
        Where the stem starts, inside the mouth along the slot axis: the pod's top.
    stem_length_sapling_m, stem_length_grown_m : float
        How far the stem stands out of the mouth along the axis.
    foliage_radius_sapling_m, foliage_radius_grown_m : float
        Radius of the foliage's central lobe; the side lobes scale with it. At full
        growth the foliage hides the mouth from the front and reaches the neighbouring
        slots' foliage (slot spacing 0.08 m, tube spacing 0.10 m).
    """

    stem_diameter_m: float = 0.008
    stem_root_depth_m: float = POD_SEATED_DEPTH_M
    stem_length_sapling_m: float = 0.010
    stem_length_grown_m: float = 0.030
    foliage_radius_sapling_m: float = 0.012
    foliage_radius_grown_m: float = 0.050


#: Foliage: a flattened central lobe lifted above the stem's tip, side lobes around it
#: (relative to the central radius R): centre lift, lobe distance and lobe radius.
FOLIAGE_LIFT = 0.3
FOLIAGE_FLATTEN = 0.75
LOBE_DISTANCE = 0.8
LOBE_RADIUS = 0.55
#: The lowest lobe hangs forward and down (this much of "up" taken off its direction),
#: over the mouth, as leaves droop.
FRONT_DOWN_TILT = 0.7
#: Relative size jitter of the lobes when an rng is given.
FOLIAGE_JITTER = 0.1
#: Icosphere subdivisions: 2 = 320 triangles for the central lobe, 1 = 80 per side lobe.
CENTRAL_SUBDIVISIONS = 2
LOBE_SUBDIVISIONS = 1
#: Segments around the stem.
STEM_SECTIONS = 12


@dataclass(frozen=True)
class Plant:
    """A plant's objects in the world. ``T_base_plant`` is the slot frame it was
    planted in; ``growth`` in [0, 1]."""

    stem_name: str
    foliage_name: str
    growth: float
    T_base_plant: pin.SE3


def _check_growth(growth: float) -> float:
    if not (isinstance(growth, (int, float)) and 0.0 <= growth <= 1.0):
        raise DataError(f"plant growth must be in [0, 1], got {growth!r}")
    return float(growth)


def _lerp(a: float, b: float, t: float) -> float:
    return a + (b - a) * t


def stem_mesh(growth: float, shape: PlantShape = PlantShape()) -> trimesh.Trimesh:
    """The stem in the plant (slot) frame: a cylinder on the z axis from
    ``+stem_root_depth_m`` (inside the mouth) out to the stem's tip at -length."""
    g = _check_growth(growth)
    tip = -_lerp(shape.stem_length_sapling_m, shape.stem_length_grown_m, g)
    return cylinder(
        radius=shape.stem_diameter_m / 2,
        segment=[[0.0, 0.0, shape.stem_root_depth_m], [0.0, 0.0, tip]],
        sections=STEM_SECTIONS,
    )


def foliage_mesh(
    growth: float, up_in_plant: np.ndarray, shape: PlantShape = PlantShape(), rng: np.random.Generator | None = None
) -> trimesh.Trimesh:
    """The foliage in the plant (slot) frame: the union of a flattened central lobe
    above the stem's tip and five side lobes (left, right, up, front, front-down),
    spread in the world's horizontal (``up_in_plant``: the base's z in the plant frame).
    ``rng`` jitters the lobes' sizes by up to 10 % (None: none)."""
    g = _check_growth(growth)
    up = np.asarray(up_in_plant, dtype=float)
    up = up / np.linalg.norm(up)
    lateral = np.array([1.0, 0.0, 0.0]) - up[0] * up  # the slot's x, made horizontal
    lateral /= np.linalg.norm(lateral)
    front = np.cross(up, lateral)  # horizontal, towards the robot (out of the slot)
    if front @ np.array([0.0, 0.0, -1.0]) < 0.0:
        front = -front
    R = _lerp(shape.foliage_radius_sapling_m, shape.foliage_radius_grown_m, g)
    tip = np.array([0.0, 0.0, -_lerp(shape.stem_length_sapling_m, shape.stem_length_grown_m, g)])
    centre = tip + FOLIAGE_LIFT * R * up

    def jitter() -> float:
        return 1.0 + rng.uniform(-FOLIAGE_JITTER, FOLIAGE_JITTER) if rng is not None else 1.0

    central = icosphere(subdivisions=CENTRAL_SUBDIVISIONS, radius=1.0)
    frame = np.column_stack([lateral, front, up])
    scale = np.diag([R * jitter(), R * jitter(), FOLIAGE_FLATTEN * R * jitter()])
    T = np.eye(4)
    T[:3, :3] = frame @ scale
    T[:3, 3] = centre
    central.apply_transform(T)
    lobes = [central]
    front_down = front - FRONT_DOWN_TILT * up
    for d in (lateral, -lateral, up, front, front_down / np.linalg.norm(front_down)):
        lobe = icosphere(subdivisions=LOBE_SUBDIVISIONS, radius=LOBE_RADIUS * R * jitter())
        lobe.apply_translation(centre + LOBE_DISTANCE * R * d)
        lobes.append(lobe)
    return trimesh.boolean.union(lobes, engine="manifold")


def add_plant(
    world: World,
    T_base_slot: pin.SE3,
    growth: float,
    name: str = "plant",
    shape: PlantShape = PlantShape(),
    rng: np.random.Generator | None = None,
) -> Plant:
    """Add a plant growing out of the slot at ``T_base_slot``: ``{name}/stem`` (kind
    ``stem``, collides) and ``{name}/foliage`` (kind ``foliage``, does not collide: it
    bends), both in the plant frame = ``T_base_slot``. ``growth`` in [0, 1]."""
    g = _check_growth(growth)
    T = pin.SE3(T_base_slot)
    up = T.rotation.T @ np.array([0.0, 0.0, 1.0])
    stem = WorldObject(f"{name}/stem", "stem", stem_mesh(g, shape), T, STEM_COLOUR, collides=True)
    foliage = WorldObject(
        f"{name}/foliage", "foliage", foliage_mesh(g, up, shape, rng), pin.SE3(T), FOLIAGE_COLOUR, collides=False
    )
    world.add(stem)
    world.add(foliage)
    return Plant(stem.name, foliage.name, g, pin.SE3(T))


def regrow_plant(
    world: World, plant: Plant, growth: float, shape: PlantShape = PlantShape(), rng: np.random.Generator | None = None
) -> Plant:
    """Replace ``plant``'s meshes by those of ``growth``, where its objects now are."""
    g = _check_growth(growth)
    stem, foliage = world.objects[plant.stem_name], world.objects[plant.foliage_name]
    up = foliage.T_base_obj.rotation.T @ np.array([0.0, 0.0, 1.0])
    for old, mesh in ((stem, stem_mesh(g, shape)), (foliage, foliage_mesh(g, up, shape, rng))):
        world.remove(old.name)
        # A new object, so that no cached collision geometry of the old mesh survives.
        world.add(
            WorldObject(old.name, old.kind, mesh, pin.SE3(old.T_base_obj), old.colour, old.collides, old.attached_to)
        )
    return Plant(plant.stem_name, plant.foliage_name, g, plant.T_base_plant)
