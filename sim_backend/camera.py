"""The simulated wrist camera: a RealSense-D415-like RGB-D sensor rendered by ray casting.

:class:`SimCamera` implements :class:`cvfd.hal.protocols.Camera`. Each capture casts one
ray per colour pixel into an open3d ``RaycastingScene`` built from
:meth:`sim_backend.world.World.render_meshes` (rebuilt only when ``World.version``
changed), from the camera pose ``T_base_cam = pose_provider() * T_hand_cam_true``
(the calibrated hand-eye ``T_hand_cam``, which is what cvfd is told, times the mount's
error, identity unless set), and turns the hits into what a D415 with depth aligned to
colour delivers:

- **colour** (H, W, 3) uint8 RGB: each object's colour (or, on an object with a
  ``texture``, the print's albedo at the hit point), Lambertian shading with the light
  at the camera (``ambient + (1 - ambient) * cos(incidence)``; no distance fall-off,
  the camera's auto-exposure hides it), Gaussian noise per channel;
- **depth** (H, W) float32 metres, z-depth along the optical axis, 0 = no depth:
  stereo noise with standard deviation ``z**2 * subpixel / (focal * baseline)``,
  quantised like the z16 stream (depth scale 0.001: whole millimetres), no depth outside
  the sensor's range, in a band of pixels on the far (occluded) side of depth
  discontinuities and in blobs on dark surfaces.

Frames: the camera frame is OpenCV's (x right, y down, z forward), pixel centres at integer
coordinates, as :class:`cvfd.hal.types.CameraIntrinsics` says: the pixel ``(u, v)`` (column,
row) sees along ``((u - cx) / fx, (v - cy) / fy, 1)``.

Noise and faults are seeded (:attr:`SimCameraConfig.seed`, or the ``rng`` given): the
same world, poses and seed give the same frames. Faults (:class:`CameraFaults`: dropped
frames, depth holes) are off by default and draw from their own random stream, so that
switching them on does not change the noise of the frames that do arrive.

Ground truth (:meth:`SimCamera.render_truth`) is for tests and the judge; cvfd gets :meth:`SimCamera.capture`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np
import open3d as o3d
import pinocchio as pin
from scipy.special import ndtri

from cvfd.errors import CameraError
from cvfd.hal.types import CameraIntrinsics, RgbdFrame
from sim_backend.camera_config import Z16_MAX_COUNT, CameraFaults, DepthHole, SimCameraConfig
from sim_backend.world import World

#: open3d's ``create_rays_pinhole`` casts pixel (u, v) through (u + 0.5, v + 0.5) of its
#: intrinsic matrix (pixel corners at integers); OpenCV and CameraIntrinsics put pixel
#: centres at integers. Shifting the principal point by this much makes them agree.
OPEN3D_PIXEL_CENTRE_OFFSET_PX = 0.5

#: What a RealSense pipeline waits for a frame before it gives up (``wait_for_frames``).
FRAME_TIMEOUT_MS = 5000

#: Rec. 709 luma weights: the albedo of a colour as the sensor's IR imagers roughly see it.
LUMA_WEIGHTS_RGB = np.array([0.2126, 0.7152, 0.0722])

#: Stand-in for "infinitely far" where a ray hits nothing, for the edge-band filter.
_FAR_AWAY_M = 1.0e6

#: Quantiles of the standard normal distribution at 2**16 evenly spaced probabilities: indexing it
#: with uniform 16-bit integers draws normal variates (tails cut at about 4.3 sigma) four times
#: faster than ``Generator.standard_normal``, which matters at 0.9 million colour samples a frame.
_NORMAL_TABLE_SIZE = 1 << 16
_NORMAL_TABLE = ndtri((np.arange(_NORMAL_TABLE_SIZE) + 0.5) / _NORMAL_TABLE_SIZE).astype(np.float32)


def _standard_normal(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """float32 array of ``shape`` of (nearly) standard normal variates, from ``rng``."""
    return _NORMAL_TABLE[rng.integers(0, _NORMAL_TABLE_SIZE, size=shape, dtype=np.uint16)]


# --------------------------------------------------------------------------- rendering


@dataclass(frozen=True)
class _Scene:
    """A ray-casting scene of one world version. ``names`` (G + 1,) object array and
    ``albedo_rgb`` (G + 1, 3) float32 per geometry id; the extra last entry (index G)
    stands for "no hit": name ``""``, the background colour. ``textures``: per textured
    geometry, ``(geometry id, texture, T_base_obj)`` (see ``WorldObject.texture``)."""

    scene: o3d.t.geometry.RaycastingScene
    version: int
    names: np.ndarray
    albedo_rgb: np.ndarray
    textures: tuple = ()

    @property
    def miss_index(self) -> int:
        return len(self.names) - 1


@dataclass(frozen=True)
class _Hits:
    """What the rays of one pose hit, per pixel, (H, W) row-major.

    ``depth_m`` float32 z-depth, 0 where nothing was hit; ``hit`` bool; ``index`` int
    geometry index into the scene's tables (the miss index where nothing was hit);
    ``normals`` (H, W, 3) float32 unit face normals (base frame); ``rays`` (H, W, 6)
    float32 base-frame origin and direction (direction's camera-frame z is 1)."""

    depth_m: np.ndarray
    hit: np.ndarray
    index: np.ndarray
    normals: np.ndarray
    rays: np.ndarray

    def cos_incidence(self, inverse_ray_length: np.ndarray) -> np.ndarray:
        """(H, W) float32 in [0, 1]: |cos| of the angle between ray and surface normal
        (two-sided: open meshes or inward normals still shade by the angle), 0 where
        nothing was hit. ``inverse_ray_length`` (H, W): 1 / |direction| per pixel."""
        n, d = self.normals, self.rays[..., 3:]
        dot = n[..., 0] * d[..., 0] + n[..., 1] * d[..., 1] + n[..., 2] * d[..., 2]
        cos = np.minimum(np.abs(dot) * inverse_ray_length, np.float32(1.0))
        return np.where(self.hit, cos, np.float32(0.0))

    def points_base_m(self) -> np.ndarray:
        """(H, W, 3) float32 base-frame surface points (meaningless where not ``hit``)."""
        return self.rays[..., :3] + self.depth_m[..., None] * self.rays[..., 3:]


def _build_scene(world: World, background_rgb: tuple[float, float, float]) -> _Scene:
    """A RaycastingScene of every mesh of ``world`` (base frame); geometry ids are the
    order of ``render_meshes`` (checked, since the tables index by them)."""
    scene = o3d.t.geometry.RaycastingScene()
    names: list[str] = []
    colours, textures = [], []
    for name, mesh, colour in world.render_meshes():
        if len(mesh.faces) == 0:
            continue  # nothing to see; open3d refuses empty meshes
        # open3d's stubs drop the defaults of Tensor's dtype and device (the array's, the CPU).
        vertices = o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32))  # type: ignore[call-overload]
        faces = o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32))  # type: ignore[call-overload]
        gid = scene.add_triangles(vertices, faces)
        assert gid == len(names), "open3d geometry ids are expected to count from 0"
        names.append(name)
        colours.append(colour)
        obj = world.objects[name]
        if obj.texture is not None:
            textures.append((gid, obj.texture, pin.SE3(obj.T_base_obj)))
    names.append("")
    colours.append(background_rgb)
    return _Scene(
        scene=scene,
        version=world.version,
        names=np.array(names, dtype=object),
        albedo_rgb=np.clip(np.asarray(colours, dtype=np.float32).reshape(-1, 3), 0.0, 1.0),
        textures=tuple(textures),
    )


