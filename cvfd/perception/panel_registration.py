"""Register the whole panel: where it stopped on the conveyor, from one wide depth view.

The conveyor stops a panel up to ±50 mm and ±10° from its nominal place: too far for
the per-slot prior (a slot's fit accepts 25 mm). So before the first slot the wrist
camera looks at the whole panel from :func:`panel_view_cameras` and the depth is
registered against the spec's geometry; every slot's prior then comes from the
registered panel (:meth:`PanelRegistration.registered_spec`).

The model is a point cloud with normals sampled from the spec (``panel`` frame): each
tube's outer cylinder (less what its collars cover) and each collar's outer cylinder
and mouth face (less what lies inside its tube). The depth, in the base frame, is
cropped to the box the panel can stand in and registered to the model placed at its
nominal pose by open3d's point-to-plane ICP with a Tukey loss (foliage, pods and the
tray edge are outliers), from several starts across the shift range (sideways in
steps of half a tube spacing, so that a row of alike tubes does not register one tube
off; towards and away from the robot in steps of half the range) and the yaw range. The best start by
fitness is refined on a finer cloud; the result is projected onto the conveyor's
freedom (a shift on the floor and a turn about the vertical).

A panel is refused (:class:`PanelRegistrationError`, with what to do) when the view
holds too little of it, the depth does not fit the spec (wrong spec, nothing there),
two registrations a tube apart fit alike (ambiguous), or it stands further off than
the workstation accepts.

Frames: ``base`` (robot), ``panel`` (see :mod:`cvfd.cell.panel`), ``cam`` (OpenCV: x right,
y down, z forward). Units: m, rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import pinocchio as pin

from cvfd.errors import ConfigError, PerceptionError
from cvfd.hal.types import CameraIntrinsics, RgbdFrame
from cvfd.cell.panel import PanelSpec, TubeSpec
from cvfd.perception.slot_fit import pixel_rays
from cvfd.screw.se3 import yaw_rad
from cvfd.typed_config import check_number

#: The model's sampling step on each surface (m).
MODEL_STEP_M = 0.004
#: Voxel sizes (m) of the multi-start stage and of the refinement.
COARSE_VOXEL_M = 0.012
FINE_VOXEL_M = 0.004
#: ICP correspondence distances (m): coarse stage, then refinement.
COARSE_DISTANCES_M = (0.04, 0.015)
FINE_DISTANCES_M = (0.012, 0.006)
#: A depth point within this of the model counts as fitting it (m).
FIT_DISTANCE_M = 0.008
#: Fewest depth points (after the coarse voxel grid) that can register a panel.
MIN_POINTS = 300
#: With an expected pose, only depth points this close to the model there are used (m).
NEAR_EXPECTED_M = 0.015
#: Two registrations that put a slot's mouth further apart than this (m) are different
#: answers (a tube off, a wide panel turned a few degrees); closer, either will do: the
#: slot fit finds the slot from its prior within 25 mm.
AMBIGUOUS_MOUTH_DISTANCE_M = 0.015
#: Below this height (m, base z) the depth is the conveyor's surface, not the panel.
FLOOR_CLEARANCE_M = 0.03


class PanelRegistrationError(PerceptionError):
    """The panel could not be registered: ``check`` names the test that failed."""

    def __init__(self, message: str, check: str):
        super().__init__(message)
        self.check = check


@dataclass(frozen=True)
class PanelRegistrationConfig:
    """How the panel is looked at and registered (``[panel_registration]``).

    Attributes
    ----------
    enabled : bool
        Register every arriving panel before its first slot (False: the spec's nominal
        pose is the prior, and the stopping error must stay within the slot fit's 25 mm).
    view_distance_m : float
        Camera to the middle of the slots' mouths (m, 0.3 to 1.0).
    view_elevation_deg : float
        The camera looks down at that point by this angle (deg, 0 to 80).
    max_shift_m : float
        Largest accepted distance of the panel's centre from its nominal place, in x
        and in y (m): past it the panel is refused (re-dock it).
    max_yaw_deg : float
        Largest accepted turn about the vertical through its centre (deg).
    min_fitness : float
        Least share of the depth points in the panel's box within 8 mm of the
        registered model (0 to 1).
    max_rms_m : float
        Largest rms distance of those points to the model (m).
    ambiguity_margin : float
        A second registration that puts some slot's mouth more than
        :data:`AMBIGUOUS_MOUTH_DISTANCE_M` from where the best one does, with a fitness
        within this of the best, makes the panel ambiguous (refused).
    at_harvest : bool
        Register a returning panel too, starting from where it was registered when
        planted, and move its slots' stored poses with it (off by default: grown plants
        hide most of the panel from these views; a harvest whose registration fails
        keeps the stored poses, as with it off).
    redock_deadband_m : float
        At harvest, a re-registered panel whose slots moved less than this (m) since
        it was planted is left where the planting put it: the registration's own
        repeatability is about that size, the redock's usually less.
    """

    enabled: bool = True
    view_distance_m: float = 0.50
    view_elevation_deg: float = 50.0
    max_shift_m: float = 0.055
    max_yaw_deg: float = 11.0
    min_fitness: float = 0.6
    max_rms_m: float = 0.004
    ambiguity_margin: float = 0.05
    at_harvest: bool = False
    redock_deadband_m: float = 0.001

    def __post_init__(self) -> None:
        for name, lo, hi in (
            ("view_distance_m", 0.3, 1.0),
            ("view_elevation_deg", 0.0, 80.0),
            ("max_shift_m", 0.0, 0.2),
            ("max_yaw_deg", 0.0, 30.0),
            ("min_fitness", 0.0, 1.0),
            ("max_rms_m", 1e-4, 0.02),
            ("ambiguity_margin", 0.0, 1.0),
            ("redock_deadband_m", 0.0, 0.01),
        ):
            check_number(f"panel_registration.{name}", getattr(self, name), lo, hi)

    @property
    def view_elevation_rad(self) -> float:
        return math.radians(self.view_elevation_deg)

    @property
    def max_yaw_rad(self) -> float:
        return math.radians(self.max_yaw_deg)


@dataclass(frozen=True)
class PanelRegistration:
    """The registered panel.

    ``T_base_panel``: its pose (panel frame in base; only x, y and the yaw differ from
    the spec's nominal pose). ``shift_m`` (2,): its centre's shift from the nominal
    place (base x, y; m); ``yaw_rad``: its turn about the vertical through its centre.
    ``fitness``: share of the cropped depth points within 8 mm of the model; ``rms_m``:
    their rms distance; ``points``: depth points used (after the fine voxel grid);
    ``runner_up_fitness``: the best fitness of a registration at least half a tube or 3°
    away (0 if none)."""

    T_base_panel: pin.SE3
    shift_m: np.ndarray
    yaw_rad: float
    fitness: float
    rms_m: float
    points: int
    runner_up_fitness: float

    def registered_spec(self, spec: PanelSpec) -> PanelSpec:
        """``spec`` standing where it was registered: its priors, its cell model."""
        return spec.placed_at(self.T_base_panel)

    def to_json(self) -> dict:
        return {
            "shift_mm": [round(float(v) * 1e3, 2) for v in self.shift_m],
            "yaw_deg": round(math.degrees(self.yaw_rad), 3),
            "fitness": round(self.fitness, 3),
            "rms_mm": round(self.rms_m * 1e3, 2),
            "points": self.points,
            "runner_up_fitness": round(self.runner_up_fitness, 3),
        }


# ---------------------------------------------------------------------------- the views


def _mouths_centre_m(spec: PanelSpec) -> np.ndarray:
    """(3,) middle of the box around the nominal slot mouths (base frame, m)."""
    mouths = np.array([T.translation for T in spec.nominal_slot_poses().values()])
    return (mouths.min(axis=0) + mouths.max(axis=0)) / 2


def look_at(eye_m: np.ndarray, target_m: np.ndarray) -> pin.SE3:
    """``T_base_cam`` of a camera at ``eye_m`` (3,) looking at ``target_m`` (3,), its
    image's rows level (camera x horizontal; not for a camera looking straight down)."""
    z = np.asarray(target_m, dtype=float) - np.asarray(eye_m, dtype=float)
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-6:
        raise ConfigError("look_at: the camera may not look straight up or down")
    x /= np.linalg.norm(x)
    return pin.SE3(np.column_stack([x, np.cross(z, x), z]), np.asarray(eye_m, dtype=float))


def panel_view_cameras(
    spec: PanelSpec, intrinsics: CameraIntrinsics, config: PanelRegistrationConfig = PanelRegistrationConfig()
) -> list[pin.SE3]:
    """The camera poses ``T_base_cam`` that together see the whole nominal panel with
    room for the accepted stopping error: from the robot's side, ``view_distance_m``
    from the middle of the slots' mouths, looking down by ``view_elevation_rad``; as
    many views side by side along the row as its width needs."""
    target = _mouths_centre_m(spec)
    R = spec.T_base_panel.rotation
    normal, row = R[:, 0], R[:, 1]  # away from the robot; along the tube row
    d, el = config.view_distance_m, config.view_elevation_rad
    reach = 2 * d * math.tan(math.atan2(intrinsics.width / 2, intrinsics.fx)) * 0.9
    width = (
        (len(spec.tubes) - 1) * spec.tube_spacing_m
        + max(t.outer_diameter_m for t in spec.tubes)
        + 2 * config.max_shift_m
    )
    n = max(1, math.ceil(width / reach))
    offsets = (np.arange(n) - (n - 1) / 2) * (width - reach) / max(n - 1, 1) if n > 1 else np.zeros(1)
    views = []
    for s in offsets:
        aim = target + s * row
        eye = aim - d * math.cos(el) * normal + np.array([0.0, 0.0, d * math.sin(el)])
        views.append(look_at(eye, aim))
    return views


# ---------------------------------------------------------------------------- the model


def _cylinder_points(radius_m: float, length_m: float, step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Points and outward normals (N, 3) on a cylinder about z from z = 0 to ``length_m``."""
    n_a = max(8, int(2 * math.pi * radius_m / step_m))
    n_z = max(2, int(length_m / step_m) + 1)
    a, z = np.meshgrid(np.linspace(0.0, 2 * math.pi, n_a, endpoint=False), np.linspace(0.0, length_m, n_z))
    normals = np.column_stack([np.cos(a.ravel()), np.sin(a.ravel()), np.zeros(a.size)])
    points = normals * radius_m
    points[:, 2] = z.ravel()
    return points, normals


def _annulus_points(r_in_m: float, r_out_m: float, step_m: float) -> np.ndarray:
    """Points (N, 3) on the annulus ``r_in..r_out`` in the z = 0 plane."""
    n_a = max(8, int(2 * math.pi * r_out_m / step_m))
    n_r = max(2, int((r_out_m - r_in_m) / step_m) + 1)
    r, a = np.meshgrid(np.linspace(r_in_m, r_out_m, n_r), np.linspace(0.0, 2 * math.pi, n_a, endpoint=False))
    return np.column_stack([r.ravel() * np.cos(a.ravel()), r.ravel() * np.sin(a.ravel()), np.zeros(r.size)])


def _tube_model(tube: TubeSpec, step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """One tube with its collars, tube frame: points and normals (N, 3)."""
    R = tube.outer_diameter_m / 2
    r_collar, r_bore = tube.collar_outer_diameter_m / 2, tube.slot_diameter_m / 2
    collars = [tube.T_tube_slot(j) for j in range(tube.n_slots)]
    p, n = _cylinder_points(R, tube.length_m, step_m)
    keep = np.ones(len(p), dtype=bool)
    for T in collars:  # the tube's surface under a collar is not seen
        q = (p - T.translation) @ T.rotation
        keep &= ~((np.hypot(q[:, 0], q[:, 1]) < r_collar) & (q[:, 2] > 0.0))
    points, normals = [p[keep]], [n[keep]]
    for T in collars:
        pc, nc = _cylinder_points(r_collar, tube.collar_length_m + R, step_m / 2)
        face = _annulus_points(r_bore, r_collar, step_m / 2)
        pc = np.vstack([pc, face])
        nc = np.vstack([nc, np.tile([0.0, 0.0, -1.0], (len(face), 1))])
        pb, nb = pc @ T.rotation.T + T.translation, nc @ T.rotation.T
        outside = np.hypot(pb[:, 0], pb[:, 1]) > R  # the collar inside the tube is not seen
        points.append(pb[outside])
        normals.append(nb[outside])
    return np.vstack(points), np.vstack(normals)


def panel_model_points(spec: PanelSpec, step_m: float = MODEL_STEP_M) -> tuple[np.ndarray, np.ndarray]:
    """The panel's visible surfaces sampled every ``step_m``: points and unit normals
    (N, 3) in the panel frame (m)."""
    points, normals = [], []
    for i, tube in enumerate(spec.tubes):
        p, n = _tube_model(tube, step_m)
        T = spec.T_panel_tube(i)
        points.append(p @ T.rotation.T + T.translation)
        normals.append(n @ T.rotation.T)
    return np.vstack(points), np.vstack(normals)


# ------------------------------------------------------------------------ registration


def depth_points_base(frame: RgbdFrame, T_base_cam: pin.SE3) -> np.ndarray:
    """The frame's valid depth pixels as points (N, 3) in the base frame (m)."""
    v, u = np.nonzero(np.isfinite(frame.depth_m) & (frame.depth_m > 0))
    p_cam = pixel_rays(frame.intrinsics, np.column_stack([u, v])) * frame.depth_m[v, u].astype(float)[:, None]
    return p_cam @ T_base_cam.rotation.T + T_base_cam.translation


def _panel_box(spec: PanelSpec, P_base: np.ndarray, config: PanelRegistrationConfig) -> tuple[np.ndarray, np.ndarray]:
    """The box (base frame, lo and hi (3,)) the panel can stand in: the extent of its
    model points ``P_base`` (N, 3) at the nominal pose, grown by the accepted shift and
    what the accepted yaw swings its ends by."""
    half_row = (len(spec.tubes) - 1) * spec.tube_spacing_m / 2 + max(t.outer_diameter_m for t in spec.tubes)
    grow = config.max_shift_m + half_row * math.sin(config.max_yaw_rad)
    lo, hi = P_base.min(axis=0) - grow, P_base.max(axis=0) + grow
    lo[2] = max(lo[2] + grow, FLOOR_CLEARANCE_M)
    hi[2] = P_base.max(axis=0)[2] + 0.01
    return lo, hi


def _cloud(points: np.ndarray, normals: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=float)))
    if normals is not None:
        cloud.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, dtype=float))
    return cloud


