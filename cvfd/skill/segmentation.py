"""Screw segmentation of a demonstrated TCP path (Mahalingam & Chakraborty, ICRA 2023).

The demonstrated sequence of TCP poses becomes a sub-sequence of *key poses* such that
between two consecutive key poses the motion is one constant screw: every intermediate
sample lies within ``position_tolerance_m`` (Euclidean) and ``rotation_tolerance`` (quaternion
chordal distance) of the ScLERP path between them (with the default ``boundary="last_inside"``;
``"first_outside"`` reproduces the authors' plan, the segment before each key pose slightly outside).
Samples listed in ``forced`` (gripper events) are always key poses; pauses and tremble under ``pause_position_m``
and ``pause_rotation`` cannot create segments. The key poses do not depend on the world frame, but they do depend
on the TCP: cvfd segments the poses of ``panda_hand_tcp``. :class:`DataError` on bad input or configuration.

Design notes: docs/design/segmentation.md
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pinocchio as pin

from cvfd.errors import DataError
from cvfd.screw.batch import ScrewPath, poses_to_arrays, quat_chordal
from cvfd.screw.params import ScrewParameters, screw_of_motion

Boundary = Literal["last_inside", "first_outside"]
Nearest = Literal["pose", "position"]


@dataclass(frozen=True)
class SegmentationConfig:
    """Options of the screw segmentation.

    Attributes
    ----------
    position_tolerance_m : float
        Largest distance (m) of a sample from its segment's screw path. It bounds how
        far a transferred screw may cut a corner of the demonstration, e.g. the pull out
        of a collar into the way to the tray: 10 mm by default (a slot's collar holds a
        stem to a few millimetres).
    rotation_tolerance : float
        Largest quaternion chordal distance of a sample from the screw path
        (0.15 is about 17 degrees).
    pause_position_m, pause_rotation : float
        A sample that moved less than both from the last kept sample is dropped
        (m, chordal). 0 keeps every sample.
    boundary : {"last_inside", "first_outside"}
        Where a key pose is placed once a screw stops fitting (see module doc).
    refine_corners : bool
        Move interior key poses onto the corners of the motion (see module doc).
    nearest : {"pose", "position"}
        How a sample's nearest point on a screw is found (see module doc).
    """

    position_tolerance_m: float = 0.010
    rotation_tolerance: float = 0.15
    pause_position_m: float = 0.002
    pause_rotation: float = 0.01
    boundary: Boundary = "last_inside"
    refine_corners: bool = True
    nearest: Nearest = "pose"

    def __post_init__(self) -> None:
        for name in ("position_tolerance_m", "rotation_tolerance"):
            if not getattr(self, name) > 0.0:
                raise DataError(f"segmentation: {name} must be > 0, got {getattr(self, name)}")
        for name in ("pause_position_m", "pause_rotation"):
            if not getattr(self, name) >= 0.0:
                raise DataError(f"segmentation: {name} must be >= 0, got {getattr(self, name)}")
        if self.boundary not in ("last_inside", "first_outside"):
            raise DataError(f"segmentation: unknown boundary rule {self.boundary!r}")
        if self.nearest not in ("pose", "position"):
            raise DataError(f"segmentation: unknown nearest-point rule {self.nearest!r}")


@dataclass(frozen=True)
class Segmentation:
    """Key poses of a demonstration.

    Attributes
    ----------
    indices : tuple of int
        Sample index (into the demonstration) of every key pose; the first is 0, the
        last is the final sample; strictly increasing.
    poses : tuple of SE3
        ``T_base_tcp`` at each key pose.
    """

    indices: tuple[int, ...]
    poses: tuple[pin.SE3, ...]

    @property
    def n_segments(self) -> int:
        return len(self.indices) - 1

    def screws(self) -> list[ScrewParameters]:
        """The constant screw of each segment, in the robot base frame."""
        return [screw_of_motion(a, b) for a, b in zip(self.poses[:-1], self.poses[1:])]


def keep_moving_samples(
    positions: np.ndarray,
    quaternions: np.ndarray,
    min_position_m: float,
    min_rotation: float,
    forced: Iterable[int] = (),
) -> np.ndarray:
    """Indices of the samples that moved more than ``min_position_m`` (m) or
    ``min_rotation`` (chordal) from the last kept sample; the first, the last and the
    ``forced`` samples are always kept. Shapes: positions (N, 3), quaternions (N, 4)."""
    n = len(positions)
    forced_set = set(int(f) for f in forced) | {0, n - 1}
    kept = [0]
    p_last, q_last = positions[0], quaternions[0]
    for k in range(1, n):
        moved = (
            np.linalg.norm(positions[k] - p_last) > min_position_m
            or quat_chordal(quaternions[k], q_last) > min_rotation
        )
        if moved or k in forced_set:
            kept.append(k)
            p_last, q_last = positions[k], quaternions[k]
    return np.asarray(kept, dtype=int)


class _Fitter:
    """Checks whether one screw fits a run of samples (on the kept samples)."""

    def __init__(self, poses: Sequence[pin.SE3], P: np.ndarray, Q: np.ndarray, cfg: SegmentationConfig):
        self.poses, self.P, self.Q, self.cfg = poses, P, Q, cfg

    def deviation(self, i: int, j: int) -> tuple[float, int]:
        """Largest normalised deviation (1 = at tolerance) of samples ``i+1 .. j-1`` from
        the screw ``i -> j``, and the sample where it occurs."""
        if j - i < 2:
            return 0.0, i
        path = ScrewPath(self.poses[i], self.poses[j])
        cfg = self.cfg
        rotation_scale = cfg.rotation_tolerance if cfg.nearest == "pose" else float("inf")
        _, dp, dr = path.nearest(self.P[i + 1 : j], self.Q[i + 1 : j], cfg.position_tolerance_m, rotation_scale)
        ratio = np.maximum(dp / cfg.position_tolerance_m, dr / cfg.rotation_tolerance)
        k = int(np.argmax(ratio))
        return float(ratio[k]), i + 1 + k

    def fits(self, i: int, j: int) -> bool:
        return self.deviation(i, j)[0] <= 1.0


def _first_misfit(fit: _Fitter, i: int, cap: int) -> int | None:
    """Smallest ``j`` in ``(i, cap]`` whose screw ``i -> j`` does not fit, or None."""
    good, step = i + 1, 1
    while True:
        j = min(i + 1 + step, cap)
        if j <= good:
            return None
        if not fit.fits(i, j):
            bad = j
            break
        good = j
        if j == cap:
            return None
        step *= 2
    while bad - good > 1:
        mid = (good + bad) // 2
        if fit.fits(i, mid):
            good = mid
        else:
            bad = mid
    return bad


def _refine_corners(fit: _Fitter, keys: list[int], fixed: set[int]) -> None:
    """Move each interior key pose (in place) onto the corner between its neighbours,
    pass after pass until none moves: a key pose's corner depends on where its
    neighbours are, and the one after it moves in the same pass (a greedy key pose past
    the end of a pull stays there, the pull's screw tilted, if its corner is judged
    against the next neighbour's greedy place). At most one pass per key pose."""
    for _ in range(max(len(keys) - 2, 1)):
        moved = False
        for n in range(1, len(keys) - 1):
            if keys[n] in fixed:
                continue
            i, j = keys[n - 1], keys[n + 1]
            _, corner = fit.deviation(i, j)
            if corner != keys[n] and i < corner < j and fit.fits(i, corner) and fit.fits(corner, j):
                keys[n] = corner
                moved = True
        if not moved:
            return


def segment_poses(
    poses: Sequence[pin.SE3],
    config: SegmentationConfig = SegmentationConfig(),
    forced: Iterable[int] = (),
) -> Segmentation:
    """Screw segmentation of a sequence of TCP poses ``T_base_tcp``.

    Parameters
    ----------
    poses : sequence of SE3, length N >= 2
    config : SegmentationConfig
    forced : iterable of int
        Sample indices that must be key poses (gripper events).

    Returns
    -------
    Segmentation
        Key pose indices refer to ``poses``.
    """
    n = len(poses)
    if n < 2:
        raise DataError(f"segmentation needs at least 2 poses, got {n}")
    P_all, Q_all = poses_to_arrays(poses)
    if not (np.all(np.isfinite(P_all)) and np.all(np.isfinite(Q_all))):
        raise DataError("segmentation: poses contain NaN or infinity")
    forced_idx = sorted({int(f) for f in forced})
    if forced_idx and (forced_idx[0] < 0 or forced_idx[-1] >= n):
        raise DataError(f"segmentation: forced key pose index out of range 0..{n - 1}")

    kept = keep_moving_samples(P_all, Q_all, config.pause_position_m, config.pause_rotation, forced_idx)
    kept_poses = [poses[k] for k in kept]
    fit = _Fitter(kept_poses, P_all[kept], Q_all[kept], config)
    forced_kept = sorted(int(np.searchsorted(kept, f)) for f in forced_idx)

    keys = [0]
    last = len(kept) - 1
    while keys[-1] < last:
        i = keys[-1]
        cap = next((f for f in forced_kept if f > i), last)
        bad = _first_misfit(fit, i, cap)
        if bad is None:
            keys.append(cap)
            continue
        keys.append(bad if config.boundary == "first_outside" else bad - 1)
    if config.refine_corners:
        _refine_corners(fit, keys, set(forced_kept))
    indices = tuple(int(kept[k]) for k in keys)
    return Segmentation(indices=indices, poses=tuple(poses[k] for k in indices))