def _open3d_intrinsic_matrix(intrinsics: CameraIntrinsics) -> np.ndarray:
    """3x3 matrix for ``create_rays_pinhole`` that casts pixel (u, v) through OpenCV's
    pixel centre (u, v) (see :data:`OPEN3D_PIXEL_CENTRE_OFFSET_PX`)."""
    K = intrinsics.K.copy()
    K[0, 2] += OPEN3D_PIXEL_CENTRE_OFFSET_PX
    K[1, 2] += OPEN3D_PIXEL_CENTRE_OFFSET_PX
    return K


def _cast(scene: _Scene, intrinsics: CameraIntrinsics, T_base_cam: pin.SE3) -> _Hits:
    """Cast one ray per pixel from camera pose ``T_base_cam`` (OpenCV camera frame)."""
    extrinsic = T_base_cam.inverse().homogeneous  # create_rays_pinhole wants world-to-camera
    # open3d's stubs drop the defaults of Tensor's dtype and device (the array's, the CPU).
    K = o3d.core.Tensor(_open3d_intrinsic_matrix(intrinsics))  # type: ignore[call-overload]
    T_cam_base = o3d.core.Tensor(extrinsic)  # type: ignore[call-overload]
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(K, T_cam_base, intrinsics.width, intrinsics.height)
    result = scene.scene.cast_rays(rays)
    t_hit = result["t_hit"].numpy()
    ids = result["geometry_ids"].numpy()
    hit = ids != o3d.t.geometry.RaycastingScene.INVALID_ID
    # The ray directions are (x, y, 1) in the camera frame, so t_hit is the z-depth.
    depth = np.where(hit, t_hit, np.float32(0.0)).astype(np.float32, copy=False)
    index = np.where(hit, ids, scene.miss_index).astype(np.intp)
    return _Hits(depth_m=depth, hit=hit, index=index, normals=result["primitive_normals"].numpy(), rays=rays.numpy())