def _icp(source, target, T: np.ndarray, distances: tuple[float, ...], iterations: int) -> np.ndarray:
    reg = o3d.pipelines.registration
    for dist in distances:
        T = reg.registration_icp(
            source,
            target,
            dist,
            T,
            reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dist)),
            reg.ICPConvergenceCriteria(max_iteration=iterations),
        ).transformation
    return T


def _planar(T: pin.SE3) -> pin.SE3:
    """``T`` with only its turn about z and its x, y shift kept."""
    return pin.SE3(pin.utils.rotate("z", yaw_rad(T.rotation)), np.array([T.translation[0], T.translation[1], 0.0]))


def _about_centre(centre_m: np.ndarray, dx: float, dy: float, yaw: float) -> pin.SE3:
    """The floor motion that turns by ``yaw`` about the vertical through ``centre_m``
    (3,), then shifts by (dx, dy) (base frame)."""
    c = pin.SE3(np.eye(3), np.asarray(centre_m, dtype=float))
    return (
        pin.SE3(np.eye(3), np.array([dx, dy, 0.0])) * c * pin.SE3(pin.utils.rotate("z", yaw), np.zeros(3)) * c.inverse()
    )


def register_panel(
    views: list[tuple[RgbdFrame, pin.SE3]],
    spec: PanelSpec,
    config: PanelRegistrationConfig = PanelRegistrationConfig(),
    T_expected_base_panel: pin.SE3 | None = None,
) -> PanelRegistration:
    """Register ``spec``'s panel from depth images: ``views`` is a list of (frame,
    ``T_base_cam`` at its capture). ``T_expected_base_panel``: where the panel is known
    to stand to within a few millimetres (a returning panel: where it was registered
    when planted); the search starts there only, and only the depth within
    :data:`NEAR_EXPECTED_M` of the model there is used (the plants are not the
    panel). Raises :class:`PanelRegistrationError`."""
    if not views:
        raise PanelRegistrationError("no image of the panel to register it from", "views")
    model_p, model_n = panel_model_points(spec)
    T_nom = spec.T_base_panel
    model_base = model_p @ T_nom.rotation.T + T_nom.translation
    lo, hi = _panel_box(spec, model_base, config)
    scene = np.vstack([depth_points_base(f, T) for f, T in views])
    scene = scene[np.all((scene > lo) & (scene < hi), axis=1)]
    model = _cloud(model_base, model_n @ T_nom.rotation.T)
    coarse_model = model.voxel_down_sample(COARSE_VOXEL_M * 2 / 3)
    full = _cloud(scene)
    if T_expected_base_panel is not None:
        there = _cloud(model_p @ T_expected_base_panel.rotation.T + T_expected_base_panel.translation)
        near = np.asarray(full.compute_point_cloud_distance(there)) < NEAR_EXPECTED_M
        full = full.select_by_index(np.flatnonzero(near).tolist())
    coarse, fine = full.voxel_down_sample(COARSE_VOXEL_M), full.voxel_down_sample(FINE_VOXEL_M)
    if len(coarse.points) < MIN_POINTS:
        raise PanelRegistrationError(
            f"the camera sees only {len(coarse.points)} depth points where the panel should stand "
            f"(at least {MIN_POINTS} wanted): is a panel there, and is the camera's view clear?",
            "points",
        )

    # Starts: the scene moved back by the inverse of each candidate stopping error.
    centre = T_nom.act(spec.centre_in_panel_m)
    step = spec.tube_spacing_m / 2 if len(spec.tubes) > 1 else 0.04
    if T_expected_base_panel is None:
        n_y = max(1, math.ceil(config.max_shift_m / step))
        yaws = np.linspace(-config.max_yaw_rad, config.max_yaw_rad, 3) if config.max_yaw_rad > 0 else [0.0]
        # Along x (towards the robot) too: from the nominal depth a panel stopped 50 mm
        # further back is beyond the coarse ICP's first correspondence distance.
        dxs = np.array([-1.0, 0.0, 1.0]) * config.max_shift_m / 2
        starts = [
            _about_centre(centre, float(dx), float(dy), float(yaw)).inverse().homogeneous
            for dx in dxs
            for dy in np.arange(-n_y, n_y + 1) * step
            for yaw in yaws
        ]
    else:
        starts = [(T_nom * T_expected_base_panel.inverse()).homogeneous]
    results = []
    distances = COARSE_DISTANCES_M if T_expected_base_panel is None else COARSE_DISTANCES_M[1:]
    for T0 in starts:
        # Each candidate as the conveyor could have stopped the panel (a floor motion):
        # ICP's tilted answers are not panels, and must not make the best one look ambiguous.
        T = _planar(pin.SE3(_icp(coarse, coarse_model, T0, distances, 15)).inverse()).inverse().homogeneous
        fit = o3d.pipelines.registration.evaluate_registration(coarse, coarse_model, FIT_DISTANCE_M, T).fitness
        results.append((fit, T))
    results.sort(key=lambda r: -r[0])
    best_fit, T_best = results[0]
    T_scene_model = pin.SE3(_icp(fine, model, T_best, FINE_DISTANCES_M, 30))
    T_base_panel = _planar(T_scene_model.inverse()) * T_nom
    ev = o3d.pipelines.registration.evaluate_registration(
        fine, model, FIT_DISTANCE_M, (T_nom * T_base_panel.inverse()).homogeneous
    )
    moved = T_base_panel * T_nom.inverse()
    new_centre = T_base_panel.act(spec.centre_in_panel_m)
    shift = (new_centre - centre)[:2]
    yaw = yaw_rad(moved.rotation)

    mouths = np.array([T.translation for T in spec.nominal_slot_poses().values()])  # (S, 3) base frame

    def mouths_at(T: np.ndarray) -> np.ndarray:
        # T maps the scene onto the nominal model: its inverse is the panel's motion.
        m = pin.SE3(T).inverse()
        return mouths @ m.rotation.T + m.translation

    best_mouths = mouths_at(T_best)

    def far(T: np.ndarray) -> bool:
        # Far: the two registrations put some slot's mouth further apart than the slot
        # fit can be trusted to find it from (a tube off, or a turn of a wide panel).
        return bool(np.max(np.linalg.norm(mouths_at(T) - best_mouths, axis=1)) > AMBIGUOUS_MOUTH_DISTANCE_M)

    runner_up = max((fit for fit, T in results[1:] if far(T)), default=0.0)
    reg = PanelRegistration(
        T_base_panel, shift, yaw, float(ev.fitness), float(ev.inlier_rmse), len(fine.points), float(runner_up)
    )
    where = f"(shift {shift[0] * 1e3:+.1f}, {shift[1] * 1e3:+.1f} mm, yaw {math.degrees(yaw):+.2f} deg)"
    if reg.fitness < config.min_fitness or reg.rms_m > config.max_rms_m:
        raise PanelRegistrationError(
            f"the depth does not match panel spec {spec.name!r}: {reg.fitness:.0%} of the points fit its tubes "
            f"and collars (at least {config.min_fitness:.0%} wanted), rms {reg.rms_m * 1e3:.1f} mm "
            f"{where}; check that the panel is a {spec.name!r}, that nothing stands in front of it and that the "
            f"camera's mount has not moved (cvfd calibrate check)",
            "fit",
        )
    if best_fit - runner_up < config.ambiguity_margin:
        raise PanelRegistrationError(
            f"panel {spec.name!r} registers about as well {where} as a tube or a few degrees away "
            f"(fitness {best_fit:.2f} against {runner_up:.2f}): its tubes look alike from here; widen the view "
            f"([panel_registration] view_distance_m) so that both ends of the row are seen",
            "ambiguous",
        )
    if max(abs(shift[0]), abs(shift[1])) > config.max_shift_m or abs(yaw) > config.max_yaw_rad:
        raise PanelRegistrationError(
            f"the panel stands {where} from its nominal place, beyond what the workstation accepts "
            f"(±{config.max_shift_m * 1e3:.0f} mm, ±{math.degrees(config.max_yaw_rad):.0f} deg): re-dock it",
            "too_far",
        )
    return reg
