"""The panel spec (cvfd.cell.panel), the simulated panel (sim_backend.panel_world), the other
objects (sim_backend.objects) and the workcell that holds them (sim_backend.workcell)."""

import copy
import math
import tomllib

import coal
import numpy as np
import open3d as o3d
import pinocchio as pin
import pytest
import trimesh

from cvfd.errors import ConfigError, DataError
from cvfd.cell.panel import (
    DEFAULT_PANEL_PATH,
    PANELS_DIR,
    PanelSpec,
    TubeSpec,
    load_panel_spec,
    panel_spec_from_dict,
)
from sim_backend.farmer import Layout
from sim_backend.objects import (
    POD_HEIGHT_M,
    POD_SEATED_DEPTH_M,
    POD_TOP_WIDTH_M,
    SaplingTray,
    add_plant,
    pod_mesh,
    regrow_plant,
)
from sim_backend.panel_world import (
    SLOT_SECTIONS,
    PanelArrival,
    add_panel_to_world,
    arrive,
    collar_mesh,
    tube_mesh,
)
from sim_backend.workcell import Workcell, WorkcellLayout
from sim_backend.world import World

#: Triangle budget of the whole (unplanted) default panel, for the renderer.
PANEL_TRIANGLE_BUDGET = 25_000


@pytest.fixture(scope="module")
def spec() -> PanelSpec:
    return load_panel_spec(DEFAULT_PANEL_PATH)


@pytest.fixture(scope="module")
def doc() -> dict:
    with DEFAULT_PANEL_PATH.open("rb") as f:
        return tomllib.load(f)


@pytest.fixture(scope="module")
def truth(spec):
    return arrive(spec, np.random.default_rng(7))


@pytest.fixture(scope="module")
def panel_world(truth):
    world = World()
    add_panel_to_world(world, truth)
    return world


def _scene(meshes):
    """open3d ray-casting scene of trimesh meshes; returns the scene and geometry ids."""
    scene = o3d.t.geometry.RaycastingScene()
    ids = [
        scene.add_triangles(
            o3d.core.Tensor(np.asarray(m.vertices, np.float32)), o3d.core.Tensor(np.asarray(m.faces, np.uint32))
        )
        for m in meshes
    ]
    return scene, ids


def _cast(scene, origins, directions):
    rays = np.hstack([np.atleast_2d(origins), np.atleast_2d(directions)]).astype(np.float32)
    out = scene.cast_rays(o3d.core.Tensor(rays))
    return out["t_hit"].numpy(), out["geometry_ids"].numpy()


# --- spec loading --------------------------------------------------------------------------
def test_shipped_panel_specs_load(spec):
    assert spec.name == "default"
    assert len(spec.tubes) == 4 and len(spec.slot_ids()) == 20
    assert {t.slot_diameter_m for t in spec.tubes} == {0.030, 0.035}
    assert {round(math.degrees(t.slot_angle_rad), 6) for t in spec.tubes} == {45.0, 60.0}
    assert spec.tubes[3].slot_spacing_m == 0.09 and spec.tubes[0].slot_spacing_m == 0.08  # override of the default
    single = load_panel_spec(PANELS_DIR / "single_tube_35mm.toml")
    assert len(single.tubes) == 1 and single.tubes[0].slot_diameter_m == 0.035
    assert single.slot_ids() == [(0, j) for j in range(5)]


def test_default_slots_lie_in_front_of_the_panda(spec):
    P = np.array([T.translation for T in spec.nominal_slot_poses().values()])
    assert np.all((P[:, 0] > 0.5) & (P[:, 0] < 0.6))
    assert np.all(np.abs(P[:, 1]) <= 0.2 + 1e-9)
    assert P[:, 2].min() >= 0.15 and P[:, 2].max() <= 0.55


def _edit(doc, fn):
    d = copy.deepcopy(doc)
    fn(d)
    return d


def _set(path, value):
    def fn(d):
        node = d
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = value

    return fn


def _delete(path):
    def fn(d):
        node = d
        for k in path[:-1]:
            node = node[k]
        del node[path[-1]]

    return fn


