"""``cvfd bench perception``: slot-pose accuracy and speed on the simulator.

For many panel arrivals (conveyor stopping error, manufacturing scatter) and random
slots of every tube spec, the camera looks from the prior's view pose; the image is
rendered with the D415 noise model (scaled by ``noise_scale``; 0 = exact images) and
the slot pose estimated. Errors are measured against the simulator's ground truth
(this benchmark, like the judge, may read it; cvfd's pipeline never does). Rendering is
excluded from the timing. "Silently wrong" counts estimates returned as good although
they are more than 5 mm or 5° off: the number that must be zero.

With ``conveyor_error`` the panels stop up to that far off (uniform in x, y and yaw);
with ``register`` each arrival is first registered from the wide views of
:mod:`cvfd.perception.panel_registration` and its slots' priors come from the
registered panel (a refused panel counts its slots as not estimated).
"""

from __future__ import annotations

import json
import time
from collections import Counter
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pinocchio as pin

from cvfd.errors import PerceptionError
from cvfd.bench.report import wilson_interval
from cvfd.perception.classical import ClassicalSegmenter
from cvfd.perception.panel_registration import PanelRegistrationConfig, panel_view_cameras, register_panel
from cvfd.perception.prior import ViewConfig, slot_prior, view_pose_camera
from cvfd.perception.slot_fit import estimate_slot_pose
from cvfd.perception.types import SlotObservation

SLOTS_PER_ARRIVAL = 5
WRONG_POSITION_M = 0.005
WRONG_AXIS_RAD = np.radians(5.0)


