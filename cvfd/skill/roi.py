"""Regions of interest (ROI) around the task objects (Mahalingam & Chakraborty 2023).

A sphere around each task object; the key poses inside it carry the motion constraints
that matter for that object (approach and grasp of the pod, pre-insertion and insertion
into the slot). They are stored in the object's frame, ``T_obj_tcp = T_base_obj^-1
T_base_tcp``; for a new task instance they become ``T'_w_obj T_obj_tcp``.

Which key poses form an object's *phase*: the run of consecutive key poses inside the
object's sphere around its closest approach (where the hand engages the object: the
grasp of the pod, the insertion into the slot). A free-space stroke that merely passes
through a sphere earlier or later is not part of the phase; each object has one
phase. Where two objects' runs overlap, each key pose of the overlap goes to the
nearer object and the runs stay contiguous. Phases are ordered by time, and every
phase stays tied to its own object's pose (the reference C++ multiplies the i-th phase
with the i-th object instead, which is only right when objects are listed in visit
order). On the authors' scoop-and-pour demonstration this gives their phases.

Key poses outside every sphere are free space: the planner goes there directly.
The demonstration's first key pose is where the arm happened to be when the farmer
started; it belongs to no phase (a plan starts wherever the arm is), so that a start
near the panel cannot claim the slot's phase before the pod was even picked.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from cvfd.errors import DataError


@dataclass(frozen=True)
class RoiConfig:
    """Attributes
    ----------
    radius_m : float
        Radius of every object's sphere (m); 0.30 as in the authors' code.
    closest_approach_scale : float or None
        If set, each object's radius is this factor times the closest approach of a
        key pose to it (the authors' C++ variant), instead of ``radius_m``.
    """

    radius_m: float = 0.30
    closest_approach_scale: float | None = None

    def __post_init__(self) -> None:
        if not self.radius_m > 0.0:
            raise DataError(f"ROI radius must be > 0 m, got {self.radius_m}")
        if self.closest_approach_scale is not None and not self.closest_approach_scale >= 1.0:
            raise DataError(f"ROI closest-approach scale must be >= 1, got {self.closest_approach_scale}")


@dataclass(frozen=True)
class Phase:
    """Key poses ``members`` (positions in the key-pose list) inside ``object_name``'s ROI."""

    object_name: str
    radius_m: float
    members: tuple[int, ...]


def roi_radii(key_poses: list[pin.SE3], objects: dict[str, pin.SE3], config: RoiConfig) -> dict[str, float]:
    """Radius of each object's sphere (m)."""
    if config.closest_approach_scale is None:
        return {name: config.radius_m for name in objects}
    P = np.array([T.translation for T in key_poses])
    return {
        name: config.closest_approach_scale * float(np.min(np.linalg.norm(P - T.translation, axis=1)))
        for name, T in objects.items()
    }


def assign_phases(
    key_poses: list[pin.SE3], objects: dict[str, pin.SE3], radii: dict[str, float], first: int = 1
) -> list[Phase]:
    """Phases in time order (see module doc); key poses in no phase are free space.
    Key poses before ``first`` belong to no phase."""
    P = np.array([T.translation for T in key_poses])
    dist = {n: np.linalg.norm(P - T.translation, axis=1) for n, T in objects.items()}
    runs: list[list] = []  # [name, start, anchor, end] with start <= anchor <= end
    for name, d in dist.items():
        if len(d) <= first:
            continue
        anchor = first + int(np.argmin(d[first:]))
        if d[anchor] > radii[name]:
            continue
        start, end = anchor, anchor
        while start - 1 >= first and dist[name][start - 1] <= radii[name]:
            start -= 1
        while end + 1 < len(d) and d[end + 1] <= radii[name]:
            end += 1
        runs.append([name, start, anchor, end])
    runs.sort(key=lambda r: r[2])
    for a, b in zip(runs[:-1], runs[1:]):
        if a[3] >= b[1]:  # overlap: split where the later object becomes the nearer one
            split = next((k for k in range(max(b[1], a[2] + 1), b[2] + 1) if dist[b[0]][k] < dist[a[0]][k]), b[2])
            a[3], b[1] = split - 1, split
    return [Phase(name, radii[name], tuple(range(start, end + 1))) for name, start, _, end in runs]
