"""Panel registration from rendered depth: known stopping errors recovered on several
panel specs, and the panels that cannot be registered refused with the check named."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest

from cvfd.errors import ConfigError
from cvfd.cell.panel import DEFAULT_PANEL_PATH, PANELS_DIR, load_panel_spec
from cvfd.perception.panel_registration import (
    PanelRegistrationConfig,
    PanelRegistrationError,
    panel_model_points,
    panel_view_cameras,
    register_panel,
)
from cvfd.perception.prior import slot_prior
from sim_backend.camera import SimCamera, SimCameraConfig
from sim_backend.panel_world import PanelArrival
from sim_backend.workcell import Workcell

DEFAULT = DEFAULT_PANEL_PATH
SINGLE = PANELS_DIR / "single_tube_35mm.toml"


def _stopped(spec_file, dx_m: float, dy_m: float, yaw_deg: float, seed: int = 0) -> Workcell:
    """A workcell whose panel (built with manufacturing scatter, no stopping error)
    stopped (dx, dy) off with its centre and turned by ``yaw_deg`` about it."""
    arrival = replace(PanelArrival(), position_error_m=0.0, yaw_error_rad=0.0)
    wc = Workcell.build(spec_file, seed=seed, arrival=arrival)
    c = pin.SE3(np.eye(3), wc.spec.T_base_panel.act(wc.spec.centre_in_panel_m))
    turn = pin.SE3(pin.utils.rotate("z", math.radians(yaw_deg)), np.zeros(3))
    wc.redock(pin.SE3(np.eye(3), np.array([dx_m, dy_m, 0.0])) * c * turn * c.inverse())
    return wc


def _views(wc: Workcell, spec=None, config=PanelRegistrationConfig(), seed: int = 0):
    pose = [pin.SE3.Identity()]
    camera = SimCamera(wc.world, lambda: pose[0], pin.SE3.Identity(), SimCameraConfig(noise=True, seed=seed))
    out = []
    for T_base_cam in panel_view_cameras(spec or wc.spec, camera.intrinsics, config):
        pose[0] = T_base_cam
        out.append((camera.capture(), T_base_cam))
    return out


def _random(k: int, seed: int = 1):
    from cvfd.bench.panel_family import random_panels

    return random_panels(k + 1, seed=seed)[k]


@pytest.mark.parametrize(
    "spec_file, dx_m, dy_m, yaw_deg, tol_m, tol_deg",
    [
        (DEFAULT, 0.045, -0.048, 9.0, 0.002, 0.4),
        (DEFAULT, -0.03, 0.05, -10.0, 0.002, 0.4),
        (SINGLE, -0.05, 0.02, 8.0, 0.003, 3.0),
        ("random 3", 0.04, 0.03, -8.0, 0.002, 0.5),  # 4 mixed tubes: 25-38 mm slots at 36-60 deg
        ("random 9", -0.045, -0.02, 9.0, 0.002, 0.5),  # 3 tubes of 90 mm, 26 mm slots at 32 deg
        # 2 tubes (90 and 75 mm), stopped nearly 50 mm too far back: the search must start
        # that far back too (from the nominal depth ICP turned it 33 deg instead)
        ("random 16 2", 0.0494, -0.0336, 2.2, 0.002, 0.5),
    ],
)
def test_a_known_stopping_error_is_recovered_and_every_slot_prior_follows(
    spec_file, dx_m, dy_m, yaw_deg, tol_m, tol_deg
):
    if isinstance(spec_file, str) and spec_file.startswith("random"):
        k, seed = (int(v) for v in (spec_file.split()[1:] + ["1"])[:2])
        spec_file = _random(k, seed)  # from the bench's panel family (seed 1 unless given)
    wc = _stopped(spec_file, dx_m, dy_m, yaw_deg)
    reg = register_panel(_views(wc), wc.spec)
    assert np.allclose(reg.shift_m, [dx_m, dy_m], atol=tol_m), reg.to_json()
    assert abs(math.degrees(reg.yaw_rad) - yaw_deg) < tol_deg, reg.to_json()
    registered = reg.registered_spec(wc.spec)
    # Every slot's prior now lies within a few mm of the truth; the nominal one did not.
    for sid in wc.spec.slot_ids():
        truth = wc.panel.T_base_slot(sid).translation
        assert np.linalg.norm(slot_prior(registered, sid).T_base_slot.translation - truth) < 0.006
        assert np.linalg.norm(slot_prior(wc.spec, sid).T_base_slot.translation - truth) > 0.02


def test_a_panel_further_off_than_accepted_is_refused_as_too_far():
    wc = _stopped(DEFAULT, 0.0, 0.07, 0.0)
    with pytest.raises(PanelRegistrationError, match="re-dock it") as e:
        register_panel(_views(wc), wc.spec)
    assert e.value.check == "too_far"


def test_no_panel_in_front_of_the_camera_is_refused_with_what_to_check():
    wc = _stopped(DEFAULT, 0.0, 0.0, 0.0)
    views = _views(wc)
    for frame, _ in views:
        frame.depth_m[:] = 0.0  # nothing there (or the camera blind)
    with pytest.raises(PanelRegistrationError, match="is a panel there") as e:
        register_panel(views, wc.spec)
    assert e.value.check == "points"


def test_the_wrong_spec_does_not_register():
    """The single-tube panel's images registered as a four-tube default panel: most of
    the model is missing or the fit is poor: refused, never a confident wrong pose."""
    wc = _stopped(SINGLE, 0.01, 0.0, 2.0)
    spec = load_panel_spec(DEFAULT)
    with pytest.raises(PanelRegistrationError) as e:
        register_panel(_views(wc, spec=spec), spec)
    assert e.value.check in ("fit", "ambiguous", "points"), e.value


def test_the_model_is_the_visible_surface_only():
    """No model point lies inside a tube (collars cut at the tube) or inside a collar."""
    spec = load_panel_spec(DEFAULT)
    P, N = panel_model_points(spec)
    assert np.allclose(np.linalg.norm(N, axis=1), 1.0)
    for i, tube in enumerate(spec.tubes):
        local = P - spec.T_panel_tube(i).translation
        r = np.hypot(local[:, 0], local[:, 1])
        assert not np.any(r < tube.outer_diameter_m / 2 - 1e-6)
        for j in range(tube.n_slots):
            T = tube.T_tube_slot(j)
            q = (local - T.translation) @ T.rotation
            inside = (
                (np.hypot(q[:, 0], q[:, 1]) < tube.collar_outer_diameter_m / 2 - 1e-3)
                & (np.hypot(q[:, 0], q[:, 1]) > tube.slot_diameter_m / 2 + 1e-3)
                & (q[:, 2] > 1e-3)
                & (q[:, 2] < tube.collar_length_m - 1e-3)
            )
            assert not np.any(inside)


@pytest.mark.parametrize(
    "key, value",
    [
        ("view_distance_m", 0.1),
        ("max_shift_m", -0.01),
        ("max_yaw_deg", 45.0),
        ("min_fitness", 1.5),
        ("redock_deadband_m", float("nan")),
    ],
)
def test_bad_registration_settings_are_refused_with_the_key_named(key, value):
    with pytest.raises(ConfigError, match=f"panel_registration.{key}"):
        PanelRegistrationConfig(**{key: value})


def test_a_returning_panel_with_grown_plants_registers_from_where_it_was_planted():
    """Harvest: the plants hide much of the panel and pull a free search off; from the
    planting's registration only the depth near the panel counts, and the redock (a
    few mm here, larger than the simulator's usual) is measured."""
    wc = _stopped(DEFAULT, 0.02, -0.01, 3.0)
    planted = register_panel(_views(wc), wc.spec)
    wc.plant_all(growth=0.3)
    c = pin.SE3(np.eye(3), wc.panel.T_base_panel.act(wc.spec.centre_in_panel_m))
    redock = (
        pin.SE3(np.eye(3), np.array([0.004, -0.003, 0.0]))
        * c
        * pin.SE3(pin.utils.rotate("z", math.radians(0.5)), np.zeros(3))
        * c.inverse()
    )
    wc.redock(redock)
    returned = register_panel(_views(wc, seed=1), wc.spec, T_expected_base_panel=planted.T_base_panel)
    T_moved = returned.T_base_panel * planted.T_base_panel.inverse()
    for sid in wc.spec.slot_ids():  # the planted slot poses, moved by what was measured
        p = planted.registered_spec(wc.spec).nominal_slot_pose(sid).translation
        assert np.linalg.norm(T_moved.act(p) - redock.act(p)) < 0.0015