BAD_DOCS = [
    (_set(["colour"], "red"), "unknown key"),
    (_delete(["name"]), "name must be"),
    (_set(["name"], ""), "name must be"),
    (_delete(["pose"]), r"missing \[pose\]"),
    (_set(["pose"], 3.0), r"\[pose\]: expected a table"),
    (_set(["pose", "roll_deg"], 1.0), r"\[pose\]: unknown key"),
    (_set(["pose", "position_m"], [0.6, 0.0]), r"position_m: expected \[x, y, z\]"),
    (_set(["pose", "position_m"], ["a", 0.0, 0.0]), "position_m"),
    (_delete(["pose", "position_m"]), "position_m"),
    (_set(["pose", "yaw_deg"], "north"), "yaw_deg"),
    (_set(["pose", "yaw_rad"], 0.1), "yaw_deg or yaw_rad, not both"),
    (_set(["tube_defaults"], 1), r"\[tube_defaults\] must be a table"),
    (_set(["tube_defaults", "colour"], 1), r"\[tube_defaults\]: unknown key"),
    (_delete(["tubes"]), r"at least one \[\[tubes\]\]"),
    (_set(["tubes"], []), r"at least one \[\[tubes\]\]"),
    (_set(["tubes"], [1, 2]), r"at least one \[\[tubes\]\]"),
    (_delete(["tubes", 1, "slot_diameter_m"]), r"tubes\[1\]: missing key\(s\) \['slot_diameter_m'\]"),
    (_delete(["tube_defaults", "n_slots"]), r"tubes\[0\]: missing key\(s\) \['n_slots'\]"),
    (_set(["tubes", 2, "slot_width_m"], 0.03), r"tubes\[2\]: unknown option"),
    (_set(["tubes", 2, "slot_diameter_m"], "wide"), r"tubes\[2\]\.slot_diameter_m"),
    (_set(["tubes", 2, "slot_diameter_m"], True), r"tubes\[2\]\.slot_diameter_m"),
    (_set(["tubes", 0, "n_slots"], 5.0), r"tubes\[0\]\.n_slots"),
    (_set(["tubes", 0, "slot_angle_deg"], "steep"), r"tubes\[0\]\.slot_angle_deg"),
    (_set(["tubes", 0, "slot_angle_rad"], 0.7), r"tubes\[0\]: give slot_angle_deg or slot_angle_rad"),
    (_delete(["tube_spacing_m"]), "missing tube_spacing_m"),
    (_set(["tube_spacing_m"], "0.1"), "tube_spacing_m"),
    (_set(["tube_spacing_m"], 0.07), "tubes 0 and 1 would touch"),
    # Range checks of TubeSpec, each naming its key.
    (_set(["tubes", 0, "outer_diameter_m"], -0.075), "collar_outer_diameter_m|outer_diameter_m"),
    (_set(["tubes", 0, "outer_diameter_m"], float("nan")), "finite"),
    (_set(["tubes", 0, "wall_thickness_m"], 0.0), "wall_thickness_m"),
    (_set(["tubes", 0, "wall_thickness_m"], 0.04), "wall_thickness_m"),
    (_set(["tubes", 0, "slot_diameter_m"], 0.0), "slot_diameter_m must be > 0"),
    (_set(["tubes", 0, "collar_outer_diameter_m"], 0.035), "collar_outer_diameter_m must lie"),
    (_set(["tubes", 0, "collar_outer_diameter_m"], 0.080), "collar_outer_diameter_m must lie"),
    (_set(["tubes", 0, "slot_angle_deg"], -5.0), "slot_angle_rad must be in"),
    (_set(["tubes", 0, "slot_angle_deg"], 85.0), "slot_angle_rad must be in"),
    (_set(["tubes", 0, "n_slots"], 0), "n_slots must be >= 1"),
    (_set(["tubes", 2, "collar_length_m"], 0.030), "collar_length_m .* too short"),
    (_set(["tubes", 3, "slot_spacing_m"], 0.075), "slot_spacing_m .* would overlap"),
    (_set(["tubes", 0, "first_slot_height_m"], 0.02), "below the tube's foot"),
    (_set(["tubes", 0, "length_m"], 0.45), "length_m .* highest collar"),
]


