"""One definition of the cell's furniture: the simulator's world is built from the same
:class:`~cvfd.cell.layout.CellLayout` whose boxes cvfd plans around, and its meshes fill
exactly those boxes — for the shipped layout and for one commissioned differently."""

from __future__ import annotations

from dataclasses import asdict, fields

import numpy as np
import pytest

from cvfd.cell.layout import CellLayout
from cvfd.daemon.settings import CellConfig
from cvfd.errors import ConfigError
from cvfd.planning.robot_model import PandaModel
from sim_backend.workcell import Workcell, WorkcellLayout

OTHER = dict(
    sapling_tray_position_m=(0.42, -0.33, 0.09),
    sapling_rows=5,
    sapling_cols=3,
    sapling_pitch_x_m=0.05,
    sapling_pitch_y_m=0.07,
    sapling_tray_rim_m=0.03,
    collection_tray_position_m=(0.38, 0.40, 0.08),
    collection_tray_extents_m=(0.26, 0.20, 0.08),
    collection_tray_wall_m=0.008,
    table_centre_xy_m=(0.25, 0.05),
)


def _aabb(obj) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) corners of a world object's mesh in the base frame (m)."""
    mesh = obj.mesh.copy()
    mesh.apply_transform(obj.T_base_obj.homogeneous)
    return mesh.bounds[0], mesh.bounds[1]


def _corners(box) -> tuple[np.ndarray, np.ndarray]:
    _, centre, extents = box
    return centre - extents / 2, centre + extents / 2


@pytest.mark.parametrize("changes", [{}, OTHER], ids=["shipped", "commissioned otherwise"])
def test_the_simulated_furniture_fills_the_boxes_cvfd_plans_around(changes):
    layout = WorkcellLayout(**changes)
    cell = CellConfig(**asdict(layout.layout()))  # what commissioning this cell would write in [cell]
    world = Workcell.build(seed=0, layout=layout).world
    objects = {o.name: o for o in world.objects.values()}

    for name, box in [
        ("table", cell.table_box()),
        ("collection_tray", cell.collection_tray_box()),
        ("sapling_tray", cell.sapling_tray_box(with_pods=False)),
    ]:
        assert np.allclose(_aabb(objects[name]), _corners(box), atol=1e-6), name
    for c in range(cell.n_pod_cells):
        assert np.allclose(_aabb(objects[f"pod{c}"]), _corners(cell.pod_box(c)), atol=1e-6), c
    # The harvest's check: the tray's floor and walls, the mesh less its inside.
    walls = [_corners(b) for b in cell.collection_tray_walls()]
    union = (np.min([lo for lo, _ in walls], axis=0), np.max([hi for _, hi in walls], axis=0))
    assert np.allclose(union, _aabb(objects["collection_tray"]), atol=1e-6)
    volume = sum(float(np.prod(b[2])) for b in cell.collection_tray_walls())
    assert volume == pytest.approx(objects["collection_tray"].mesh.volume, rel=1e-6)
    # The free moves' box: the tray with its pods, up to their tops.
    low, high = _corners(cell.sapling_tray_box())
    tops = [_aabb(objects[f"pod{c}"])[1][2] for c in range(cell.n_pod_cells)]
    assert high[2] == pytest.approx(max(tops)) and low[2] == pytest.approx(cell.table_top_z_m)


def test_cvfd_defaults_are_the_simulated_cell():
    assert CellConfig().layout() == WorkcellLayout().layout() == CellLayout()
    assert {f.name for f in fields(CellLayout)} <= {f.name for f in fields(CellConfig)}


def test_the_pod_phase_is_checked_against_the_tray_block_and_the_pods_left():
    cell, model = CellConfig(), PandaModel()
    names = {o.name for o in cell.tray_model(model, 4, left={0, 4, 9}).obstacles}
    assert names == {"sapling_tray", "pod in tray cell 0", "pod in tray cell 9"}
    in_order = cell.tray_model(model, cell.n_pod_cells - 2)
    assert {o.name for o in in_order.obstacles} == {"sapling_tray", f"pod in tray cell {cell.n_pod_cells - 1}"}
    assert in_order.held_may_touch == {"sapling_tray"}  # the held pod leaves its pocket


@pytest.mark.parametrize(
    "bad, match",
    [
        (dict(pod_protrusion_m=0.05), "less than the pod's height"),
        (dict(sapling_tray_position_m=(0.4, -0.35, 0.01)), "above the table"),
        (dict(collection_tray_extents_m=(0.2, 0.0, 0.1)), "must be > 0"),
        (dict(table_centre_xy_m=(0.3, 0.0, 0.0)), "expected 2 finite numbers"),
        (dict(sapling_tray_rim_m=-0.01), "0..0.2 m"),
        (dict(collection_tray_wall_m=0.15), "leaves the tray"),
        (dict(collection_tray_wall_m=0.0), "collection_tray_wall_m"),
    ],
)
def test_a_layout_that_cannot_be_built_is_refused_with_the_key(bad, match):
    with pytest.raises(ConfigError, match=match):
        CellConfig(**bad)
    with pytest.raises(ConfigError, match=match):
        WorkcellLayout(**bad)