def _inverse_ray_length(intrinsics: CameraIntrinsics) -> np.ndarray:
    """(H, W) float32: 1 / |((u - cx) / fx, (v - cy) / fy, 1)|, the inverse length of each
    pixel's ray direction (pose-independent, so computed once per camera)."""
    u = (np.arange(intrinsics.width) - intrinsics.cx) / intrinsics.fx
    v = (np.arange(intrinsics.height) - intrinsics.cy) / intrinsics.fy
    return (1.0 / np.sqrt(u[None, :] ** 2 + v[:, None] ** 2 + 1.0)).astype(np.float32)


# --------------------------------------------------------------------------- sensor model


def far_side_edge_band(depth_m: np.ndarray, band_px: int, min_jump_m: float) -> np.ndarray:
    """(H, W) bool: pixels on the far side of a depth discontinuity.

    A pixel with depth (``depth_m`` (H, W) m, 0 = nothing) belongs to the band when some
    pixel within ``band_px`` (Chebyshev distance) is nearer by more than ``min_jump_m``:
    the background next to a foreground edge, where a stereo camera's second view is
    occluded. Pixels seeing nothing count as infinitely far, so the foreground next to
    the void is not in the band."""
    if band_px <= 0:
        return np.zeros(depth_m.shape, dtype=bool)
    hit = depth_m > 0.0
    far = np.where(hit, depth_m, np.float32(_FAR_AWAY_M)).astype(np.float32)
    kernel = np.ones((2 * band_px + 1, 2 * band_px + 1), dtype=np.uint8)
    nearest = cv2.erode(far, kernel, borderType=cv2.BORDER_REPLICATE)
    return hit & (far - nearest > min_jump_m)