def _percentiles(values: list[float]) -> dict:
    if not values:
        return {}
    a = np.asarray(values)
    return {"p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)), "max": float(a.max())}


def _still(T_base_cam: pin.SE3) -> Callable[[], pin.SE3]:
    """The pose provider of a camera that stays at ``T_base_cam``."""
    return lambda: T_base_cam


def _still_camera(cell, T_base_cam: pin.SE3, cam_cfg, rng: np.random.Generator):
    """A simulated D415 (:class:`sim_backend.camera.SimCamera`) held still at ``T_base_cam``
    in ``cell``'s world, its noise drawn from a seed of ``rng``."""
    from sim_backend.camera import SimCamera

    seed = int(rng.integers(1 << 31))
    return SimCamera(cell.world, _still(T_base_cam), pin.SE3.Identity(), cam_cfg, rng=np.random.default_rng(seed))


def _register(cell, cam_cfg, rng: np.random.Generator, registration: PanelRegistrationConfig):
    """The cell's panel registered from rendered wide views: (registration or the
    refusal, seconds spent registering)."""

    views = []
    for T_base_cam in panel_view_cameras(cell.spec, cam_cfg.intrinsics, registration):
        views.append((_still_camera(cell, T_base_cam, cam_cfg, rng).capture(), T_base_cam))
    t0 = time.perf_counter()
    try:
        return register_panel(views, cell.spec, registration), time.perf_counter() - t0
    except PerceptionError as e:
        return e, time.perf_counter() - t0


def run_perception_bench(
    n_slots: int = 60,
    seed: int = 0,
    noise_scale: float = 1.0,
    view: ViewConfig = ViewConfig(),
    json_out: Path | None = None,
    progress: bool = True,
    segmenter=None,
    conveyor_error: tuple[float, float] | None = None,
    register: bool = False,
    registration: PanelRegistrationConfig = PanelRegistrationConfig(),
    specs: list | None = None,
    plants: float | None = None,
) -> dict:
    """``conveyor_error``: (m, deg) bounds of the panels' stopping error (None: the
    simulator's default); ``register``: register every panel first; ``specs``: the
    panel specs the arrivals take in turn (None: the default panel); ``plants``: every
    slot holds a plant of this growth (0..1), as a panel returning for its harvest:
    only the registration is measured then (the slots are not looked into)."""
    from sim_backend.camera import SimCameraConfig
    from sim_backend.panel_world import PanelArrival
    from sim_backend.workcell import Workcell

    rng = np.random.default_rng(seed)
    cam_cfg = SimCameraConfig().with_noise_scale(noise_scale)
    segmenter = segmenter if segmenter is not None else ClassicalSegmenter()
    name = type(segmenter).__name__.replace("Segmenter", "").lower()
    pos_err, axis_err, times, wrong = [], [], [], 0
    refusals: Counter[str] = Counter()
    by_spec: dict[str, list[float]] = {}
    arrival = (
        PanelArrival()
        if conveyor_error is None
        else PanelArrival(position_error_m=conveyor_error[0], yaw_error_rad=float(np.radians(conveyor_error[1])))
    )
    reg_pos_err, reg_yaw_err, reg_times = [], [], []
    panel_refusals: Counter[str] = Counter()
    arrivals: Counter[str] = Counter()
    done = n_arrivals = 0
    while done < n_slots:  # arrivals until the slots asked for are looked into (a small panel gives fewer)
        cell = Workcell.build(
            specs[n_arrivals % len(specs)] if specs else None, seed=int(rng.integers(1 << 31)), arrival=arrival
        )
        n_arrivals += 1
        spec = cell.spec
        arrivals[spec.name] += 1
        if plants is not None:
            cell.plant_all(plants)
        sids = spec.slot_ids()
        n_here = min(SLOTS_PER_ARRIVAL, n_slots - done, len(sids))
        if register:
            reg, dt = _register(cell, cam_cfg, rng, registration)
            reg_times.append(dt)
            if isinstance(reg, PerceptionError):
                panel_refusals[str(reg)[:80]] += 1
                refusals["panel refused"] += n_here
                done += n_here
                continue
            T_err = reg.T_base_panel.inverse() * cell.panel.T_base_panel
            centre = spec.centre_in_panel_m
            reg_pos_err.append(
                float(np.linalg.norm((reg.T_base_panel.act(centre) - cell.panel.T_base_panel.act(centre))[:2]))
            )
            reg_yaw_err.append(float(abs(np.degrees(pin.log3(T_err.rotation)[2]))))
            spec = reg.registered_spec(spec)
        if plants is not None:
            done += n_here
            continue
        for k in rng.choice(len(sids), size=n_here, replace=False):
            sid = sids[k]
            prior = slot_prior(spec, sid)
            T_base_cam = view_pose_camera(prior, view)
            frame = _still_camera(cell, T_base_cam, cam_cfg, rng).capture()
            t0 = time.perf_counter()
            try:
                est = estimate_slot_pose(SlotObservation(frame, T_base_cam, prior), segmenter)
            except PerceptionError as e:
                times.append(time.perf_counter() - t0)
                refusals[str(e).split(":")[0][:60]] += 1
                done += 1
                continue
            times.append(time.perf_counter() - t0)
            T_true = cell.slot_pose(sid)
            dp = float(np.linalg.norm(est.T_base_slot.translation - T_true.translation))
            da = float(np.arccos(np.clip(est.T_base_slot.rotation[:, 2] @ T_true.rotation[:, 2], -1, 1)))
            pos_err.append(dp)
            axis_err.append(da)
            tube = spec.tube_of(sid)
            key = f"{tube.slot_diameter_m * 1e3:.0f} mm, {np.degrees(tube.slot_angle_rad):.0f} deg"
            by_spec.setdefault(key, []).append(dp)
            wrong += dp > WRONG_POSITION_M or da > WRONG_AXIS_RAD
            done += 1
        if progress:
            print(f"\r  {done}/{n_slots} slots", end="", flush=True)
    if progress:
        print()
    lo, hi = wilson_interval(len(pos_err), done) if done else (0.0, 0.0)
    result: dict[str, Any] = {
        "slots": done if plants is None else 0,
        "arrivals_by_panel": dict(arrivals),
        "noise_scale": noise_scale,
        "view_distance_m": view.distance_m,
        "conveyor_error": {"position_m": arrival.position_error_m, "yaw_deg": float(np.degrees(arrival.yaw_error_rad))},
        "registered": register,
        "plants_growth": plants,
        "estimated": len(pos_err),
        "estimated_interval_95": [lo, hi],
        "refused": int(sum(refusals.values())),
        "refusal_reasons": dict(refusals),
        "silently_wrong": int(wrong),
        "position_error_m": _percentiles(pos_err),
        "axis_error_deg": _percentiles(list(np.degrees(axis_err))),
        "time_per_slot_s": _percentiles(times),
        "position_error_by_spec_m": {k: _percentiles(v) for k, v in by_spec.items()},
        "panel_registration": {
            "panels": len(reg_times),
            "refused": dict(panel_refusals),
            "centre_error_m": _percentiles(reg_pos_err),
            "yaw_error_deg": _percentiles(reg_yaw_err),
            "time_s": _percentiles(reg_times),
        }
        if register
        else None,
    }
    p, ax, t = result["position_error_m"], result["axis_error_deg"], result["time_per_slot_s"]
    where = (
        f"{len(specs) if specs else 1} panel spec(s), noise x{noise_scale:g}, conveyor error "
        f"±{arrival.position_error_m * 1e3:g} mm / ±{np.degrees(arrival.yaw_error_rad):g}°"
    )
    if plants is not None:
        print(f"perception: panel registration only, every slot holding a plant of growth {plants:g}; {where}")
    else:
        print(
            f"perception ({name}), {done} slots on {where}, view {view.distance_m:.2f} m"
            f"{', panels registered' if register else ''}: {len(pos_err)} estimated ({len(pos_err) / max(done, 1):.1%}, "
            f"95 % [{lo:.1%}, {hi:.1%}]), {result['refused']} refused, {wrong} silently wrong (> 5 mm or 5°)"
        )
    if register and reg_times:
        rp, ry, rt = (result["panel_registration"][k] for k in ("centre_error_m", "yaw_error_deg", "time_s"))
        print(
            f"  panel registration: {len(reg_times)} panels, {sum(panel_refusals.values())} refused; centre error "
            + (
                f"p50 {rp['p50'] * 1e3:.2f} mm, p95 {rp['p95'] * 1e3:.2f} mm, max {rp['max'] * 1e3:.2f} mm; yaw error "
                f"p95 {ry['p95']:.3f}°, max {ry['max']:.3f}°; "
                if rp
                else ""
            )
            + f"time p50 {rt['p50']:.2f} s, max {rt['max']:.2f} s (rendering excluded)"
        )
        for reason, count in panel_refusals.items():
            print(f"  panel refused {count}x: {reason}")
    if p:
        print(
            f"  position error: p50 {p['p50'] * 1e3:.2f} mm, p95 {p['p95'] * 1e3:.2f} mm, max {p['max'] * 1e3:.2f} mm "
            "(target p95 <= 2 mm)"
        )
        print(f"  axis error:     p50 {ax['p50']:.2f}°, p95 {ax['p95']:.2f}°, max {ax['max']:.2f}° (target p95 <= 2°)")
        for k, v in result["position_error_by_spec_m"].items():
            print(f"    {k}: p95 {v['p95'] * 1e3:.2f} mm over the slots of that spec")
    if t:  # none where no slot was looked into (every panel refused, or holding plants)
        print(
            f"  time per slot (rendering excluded): p50 {t['p50'] * 1e3:.1f} ms, p95 {t['p95'] * 1e3:.1f} ms "
            "(target < 50 ms)"
        )
    for reason, count in refusals.items():
        print(f"  refused {count}x: {reason}")
    if json_out:
        Path(json_out).write_text(json.dumps(result, indent=2))
    return result
