"""Synthetic demonstrations made of known constant screws, for tests and benchmarks."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin


@dataclass(frozen=True)
class ScrewPiece:
    """A constant screw applied in the world frame: ``g(u) = exp(u xi) g_start``, u in [0, 1];
    ``xi = [v, w]`` spatial twist (m, rad)."""

    xi: np.ndarray
    duration_s: float
    pause_s: float = 0.0


def screw_demo(
    g0: pin.SE3,
    pieces: list[ScrewPiece],
    rate_hz: float = 100.0,
    noise_m: float = 0.0,
    noise_rad: float = 0.0,
    seed: int = 0,
) -> tuple[np.ndarray, list[pin.SE3], list[int]]:
    """Timestamps (N,), poses, and the sample index where each piece ends.

    Each piece follows a minimum-jerk time law, then the hand rests ``pause_s``.
    Gaussian noise of ``noise_m`` (per axis) and ``noise_rad`` (rotation vector) is added."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate_hz
    poses, ends = [g0], []
    g = g0
    for p in pieces:
        n = max(2, int(round(p.duration_s / dt)))
        u = np.linspace(0.0, 1.0, n + 1)[1:]
        u = 10 * u**3 - 15 * u**4 + 6 * u**5
        for uk in u:
            poses.append(pin.exp6(uk * pin.Motion(p.xi)) * g)
        g = poses[-1]
        ends.append(len(poses) - 1)
        poses.extend([g] * int(round(p.pause_s / dt)))
    noisy = []
    for T in poses:
        dR = pin.exp3(rng.normal(0.0, noise_rad, 3)) if noise_rad > 0 else np.eye(3)
        noisy.append(pin.SE3(dR @ T.rotation, T.translation + rng.normal(0.0, noise_m, 3)))
    t = np.arange(len(noisy)) * dt
    return t, noisy, ends


def spatial_twist(axis, point, pitch_m_per_rad: float, angle_rad: float) -> np.ndarray:
    """Spatial twist [v, w] of a rotation by ``angle_rad`` about the line (axis, point)
    with the given pitch; for a pure translation use :func:`translation_twist`."""
    u = np.asarray(axis, float) / np.linalg.norm(axis)
    w = u * angle_rad
    v = -np.cross(w, np.asarray(point, float)) + pitch_m_per_rad * w
    return np.concatenate([v, w])


def translation_twist(direction, distance_m: float) -> np.ndarray:
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    return np.concatenate([d * distance_m, np.zeros(3)])


def standard_pieces(pause_s: float = 1.0) -> list[ScrewPiece]:
    """Five distinct screws: translations, a rotation about a vertical line, a helix."""
    return [
        ScrewPiece(translation_twist([1, 0, 0], 0.20), 2.0, pause_s),
        ScrewPiece(spatial_twist([0, 0, 1], [0.5, 0.2, 0.3], 0.0, np.radians(60)), 3.0, pause_s),
        ScrewPiece(translation_twist([0, 0, -1], 0.15), 1.5, pause_s),
        ScrewPiece(spatial_twist([1, 0, 0], [0.4, 0.0, 0.4], 0.05, np.radians(45)), 2.5, pause_s),
        ScrewPiece(translation_twist([0, 1, 1], 0.18), 2.0, pause_s),
    ]
