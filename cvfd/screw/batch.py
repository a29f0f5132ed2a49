"""Vectorised variants for the hot loops: arrays of positions and quaternions.

Shapes: positions ``(N, 3)`` in metres; quaternions ``(N, 4)`` in the order
``[qx, qy, qz, qw]`` (scalar last, as on the wire). Nothing here validates its input:
the boundary functions of :mod:`cvfd.screw.se3` do that once.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from cvfd.screw.params import ROTATION_EPS


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of quaternions ``(..., 4)``, scalar last."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b), -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_chordal(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``min(|a - b|, |a + b|)`` row by row, shape ``(...)``."""
    return np.minimum(np.linalg.norm(a - b, axis=-1), np.linalg.norm(a + b, axis=-1))


def poses_to_arrays(poses) -> tuple[np.ndarray, np.ndarray]:
    """Positions ``(N, 3)`` and sign-continuous quaternions ``(N, 4)`` of SE3 poses."""
    xyzq = np.array([pin.SE3ToXYZQUAT(T) for T in poses], dtype=float).reshape(-1, 7)
    q = xyzq[:, 3:]
    # Keep each quaternion in the hemisphere of its predecessor.
    flips = np.cumsum(np.r_[False, np.einsum("ij,ij->i", q[1:], q[:-1]) < 0.0]) % 2 == 1
    q[flips] = -q[flips]
    return xyzq[:, :3].copy(), q.copy()


def quat_left_matrix(q: np.ndarray) -> np.ndarray:
    """4x4 matrix ``L`` with ``q * r = L @ r`` for quaternions scalar last."""
    x, y, z, w = q
    return np.array([[w, -z, y, x], [z, w, -x, y], [-y, x, w, z], [-x, -y, -z, w]])


class ScrewPath:
    """The ScLERP path ``g(t) = g_i exp(t log(g_i^-1 g_f))``, evaluated for many ``t``.

    Evaluating the closed form of the exponential of a constant twist avoids one
    ``exp6`` call per sample (about 40x faster from Python for hundreds of samples).
    """

    def __init__(self, T_base_start: pin.SE3, T_base_end: pin.SE3):
        self.p0 = T_base_start.translation.copy()
        R0 = T_base_start.rotation
        self.L0 = quat_left_matrix(pin.Quaternion(R0).coeffs())
        xi = pin.log6(T_base_start.inverse() * T_base_end).vector
        v, w = xi[:3], xi[3:]
        self.theta = float(np.linalg.norm(w))
        if self.theta < ROTATION_EPS:
            self.rotates = False
            self.v_w = R0 @ v  # translation of the whole segment, world frame
            self.q_const = pin.Quaternion(R0).coeffs().copy()
        else:
            self.rotates = True
            u = w / self.theta
            v_unit = v / self.theta  # twist per radian
            c = np.cross(u, v_unit)
            # World-frame images of the closed form p(s) = c (1 - cos s) - (u x c) sin s + h s u
            self.c_w = R0 @ c
            self.uxc_w = R0 @ np.cross(u, c)
            self.hu_w = R0 @ (float(u @ v_unit) * u)
            # Columns of the rotation part of the quaternion: [u sin(s/2), cos(s/2)]
            self.Lu = self.L0[:, :3] @ u
            self.Lw = self.L0[:, 3]

    def positions(self, t: np.ndarray) -> np.ndarray:
        """Origins of ``g(t)``, shape ``(K, 3)`` for ``t`` of shape ``(K,)``."""
        t = np.asarray(t, dtype=float)
        if not self.rotates:
            return self.p0 + t[:, None] * self.v_w
        s = (t * self.theta)[:, None]
        return self.p0 + (1.0 - np.cos(s)) * self.c_w - np.sin(s) * self.uxc_w + s * self.hu_w

    def quaternions(self, t: np.ndarray) -> np.ndarray:
        """Orientations of ``g(t)`` as quaternions ``(K, 4)``, scalar last."""
        t = np.asarray(t, dtype=float)
        if not self.rotates:
            return np.broadcast_to(self.q_const, (len(t), 4)).copy()
        half = (0.5 * t * self.theta)[:, None]
        return np.sin(half) * self.Lu + np.cos(half) * self.Lw

    def distances(self, t: np.ndarray, positions: np.ndarray, quaternions: np.ndarray):
        """Position distance (m) and chordal distance of each sample to ``g(t)``."""
        d = self.positions(t) - positions
        dp = np.sqrt(np.einsum("ij,ij->i", d, d))
        dot = np.abs(np.einsum("ij,ij->i", self.quaternions(t), quaternions))
        # For unit quaternions min(|a - b|, |a + b|) = sqrt(2 - 2 |a . b|).
        dr = np.sqrt(np.maximum(0.0, 2.0 - 2.0 * dot))
        return dp, dr

    def nearest(
        self,
        positions: np.ndarray,
        quaternions: np.ndarray,
        position_scale: float,
        rotation_scale: float,
        grid: int = 17,
        rounds: int = 6,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For each sample pose, the point of the path closest to it.

        Closeness is ``(d_pos / position_scale)^2 + (d_rot / rotation_scale)^2`` with the
        chordal rotation distance; ``rotation_scale = inf`` gives the authors'
        position-only criterion. A grid of ``grid`` values of ``t`` over [0, 1] finds the
        basin; each of ``rounds`` refinements lays 9 points over the two grid cells
        around the best point so far, shrinking the cell 4 times (6 rounds: ``t`` to
        about 3e-5). Nested grids cost one vectorised evaluation per round, which beats
        golden-section search from Python.

        Returns ``t`` (K,), position distances (K,) in m, chordal distances (K,).
        """
        K = len(positions)
        wp = 1.0 / position_scale**2
        wr = 0.0 if np.isinf(rotation_scale) else 1.0 / rotation_scale**2

        def best_of(t_candidates: np.ndarray):
            """t_candidates (K, M) -> best t (K,), its dp, dr."""
            M = t_candidates.shape[1]
            dp, dr = self.distances(
                t_candidates.reshape(-1), np.repeat(positions, M, axis=0), np.repeat(quaternions, M, axis=0)
            )
            c = (wp * dp * dp + wr * dr * dr).reshape(K, M)
            k = np.argmin(c, axis=1)
            flat = np.arange(K) * M + k
            return t_candidates[np.arange(K), k], dp[flat], dr[flat]

        cell = 1.0 / (grid - 1)
        t, dp, dr = best_of(np.broadcast_to(np.linspace(0.0, 1.0, grid), (K, grid)))
        offsets = np.linspace(-1.0, 1.0, 9)
        for _ in range(rounds):
            cand = np.clip(t[:, None] + cell * offsets[None, :], 0.0, 1.0)
            t, dp, dr = best_of(cand)
            cell /= 4.0
        return t, dp, dr