def _blob_mask(rng: np.random.Generator, shape: tuple[int, int], fraction: float, sigma_px: float) -> np.ndarray:
    """(H, W) bool blobs of size about ``sigma_px`` covering ``fraction`` of the image:
    a smoothed noise field, normalised, cut at the normal quantile of ``fraction``."""
    if fraction <= 0.0:
        return np.zeros(shape, dtype=bool)
    if fraction >= 1.0:
        return np.ones(shape, dtype=bool)
    field_: np.ndarray = cv2.GaussianBlur(rng.random(shape, dtype=np.float32) - np.float32(0.5), (0, 0), sigma_px)
    field_ /= max(float(field_.std()), np.finfo(np.float32).tiny)  # smoothed sums are ~normal
    return field_ < ndtri(fraction)


def _render_color(
    scene: _Scene,
    hits: _Hits,
    inverse_ray_length: np.ndarray,
    ambient: float,
    rng: np.random.Generator | None,
    noise_std_levels: float,
) -> np.ndarray:
    """(H, W, 3) uint8 RGB: albedo times Lambert with the light at the camera (the
    background colour, unshaded, where nothing was hit), plus Gaussian noise of
    ``noise_std_levels`` 8-bit levels per channel if ``rng`` is given."""
    lambert = np.float32(ambient) + np.float32(1.0 - ambient) * hits.cos_incidence(inverse_ray_length)
    shading = np.where(hits.hit, lambert, np.float32(1.0))
    levels = np.take(scene.albedo_rgb * np.float32(255.0), hits.index, axis=0)  # take: 5x faster than []
    _apply_textures(scene, hits, levels)
    levels *= shading[..., None]
    if rng is not None and noise_std_levels > 0.0:
        levels += np.float32(noise_std_levels) * _standard_normal(rng, levels.shape)
    np.clip(levels, 0.0, 255.0, out=levels)
    levels += np.float32(0.5)  # truncation below then rounds to nearest
    return levels.astype(np.uint8)


def _apply_textures(scene: _Scene, hits: _Hits, levels: np.ndarray) -> None:
    """Overwrite ``levels`` (H, W, 3) float32 (albedo x 255) where a ray hit a textured
    geometry's print with the texture's albedo at the hit point."""
    for gid, texture, T_base_obj in scene.textures:
        rows, cols = np.nonzero(hits.index == gid)
        if rows.size == 0:
            continue
        ray = hits.rays[rows, cols]
        points_base = ray[:, :3] + hits.depth_m[rows, cols, None] * ray[:, 3:]
        # Object frame: R^T (p - t), as row vectors; a C-ordered R keeps numpy's matmul on
        # BLAS (several times faster than pinocchio's column-major matrix).
        R = np.ascontiguousarray(T_base_obj.rotation, dtype=np.float32)
        points_obj = (points_base - T_base_obj.translation.astype(np.float32)) @ R
        on, rgb = texture.albedo_at(points_obj)
        levels[rows[on], cols[on]] = rgb * np.float32(255.0)


