"""What is in a slot, seen by the wrist camera after a task: a seated pod, a pod on the
rim, or an empty bore.

The camera looks along the slot's axis from the slot's view pose. The depth image's
points inside a probe cylinder about the axis (radius ``probe_radius_m``), expressed in
the slot frame the task used (origin at the mouth's centre, z along the axis into the
tube), fall into four bands along the axis:

- **hidden**: further out of the mouth than a pod is tall (and ``seat_tolerance_m``):
  nothing that stands in the slot or on its rim reaches there; what is there (a
  neighbour's leaf across the view) hides the slot;
- **front**: from there to ``seat_tolerance_m`` nearer than a seated pod's top: a pod
  sticking out of the mouth or resting on the rim, or anything else in the way;
- **seat**: within ``seat_tolerance_m`` of a seated pod's top (``seated_depth_m``
  inside the mouth);
- **deep**: further in than that: the empty bore (the tube's far wall, or no return).

A seated pod fills the probe at its seat; an empty bore shows only deep points; a pod
on the rim shows front points; a probe mostly hidden is no verdict. Beside the axis,
what stands in front of the mouth is a pod on the rim only where it reaches within half
a pod's width of the collar's inside edge (``collar_radius_m - pod_width_m / 2`` of the
axis): a pod resting on the collar has its centre over it, whereas a neighbour's leaf
hanging past the mouth grazes the collar's outline from outside. Too few valid points
(a depth hole, the view blocked at the camera) is :attr:`SlotContents.UNOBSERVABLE`,
never a guess. A hand-eye error
moves the slot estimate and the probe alike when the camera looks from the same view
pose as for the estimate, so the probe stays on the bore; what the probe sees of a
pod beside the axis is real (the pod's offset from the bore is measured in the same
image).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from cvfd.errors import ConfigError
from cvfd.hal.types import RgbdFrame
from cvfd.perception.slot_fit import pixel_rays


class SlotContents(str, enum.Enum):
    SEATED = "seated"
    ON_RIM = "on_rim"
    EMPTY = "empty"
    UNOBSERVABLE = "unobservable"


@dataclass(frozen=True)
class ContentsConfig:
    """How the probe decides (lengths in m, shares of the probe's valid points).

    ``probe_radius_m``: the probe cylinder about the slot axis (inside a seated pod's
    top: 15 mm wide). ``seat_tolerance_m``: the seat band's half-width along the axis
    (the slot estimate's and the depth's errors, the pod's seat). ``front_limit_m``:
    how far in front of the mouth a point still counts (nearer is the hand or the
    view's foreground). ``min_points``: fewer valid points is unobservable.
    ``seated_share``, ``front_share``, ``empty_share``: the shares that make a verdict."""

    probe_radius_m: float = 0.005
    seat_tolerance_m: float = 0.006
    front_limit_m: float = 0.08
    min_points: int = 40
    seated_share: float = 0.6
    front_share: float = 0.2
    empty_share: float = 0.6

    def __post_init__(self) -> None:
        for name in ("probe_radius_m", "seat_tolerance_m", "front_limit_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and 0.0 < v <= 0.2):
                raise ConfigError(f"observe.{name}: expected (0, 0.2] m, got {v!r}")
        for name in ("seated_share", "front_share", "empty_share"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and 0.0 < v <= 1.0):
                raise ConfigError(f"observe.{name}: expected a share in (0, 1], got {v!r}")
        if isinstance(self.min_points, bool) or not isinstance(self.min_points, int) or self.min_points < 1:
            raise ConfigError(f"observe.min_points: expected a whole number >= 1, got {self.min_points!r}")


@dataclass(frozen=True)
class SlotLook:
    """One look into a slot.

    ``contents``: the verdict; ``n_points``: valid depth points in the probe; ``shares``:
    their share in each band (``front``, ``seat``, ``deep``); ``depth_m``: the median
    depth along the axis of each band's points (m, slot frame, None where a band is
    empty; ``standing``: the nearest point of a pod on the rim, its top); ``pod_offset_m``:
    for a pod on the rim, the lateral centre (x, y in the slot frame, m) of what stands
    in front of the mouth, else None."""

    contents: SlotContents
    n_points: int
    shares: dict[str, float]
    depth_m: dict[str, float | None]
    pod_offset_m: tuple[float, float] | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)

    def evidence(self) -> dict:
        """The look as JSON-ready numbers (for the store and the ``task_result`` event)."""
        return {
            "contents": self.contents.value,
            "n_points": self.n_points,
            "shares": {k: round(v, 3) for k, v in self.shares.items()},
            "depth_m": {k: None if v is None else round(v, 4) for k, v in self.depth_m.items()},
            "pod_offset_m": None if self.pod_offset_m is None else [round(v, 4) for v in self.pod_offset_m],
            "notes": list(self.notes),
        }


def _points_in_slot_frame(
    frame: RgbdFrame, T_base_cam: pin.SE3, T_base_slot: pin.SE3, reach_m: float, front_m: float, depth_far_m: float
) -> np.ndarray:
    """(N, 3) valid depth points (slot frame) in the image region where the slot's
    neighbourhood (``reach_m`` about the axis, from ``front_m`` in front of the mouth
    to ``depth_far_m`` inside) projects; only that region is de-projected."""
    intr = frame.intrinsics
    T_cam_slot = T_base_cam.actInv(T_base_slot)
    angles = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    ring = np.array(
        [[reach_m * np.cos(a), reach_m * np.sin(a), z] for a in angles for z in (-front_m, 0.0, depth_far_m)]
    )
    p_cam = ring @ T_cam_slot.rotation.T + T_cam_slot.translation
    p_cam = p_cam[p_cam[:, 2] > 1e-3]
    if len(p_cam) == 0:
        return np.zeros((0, 3))
    uv = intr.project(p_cam)
    u0, v0 = np.clip(np.floor(uv.min(axis=0)).astype(int) - 2, 0, [intr.width - 1, intr.height - 1])
    u1, v1 = np.clip(np.ceil(uv.max(axis=0)).astype(int) + 2, 0, [intr.width - 1, intr.height - 1])
    depth = np.asarray(frame.depth_m, dtype=float)[v0 : v1 + 1, u0 : u1 + 1]
    vv, uu = np.nonzero(depth > 0.0)
    if len(vv) == 0:
        return np.zeros((0, 3))
    rays = pixel_rays(intr, np.column_stack([uu + u0, vv + v0]))
    p = rays * depth[vv, uu][:, None]
    T_slot_cam = T_cam_slot.inverse()
    return p @ T_slot_cam.rotation.T + T_slot_cam.translation


#: Rounds of the mean shift that centres a pod on the rim among what stands in front.
POD_CLUSTER_ROUNDS = 5


def _pod_cluster(xy: np.ndarray, standing: np.ndarray, inside: np.ndarray, pod_width_m: float) -> np.ndarray:
    """The standing points (mask over ``xy``, (N, 2) m, slot frame) within half a pod's
    width of the pod's centre, found by a mean shift from the points ``inside`` the
    reach: a leaf grazing the collar's edge elsewhere stays out of the pod's offset."""
    centre = xy[inside].mean(axis=0)
    cluster = inside
    for _ in range(POD_CLUSTER_ROUNDS):
        cluster = standing & (np.linalg.norm(xy - centre, axis=1) <= pod_width_m / 2)
        if not cluster.any():
            return inside
        centre = xy[cluster].mean(axis=0)
    return cluster


def look_into_slot(
    frame: RgbdFrame,
    T_base_cam: pin.SE3,
    T_base_slot: pin.SE3,
    seated_depth_m: float,
    collar_radius_m: float,
    pod_size_m: tuple[float, float],
    config: ContentsConfig = ContentsConfig(),
) -> SlotLook:
    """What ``frame`` shows in the slot at ``T_base_slot`` (the estimate the task used).

    ``T_base_cam``: the camera's pose at the capture (forward kinematics and the
    hand-eye calibration), OpenCV frame; ``seated_depth_m``: how deep a seated pod's top
    lies inside the mouth along the axis (m); ``collar_radius_m``: the collar's outer
    radius (m): a pod resting on the rim stands on the collar's face, within it (the
    neighbouring collars and the tube lie further out); ``pod_size_m``: a pod's (width,
    height) (m): how far from the collar's edge a pod on the rim reaches towards the
    axis at least, and how far out of the mouth at most. See the module docstring."""
    c = config
    pod_width_m, pod_height_m = pod_size_m
    top_m = pod_height_m + c.seat_tolerance_m  # nothing of a pod in or on the slot is further out
    seat_lo, seat_hi = seated_depth_m - c.seat_tolerance_m, seated_depth_m + c.seat_tolerance_m
    p = _points_in_slot_frame(
        frame, T_base_cam, T_base_slot, max(collar_radius_m, c.probe_radius_m), c.front_limit_m, 0.5
    )
    radial, z = np.hypot(p[:, 0], p[:, 1]), p[:, 2]
    zp = z[(radial <= c.probe_radius_m) & (z >= -c.front_limit_m)]
    n = int(len(zp))
    bands = {
        "hidden": zp < -top_m,
        "front": (zp >= -top_m) & (zp < seat_lo),
        "seat": (zp >= seat_lo) & (zp <= seat_hi),
        "deep": zp > seat_hi,
    }
    shares = {k: (float(m.sum()) / n if n else 0.0) for k, m in bands.items()}
    depth = {k: (float(np.median(zp[m])) if m.any() else None) for k, m in bands.items()}
    # In front of the mouth's plane, beside the axis too: a pod resting on the rim. The
    # collar's face (z = 0) is kept out by the tolerance.
    standing = (radial <= collar_radius_m) & (z >= -min(top_m, c.front_limit_m)) & (z < -c.seat_tolerance_m)
    reach_m = max(collar_radius_m - pod_width_m / 2, c.probe_radius_m)
    n_standing = int((standing & (radial <= reach_m)).sum())
    if n_standing >= c.min_points:
        standing = _pod_cluster(p[:, :2], standing, standing & (radial <= reach_m), pod_width_m)
    notes = []
    offset = None
    if n < c.min_points and n_standing < c.min_points:
        contents = SlotContents.UNOBSERVABLE
        notes.append(f"{n} valid depth points in the probe, at least {c.min_points} needed")
    elif n >= c.min_points and shares["seat"] >= c.seated_share:
        contents = SlotContents.SEATED
    elif n_standing >= c.min_points or (n >= c.min_points and shares["front"] >= c.front_share):
        contents = SlotContents.ON_RIM
        near = standing if n_standing >= c.min_points else (radial <= c.probe_radius_m) & (z >= -top_m) & (z < seat_lo)
        offset = (float(np.mean(p[near, 0])), float(np.mean(p[near, 1])))
        depth["standing"] = float(np.min(z[near]))
    elif n >= c.min_points and shares["deep"] >= c.empty_share:
        contents = SlotContents.EMPTY
    else:
        contents = SlotContents.UNOBSERVABLE
        if shares["hidden"] >= max(shares.values()):
            hidden_m = depth["hidden"]
            assert hidden_m is not None, "n >= min_points >= 1 here, so the largest band has points"
            notes.append(
                f"the slot is hidden: {shares['hidden']:.0%} of the probe sees something "
                f"{-hidden_m * 1e3:.0f} mm in front of the mouth, further out than a pod stands "
                "(a leaf across the view?)"
            )
        else:
            notes.append("no band dominates the probe: " + ", ".join(f"{k} {v:.0%}" for k, v in shares.items()))
    return SlotLook(contents, n, shares, depth, offset, tuple(notes))