@pytest.mark.parametrize("edit, message", BAD_DOCS, ids=[f"{i}-{m[:30]}" for i, (_, m) in enumerate(BAD_DOCS)])
def test_bad_spec_is_a_config_error_naming_the_key(doc, edit, message):
    with pytest.raises(ConfigError, match=message) as e:
        panel_spec_from_dict(_edit(doc, edit), "panel.toml")
    assert "panel.toml" in str(e.value)


def test_spec_file_errors_name_the_file(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_panel_spec(tmp_path / "nope.toml")
    f = tmp_path / "broken.toml"
    f.write_text("[pose\n")
    with pytest.raises(ConfigError, match="not valid TOML") as e:
        load_panel_spec(f)
    assert str(f) in str(e.value)
    f.write_text(DEFAULT_PANEL_PATH.read_text().replace("tube_spacing_m = 0.10", "tube_spacing_m = 0.01"))
    with pytest.raises(ConfigError, match="tube_spacing_m") as e:
        load_panel_spec(f)
    assert str(f) in str(e.value)


def test_angles_in_radians_and_a_tube_overriding_the_default_unit(doc):
    d = copy.deepcopy(doc)
    d["tube_defaults"]["slot_angle_deg"] = 45.0
    del d["tubes"][0]["slot_angle_deg"]
    d["tubes"][1]["slot_angle_rad"] = math.radians(50.0)
    del d["tubes"][1]["slot_angle_deg"]
    d["pose"] = {"position_m": [0.6, -0.15, 0.0], "yaw_rad": 0.05}
    s = panel_spec_from_dict(d)
    assert s.tubes[0].slot_angle_rad == pytest.approx(math.radians(45.0))
    assert s.tubes[1].slot_angle_rad == pytest.approx(math.radians(50.0))
    assert s.yaw_rad == 0.05


def test_spec_objects_check_their_input(spec):
    with pytest.raises(ConfigError, match="at least one tube"):
        PanelSpec("p", (), 0.1, (0.6, 0.0, 0.0))
    with pytest.raises(ConfigError, match="position_m"):
        PanelSpec("p", spec.tubes, 0.1, (0.6, 0.0))
    with pytest.raises(DataError):
        spec.nominal_slot_pose((4, 0))
    with pytest.raises(DataError):
        spec.nominal_slot_pose((0, 5))


# --- nominal slot poses ----------------------------------------------------------------------
def test_nominal_slot_poses_follow_the_spec(spec):
    poses = spec.nominal_slot_poses()
    assert list(poses) == spec.slot_ids()
    for (i, j), T in poses.items():
        tube = spec.tubes[i]
        a = tube.slot_angle_rad
        z = T.rotation[:, 2]
        # Into the tube: away from the robot (+x) and down, at the slot angle.
        assert z == pytest.approx([math.cos(a), 0.0, -math.sin(a)], abs=1e-12)
        assert T.rotation[:, 0] == pytest.approx([0.0, 1.0, 0.0], abs=1e-12)
        assert T.translation[2] == pytest.approx(
            spec.position_m[2] + tube.first_slot_height_m + j * tube.slot_spacing_m
        )
        assert T.translation[1] == pytest.approx(spec.position_m[1] + i * spec.tube_spacing_m)
        # The mouth is the collar length before the axis meets the tube's outer surface.
        pierce = T.translation + tube.collar_length_m * z
        tube_axis_xy = np.array(spec.position_m[:2]) + [0.0, i * spec.tube_spacing_m]
        assert pierce[0] == pytest.approx(tube_axis_xy[0] - tube.outer_diameter_m / 2)
        # The same frame as the farmer's Layout.
        layout = Layout(panel_x_m=float(T.translation[0]), slot_angle_rad=a)
        L = layout.slot_pose(float(T.translation[1]), float(T.translation[2]))
        assert np.allclose(L.homogeneous, T.homogeneous, atol=1e-12)
    z0 = poses[(0, 0)].translation
    assert poses[(0, 1)].translation - z0 == pytest.approx([0.0, 0.0, spec.tubes[0].slot_spacing_m])
    assert poses[(1, 0)].translation - z0 == pytest.approx([0.0, spec.tube_spacing_m, 0.0])


def test_panel_yaw_turns_every_slot(spec):
    import dataclasses

    turned = dataclasses.replace(spec, yaw_rad=math.radians(10.0))
    Rz = pin.utils.rotate("z", math.radians(10.0))
    for sid, T in turned.nominal_slot_poses().items():
        T0 = spec.nominal_slot_pose(sid)
        assert np.allclose(T.rotation, Rz @ T0.rotation)
        p = np.array(spec.position_m)
        assert np.allclose(T.translation, p + Rz @ (T0.translation - p))


# --- arrivals --------------------------------------------------------------------------------
def test_an_exact_arrival_is_the_nominal_panel(spec):
    truth = arrive(spec, np.random.default_rng(0), PanelArrival.exact())
    for sid, T in spec.nominal_slot_poses().items():
        assert np.allclose(truth.T_base_slot(sid).homogeneous, T.homogeneous, atol=1e-12)


def test_arrival_error_stays_within_bounds(spec):
    cfg = PanelArrival()
    centre = spec.T_base_panel.act(spec.centre_in_panel_m)
    shifts, yaws = [], []
    for seed in range(200):
        t = arrive(spec, np.random.default_rng(seed), cfg)
        shifts.append(t.T_base_panel.act(spec.centre_in_panel_m) - centre)
        R = spec.T_base_panel.rotation.T @ t.T_base_panel.rotation
        yaws.append(math.atan2(R[1, 0], R[0, 0]))
        for (i, j), s in t.slots.items():
            tube = spec.tubes[i]
            assert abs(s.angle_rad - tube.slot_angle_rad) <= cfg.clip_sigmas * cfg.slot_angle_sigma_rad + 1e-12
            assert abs(s.pierce_height_m - tube.pierce_height_m(j)) <= cfg.clip_sigmas * cfg.slot_height_sigma_m + 1e-12
    shifts, yaws = np.array(shifts), np.array(yaws)
    assert np.all(np.abs(shifts[:, :2]) <= cfg.position_error_m + 1e-12)
    assert np.allclose(shifts[:, 2], 0.0)
    assert np.all(np.abs(yaws) <= cfg.yaw_error_rad + 1e-12)
    # And the errors really are spread over their range.
    assert np.abs(shifts[:, :2]).max() > 0.8 * cfg.position_error_m
    assert np.abs(yaws).max() > 0.8 * cfg.yaw_error_rad


def test_arrivals_are_reproducible_by_seed(spec):
    a = arrive(spec, np.random.default_rng(3)).slot_poses()
    b = arrive(spec, np.random.default_rng(3)).slot_poses()
    c = arrive(spec, np.random.default_rng(4)).slot_poses()
    assert all(np.array_equal(a[s].homogeneous, b[s].homogeneous) for s in a)
    assert not all(np.allclose(a[s].homogeneous, c[s].homogeneous) for s in a)


def test_arrival_checks_its_input(spec):
    with pytest.raises(ConfigError, match="position_error_m"):
        PanelArrival(position_error_m=-0.01)
    with pytest.raises(ConfigError, match="clip_sigmas"):
        PanelArrival(clip_sigmas=0.0)
    with pytest.raises(DataError, match="Generator"):
        arrive(spec, 3)
    with pytest.raises(DataError, match="no slot"):
        arrive(spec, np.random.default_rng(0)).T_base_slot((9, 9))


# --- panel meshes ----------------------------------------------------------------------------
def test_panel_meshes_are_watertight_and_within_budget(panel_world, spec):
    tubes, collars = panel_world.of_kind("tube"), panel_world.of_kind("collar")
    assert [o.name for o in tubes] == [f"tube{i}" for i in range(4)]
    assert len(collars) == 20 and "tube2/slot3/collar" in panel_world.objects
    for o in tubes + collars:
        assert o.mesh.is_watertight and o.mesh.is_volume, o.name
        assert o.mesh.body_count == 1, o.name
        assert o.collides
    assert sum(len(o.mesh.faces) for o in tubes + collars) < PANEL_TRIANGLE_BUDGET


def test_the_slot_hole_really_exists(panel_world, truth, spec):
    scene, ids = _scene([o.mesh.copy().apply_transform(o.T_base_obj.homogeneous) for o in panel_world.objects.values()])
    names = list(panel_world.objects)
    for (i, j), s in truth.slots.items():
        tube = spec.tubes[i]
        T = s.T_base_slot
        axis, ex, ey = T.rotation[:, 2], T.rotation[:, 0], T.rotation[:, 1]
        r_bore = tube.slot_diameter_m / 2
        back_off = 0.1
        offsets = [np.zeros(3)] + [
            0.8 * r_bore * (math.cos(p) * ex + math.sin(p) * ey) for p in np.linspace(0, 2 * math.pi, 8, endpoint=False)
        ]
        origins = np.array([T.translation - back_off * axis + o for o in offsets])
        t_hit, gid = _cast(scene, origins, np.tile(axis, (len(origins), 1)))
        T_base_tube = truth.T_base_tube[i]
        for k in range(len(origins)):
            # Nothing in the way through the mouth and the hole: the ray ends on the
            # inside of the tube's back wall (behind the plane of the tube's axis), or,
            # steep and low, leaves through the tube's open foot.
            if not np.isfinite(t_hit[k]):
                assert T_base_tube.actInv(origins[k] + 0.3 * axis)[2] < 0.0, (i, j, k)
                continue
            assert names[ids.index(gid[k])] == f"tube{i}", (i, j, k)
            hit_in_tube = T_base_tube.actInv(origins[k] + t_hit[k] * axis)
            assert hit_in_tube[0] > 0.0, (i, j, k)
        # Control: a ray inside the collar's wall hits the collar at the mouth.
        r_wall = (r_bore + tube.collar_outer_diameter_m / 2) / 2
        t_hit, gid = _cast(scene, T.translation - back_off * axis + r_wall * ey, axis)
        assert names[ids.index(gid[0])] == f"tube{i}/slot{j}/collar"
        assert t_hit[0] == pytest.approx(back_off, abs=1e-4)


def test_the_tube_wall_is_solid_between_the_slots(spec):
    tube = spec.tubes[0]
    mesh = tube_mesh(tube, [tube.T_tube_slot(j) for j in range(tube.n_slots)])
    scene, _ = _scene([mesh])
    # Halfway between two slots, a horizontal ray from the robot hits the front wall.
    z = (tube.pierce_height_m(1) + tube.pierce_height_m(2)) / 2
    t_hit, _ = _cast(scene, [-0.2, 0.0, z], [1.0, 0.0, 0.0])
    assert t_hit[0] == pytest.approx(0.2 - tube.outer_diameter_m / 2, abs=1e-3)


@pytest.mark.parametrize("tube_index", [0, 1, 2, 3])
def test_collar_bore_diameter_is_the_slot_diameter(spec, tube_index):
    tube = spec.tubes[tube_index]
    T_tube_slot = tube.T_tube_slot(1)
    collar = collar_mesh(tube, T_tube_slot)
    assert collar.is_watertight
    assert collar.bounds[0][2] == pytest.approx(0.0, abs=1e-9)  # the mouth is at the slot frame
    scene, _ = _scene([collar])
    # Radial rays from the axis, where the collar is a full ring (before the tube).
    z = (tube.collar_length_m - tube.collar_outer_diameter_m / 2 * math.tan(tube.slot_angle_rad)) / 2
    phis = np.linspace(0, 2 * math.pi, 64, endpoint=False)
    dirs = np.column_stack([np.cos(phis), np.sin(phis), np.zeros_like(phis)])
    t_hit, _ = _cast(scene, np.tile([0.0, 0.0, z], (len(phis), 1)), dirs)
    r = tube.slot_diameter_m / 2
    assert np.all(t_hit <= r + 1e-6)
    assert np.all(t_hit >= r * math.cos(math.pi / SLOT_SECTIONS) - 1e-6)
    # And outwards from outside, the collar's outer wall.
    t_out, _ = _cast(scene, np.tile([0.0, 0.0, z], (len(phis), 1)) + 0.1 * dirs, -dirs)
    assert np.all(np.abs(0.1 - t_out - tube.collar_outer_diameter_m / 2) <= 2e-4)


def test_collars_collide_with_a_box_at_the_rim_not_in_the_bore(panel_world, truth, spec):
    collision = {name: (geom, T) for name, geom, T in panel_world.collision_objects()}
    box = coal.Box(0.005, 0.005, 0.005)
    for sid in [(0, 2), (2, 4)]:
        tube = spec.tubes[sid[0]]
        collar, T_collar = collision[f"tube{sid[0]}/slot{sid[1]}/collar"]
        tube_geom, T_tube = collision[f"tube{sid[0]}"]
        T_slot = truth.T_base_slot(sid)

        def hits(p_slot, geom, T_obj):
            T_box = T_slot * pin.SE3(np.eye(3), np.asarray(p_slot, float))
            req, res = coal.CollisionRequest(), coal.CollisionResult()
            coal.collide(
                box,
                coal.Transform3s(T_box.rotation, T_box.translation),
                geom,
                coal.Transform3s(T_obj.rotation, T_obj.translation),
                req,
                res,
            )
            return res.isCollision()

        inside = [0.0, 0.0, 0.01]
        assert not hits(inside, collar, T_collar)
        assert not hits(inside, tube_geom, T_tube)
        assert hits([tube.slot_diameter_m / 2, 0.0, 0.01], collar, T_collar)
        assert hits([0.0, -tube.slot_diameter_m / 2, 0.01], collar, T_collar)


# --- plants ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def planted():
    wc = Workcell.build(seed=11)
    wc.plant_all(growth=1.0)
    return wc


def test_plants_are_stem_and_foliage(planted):
    objs = planted.objects_at_slot((1, 2))
    assert [o.kind for o in objs] == ["collar", "pod", "stem", "foliage"]
    stem, foliage = objs[2], objs[3]
    assert stem.collides and not foliage.collides
    assert stem.mesh.is_watertight and foliage.mesh.is_watertight
    assert stem.mesh.extents[0] == pytest.approx(0.008, abs=1e-4)
    names = {n for n, _, _ in planted.world.collision_objects()}
    assert stem.name in names and foliage.name not in names
    # The stem runs out of the mouth along the slot axis: the fingers grip it there.
    T = planted.slot_pose((1, 2))
    assert np.allclose(stem.T_base_obj.homogeneous, T.homogeneous)
    assert stem.mesh.bounds[0][2] < 0.0 < stem.mesh.bounds[1][2]


def _rim_rays_first_kind(world, T_slot, r_bore, viewpoint):
    names = list(world.objects)
    scene, ids = _scene([o.mesh.copy().apply_transform(o.T_base_obj.homogeneous) for o in world.objects.values()])
    ex, ey = T_slot.rotation[:, 0], T_slot.rotation[:, 1]
    targets = [T_slot.translation] + [
        T_slot.translation + r_bore * (math.cos(p) * ex + math.sin(p) * ey)
        for p in np.linspace(0, 2 * math.pi, 8, endpoint=False)
    ]
    kinds = []
    for target in targets:
        d = target - viewpoint
        _, gid = _cast(scene, viewpoint, d / np.linalg.norm(d))
        kinds.append(world.objects[names[ids.index(gid[0])]].kind)
    return kinds


def _viewpoints(T_slot):
    axis = T_slot.rotation[:, 2]
    p = T_slot.translation
    return {
        "along the axis": p - 0.3 * axis,
        "level in front": p + np.array([-0.3, 0.0, 0.0]),
        "from above in front": p + np.array([-0.25, 0.05, 0.2]),
    }


def test_grown_plants_hide_the_slot_from_the_front(planted):
    for sid in [(0, 2), (3, 4)]:
        T = planted.slot_pose(sid)
        r = planted.spec.tubes[sid[0]].slot_diameter_m / 2
        for where, v in _viewpoints(T).items():
            assert set(_rim_rays_first_kind(planted.world, T, r, v)) == {"foliage"}, (sid, where)


def test_a_sapling_leaves_the_slot_visible():
    wc = Workcell.build(spec=PANELS_DIR / "single_tube_35mm.toml", seed=2)
    wc.plant((0, 2), growth=0.0)
    T = wc.slot_pose((0, 2))
    kinds = _rim_rays_first_kind(wc.world, T, 0.0175, _viewpoints(T)["along the axis"])
    assert "collar" in kinds or "tube" in kinds


def test_grown_neighbours_touch(planted):
    def foliage(sid):
        o = planted.world.objects[planted.plants[sid].foliage_name]
        return o.mesh.copy().apply_transform(o.T_base_obj.homogeneous)

    for a, b in [((0, 2), (0, 3)), ((0, 2), (1, 2)), ((2, 1), (3, 1))]:
        overlap = trimesh.boolean.intersection([foliage(a), foliage(b)], engine="manifold")
        assert overlap.volume > 1e-7, (a, b)


def test_growth_is_checked_and_changes_the_size():
    world = World()
    T = pin.SE3(pin.utils.rotate("y", 0.0), np.array([0.55, 0.0, 0.3]))
    with pytest.raises(DataError, match="growth"):
        add_plant(world, T, 1.5)
    plant = add_plant(world, T, 0.2, "p")
    small = world.objects[plant.foliage_name].mesh.volume
    plant = regrow_plant(world, plant, 1.0)
    assert plant.growth == 1.0 and world.objects[plant.foliage_name].mesh.volume > 5 * small


# --- the workcell ----------------------------------------------------------------------------
def test_workcell_agrees_with_the_farmers_layout():
    farmer, cell = Layout(), WorkcellLayout()
    assert farmer.pod_tray_position_m == cell.sapling_tray_position_m
    assert farmer.collection_tray_position_m == cell.collection_tray_position_m
    # Released at the farmer's insertion pose, the pod's lower end is well inside the bore
    # (it then slides down the inclined bore to its seat, POD_SEATED_DEPTH_M).
    pod_bottom_depth = farmer.insertion_depth_m - farmer.pod_grip_below_top_m + POD_HEIGHT_M
    assert pod_bottom_depth > 0.015 and POD_SEATED_DEPTH_M > 0
    wc = Workcell.build(seed=0)
    centre = (cell.sapling_rows // 2) * cell.sapling_cols + cell.sapling_cols // 2
    assert np.allclose(wc.sapling_tray.cell_pose(centre).homogeneous, farmer.pod_pose().homogeneous)
    assert np.allclose(wc.T_base_collection_tray.homogeneous, farmer.tray_pose().homogeneous)
    mouths_x = [T.translation[0] for T in wc.spec.nominal_slot_poses().values()]
    assert max(abs(x - farmer.panel_x_m) for x in mouths_x) < 0.005


def test_workcell_holds_every_object(planted):
    kinds = {o.kind for o in planted.world.objects.values()}
    assert kinds == {"table", "sapling_tray", "pod", "tray", "tube", "collar", "stem", "foliage", "calibration_board"}
    assert "check_board" in planted.world.objects  # the board cvfd checks its camera's mount on
    assert len(planted.sapling_tray.pod_poses()) == 21
    for o in planted.world.objects.values():
        assert o.mesh.is_watertight, o.name
    by_slot = planted.objects_by_slot()
    assert set(by_slot) == set(planted.slot_ids())


def test_pods_sit_in_their_tray_cells_without_touching_it():
    wc = Workcell.build(seed=0)
    tray = wc.world.objects["sapling_tray"]
    req = coal.CollisionRequest()
    for i, T in wc.sapling_tray.pod_poses().items():
        pod = wc.world.objects[f"pod{i}"]
        assert np.allclose(pod.T_base_obj.homogeneous, T.homogeneous)
        res = coal.CollisionResult()
        coal.collide(
            pod.coal_geometry(),
            coal.Transform3s(T.rotation, T.translation),
            tray.coal_geometry(),
            coal.Transform3s(tray.T_base_obj.rotation, tray.T_base_obj.translation),
            req,
            res,
        )
        assert not res.isCollision(), i


def test_pod_shape():
    m = pod_mesh()
    assert m.is_watertight
    assert m.bounds[1] == pytest.approx([POD_TOP_WIDTH_M / 2, POD_TOP_WIDTH_M / 2, 0.0])
    assert m.bounds[0][2] == pytest.approx(-POD_HEIGHT_M)
    bottom = m.vertices[np.isclose(m.vertices[:, 2], -POD_HEIGHT_M)]
    assert np.abs(bottom[:, :2]).max() < POD_TOP_WIDTH_M / 2  # tapers


def test_sapling_tray_take():
    tray = SaplingTray(pin.SE3.Identity())
    assert tray.take(4) == "pod4"
    assert 4 not in tray.pod_poses() and len(tray.pod_poses()) == 20
    with pytest.raises(DataError, match="empty"):
        tray.take(4)
    with pytest.raises(DataError, match="cells"):
        tray.take(21)
    d = tray.cell_pose(tray.cols).translation - tray.cell_pose(0).translation
    assert d == pytest.approx([tray.pitch_x_m, 0.0, 0.0])


def test_planting_seats_a_pod_and_a_new_arrival_clears_the_panel():
    wc = Workcell.build(spec=PANELS_DIR / "single_tube_35mm.toml", seed=5)
    wc.plant((0, 1), growth=0.3)
    T = wc.slot_pose((0, 1))
    pod = wc.world.objects["tube0/slot1/pod"]
    # Pod top on the axis, inside the mouth; the pod's up against the slot axis.
    assert np.allclose(T.actInv(pod.T_base_obj.translation), [0.0, 0.0, POD_SEATED_DEPTH_M])
    assert np.allclose(pod.T_base_obj.rotation[:, 2], -T.rotation[:, 2])
    with pytest.raises(DataError, match="already"):
        wc.plant((0, 1))
    with pytest.raises(DataError):
        wc.plant((0, 9))
    before = wc.slot_pose((0, 1))
    wc.new_arrival()
    assert "tube0/slot1/stem" not in wc.world.objects and "tube0/slot1/pod" not in wc.world.objects
    assert not wc.plants and "tube0/slot1/collar" in wc.world.objects
    assert not np.allclose(before.homogeneous, wc.slot_pose((0, 1)).homogeneous)
    # A pod brought by a transplant is used as it is.
    name = wc.sapling_tray.take(0)
    wc.world.move(name, wc.slot_pose((0, 3)))
    wc.plant((0, 3), growth=0.0, pod_name=name)
    assert [o.name for o in wc.objects_at_slot((0, 3))][:2] == ["tube0/slot3/collar", name]


def test_tube_spec_geometry_helpers(spec):
    tube: TubeSpec = spec.tubes[2]
    assert tube.min_collar_length_m == pytest.approx(0.018 * math.tan(math.radians(60)) + 0.002)
    assert tube.collar_footprint_height_m == pytest.approx(0.036 / math.cos(math.radians(60)))
    with pytest.raises(DataError):
        tube.T_tube_slot(5)


def test_workcell_arrivals_are_reproducible_by_seed(spec):
    a, b = Workcell.build(seed=9), Workcell.build(seed=9)
    a.plant_all(0.5)  # planting draws from its own stream: the next arrival is unchanged
    expected = arrive(spec, np.random.default_rng(9)).slot_poses()
    for sid, T in expected.items():
        assert np.array_equal(a.slot_pose(sid).homogeneous, T.homogeneous)
    a.new_arrival(), b.new_arrival()
    assert all(np.array_equal(a.slot_pose(s).homogeneous, b.slot_pose(s).homogeneous) for s in expected)