def _noisy_depth(config: SimCameraConfig, depth_m: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(H, W) float32: ``depth_m`` plus stereo noise, quantised to ``depth_unit_m``."""
    sigma = np.asarray(config.depth_noise_std_m(depth_m), dtype=np.float32)
    noisy = depth_m + sigma * _standard_normal(rng, depth_m.shape)
    if config.depth_unit_m > 0.0:
        counts = np.clip(np.rint(noisy / np.float32(config.depth_unit_m)), 0, Z16_MAX_COUNT).astype(np.uint16)
        # Exactly what a z16 frame times its depth scale gives.
        noisy = counts.astype(np.float32) * np.float32(config.depth_unit_m)
    return noisy


def _dropout_mask(config: SimCameraConfig, scene: _Scene, hits: _Hits, rng: np.random.Generator) -> np.ndarray:
    """(H, W) bool: pixels the sensor model leaves without depth (edges, dark surfaces)."""
    drop = np.zeros(hits.depth_m.shape, dtype=bool)
    band = far_side_edge_band(hits.depth_m, config.edge_band_px, config.edge_min_jump_m)
    n_band = int(band.sum())
    if n_band:
        drop[band] = rng.random(n_band) < config.edge_dropout_probability
    dark_geometry = scene.albedo_rgb @ LUMA_WEIGHTS_RGB.astype(np.float32) < config.dark_albedo_threshold
    dark_geometry[scene.miss_index] = False
    dark = np.take(dark_geometry, hits.index)
    if dark.any():
        drop |= dark & _blob_mask(rng, dark.shape, config.dark_dropout_probability, config.dark_blob_sigma_px)
    return drop


def _depth_hole_mask(holes: tuple[DepthHole, ...], hits: _Hits) -> np.ndarray:
    """(H, W) bool: pixels whose surface point lies in one of the ``holes``."""
    mask = np.zeros(hits.depth_m.shape, dtype=bool)
    if not holes:
        return mask
    points = hits.points_base_m()
    for hole in holes:
        d2 = np.sum(np.square(points - np.asarray(hole.center_base_m, dtype=np.float32)), axis=-1)
        mask |= d2 <= np.float32(hole.radius_m) ** 2
    return mask & hits.hit


# --------------------------------------------------------------------------- the camera


class SimCamera:
    """A D415-like RGB-D camera on the simulated hand (implements the HAL ``Camera``).

    Parameters
    ----------
    world : World
        What the camera sees; read through ``render_meshes()`` whenever
        ``world.version`` changed since the last frame.
    pose_provider : callable () -> pin.SE3
        Current ``T_base_hand``: the pose of the ``panda_hand`` frame in the robot base
        frame (the simulated robot wires it).
    T_hand_cam : pin.SE3
        The camera's (OpenCV) frame in the ``panda_hand`` frame as calibrated: what
        :attr:`T_hand_cam` reports to cvfd (the hand-eye calibration).
    config : SimCameraConfig
        Streams, noise model and faults.
    rng : numpy Generator, optional
        Source of the noise; faults draw from a child stream of it (``rng.spawn``).
        Default: two streams spawned from ``SeedSequence(config.seed)``.
    clock : callable () -> float, optional
        Time (s) stamped on each frame; default ``time.monotonic``.
    mount_error : pin.SE3, optional
        How the camera really sits against its calibration: the frames are rendered from
        ``T_hand_cam_true = T_hand_cam * mount_error`` (the error expressed in the
        calibrated camera frame); identity (default) = exactly as calibrated. See
        :meth:`set_mount_error` (a mount knocked during a run).
    """

    def __init__(
        self,
        world: World,
        pose_provider: Callable[[], pin.SE3],
        T_hand_cam: pin.SE3,
        config: SimCameraConfig = SimCameraConfig(),
        rng: np.random.Generator | None = None,
        clock: Callable[[], float] | None = None,
        mount_error: pin.SE3 | None = None,
    ) -> None:
        self._world = world
        self._pose_provider = pose_provider
        self._T_hand_cam = pin.SE3(T_hand_cam)
        self._mount_error = pin.SE3.Identity() if mount_error is None else pin.SE3(mount_error)
        self._config = config
        self._intrinsics = config.intrinsics
        self._inverse_ray_length = _inverse_ray_length(self._intrinsics)
        self._faults = config.faults
        if rng is None:
            noise_seed, fault_seed = np.random.SeedSequence(config.seed).spawn(2)
            self._rng, self._fault_rng = np.random.default_rng(noise_seed), np.random.default_rng(fault_seed)
        else:
            self._rng, self._fault_rng = rng, rng.spawn(1)[0]
        self._clock = clock if clock is not None else time.monotonic
        self._scene: _Scene | None = None
        self._scene_builds = 0

    # --- the Camera protocol

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """Intrinsics of the colour stream; depth is aligned to it."""
        return self._intrinsics

    @property
    def T_hand_cam(self) -> pin.SE3:
        """The camera's pose in the ``panda_hand`` frame as calibrated (a copy): what a
        real camera's driver is configured with. Where the simulated camera really sits
        may differ (:attr:`T_hand_cam_true`); cvfd is never told."""
        return pin.SE3(self._T_hand_cam)

    def capture(self) -> RgbdFrame:
        """One aligned frame from the current pose: ``color`` (H, W, 3) uint8 RGB,
        ``depth_m`` (H, W) float32 m (0 = no depth), ``t_s`` from the clock.

        Raises :class:`~cvfd.errors.CameraError` when a dropped frame is injected."""
        t_s = float(self._clock())
        if self._faults.drop_probability > 0.0 and self._fault_rng.random() < self._faults.drop_probability:
            raise CameraError(
                f"camera: frame didn't arrive within {FRAME_TIMEOUT_MS} ms (timed out); "
                "retry the capture, and if it keeps happening check the camera's USB cable"
            )
        scene = self._current_scene()
        hits = _cast(scene, self._intrinsics, self.pose())
        cfg = self._config
        color = _render_color(
            scene, hits, self._inverse_ray_length, cfg.ambient, self._rng if cfg.noise else None, cfg.color_noise_std
        )
        if cfg.noise:
            depth = _noisy_depth(cfg, hits.depth_m, self._rng)
            missing = _dropout_mask(cfg, scene, hits, self._rng)
        else:
            depth = hits.depth_m.copy()
            missing = np.zeros(depth.shape, dtype=bool)
        missing |= (depth < cfg.min_depth_m) | (depth > cfg.max_depth_m)
        missing |= _depth_hole_mask(self._faults.depth_holes, hits)
        depth[missing] = 0.0
        return RgbdFrame(t_s=t_s, color=color, depth_m=depth, intrinsics=self._intrinsics)

    # --- simulation only (tests, the judge, fault injection)

    @property
    def config(self) -> SimCameraConfig:
        return self._config

    @property
    def faults(self) -> CameraFaults:
        """The faults injected now (``config.faults`` until :meth:`set_faults`)."""
        return self._faults

    def set_faults(self, faults: CameraFaults) -> None:
        """Switch the injected faults for the following captures (e.g. per run)."""
        self._faults = faults

    @property
    def scene_builds(self) -> int:
        """How often the ray-casting scene was (re)built: once per world version seen."""
        return self._scene_builds

    @property
    def T_hand_cam_true(self) -> pin.SE3:
        """Where the camera really sits on the hand: ``T_hand_cam * mount_error``
        (ground truth; the frames are rendered from it)."""
        return self._T_hand_cam * self._mount_error

    @property
    def mount_error(self) -> pin.SE3:
        """The true camera frame in the calibrated one (identity: as calibrated)."""
        return pin.SE3(self._mount_error)

    def set_mount_error(self, mount_error: pin.SE3) -> None:
        """The mount is knocked: from the next capture on, the camera renders from
        ``T_hand_cam * mount_error``; :attr:`T_hand_cam` (the calibration) is unchanged."""
        self._mount_error = pin.SE3(mount_error)

    def pose(self) -> pin.SE3:
        """Current ``T_base_cam`` = ``pose_provider() * T_hand_cam_true`` (ground truth:
        where the camera really is, mount error included)."""
        return pin.SE3(self._pose_provider()) * self.T_hand_cam_true

    def render_truth(self, T_base_cam: pin.SE3) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth seen from camera pose ``T_base_cam`` (base frame, OpenCV camera):
        exact z-depth (H, W) float32 m (0 where nothing is hit; no range limits, no
        noise, no faults) and the name of the object at each pixel, (H, W) object array
        of str, ``""`` where nothing is hit. For tests and the judge only."""
        scene = self._current_scene()
        hits = _cast(scene, self._intrinsics, T_base_cam)
        return hits.depth_m, np.take(scene.names, hits.index)

    def _current_scene(self) -> _Scene:
        if self._scene is None or self._scene.version != self._world.version:
            self._scene = _build_scene(self._world, self._config.background_rgb)
            self._scene_builds += 1
        return self._scene
