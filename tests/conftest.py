import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

#: ../shared/data beside the repository (reference data of the project).
SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"reference data folder {SHARED_DATA} is not present")
    return SHARED_DATA


@pytest.fixture(scope="session")
def panda():
    from cvfd.planning.robot_model import PandaModel

    return PandaModel()


# --- the simulated cell around one daemon (tests/workstation_fixtures.py) ------------------
@pytest.fixture(scope="session")
def taught(tmp_path_factory):
    """One teach session (the simulated farmer); what it left behind, and the
    demonstration file every ``make_cell`` registers."""
    from workstation_fixtures import PANEL, TEACH_SLOT, teach_demonstration

    path, saved, cell = teach_demonstration(tmp_path_factory.mktemp("teach"))
    try:
        facts = {
            "path": path,
            "saved": saved,
            "state": cell.ws.machine.state,
            "grasp_calls": cell.session.robot.faults._grasp_calls,
            "tray_taken": cell.ws.store.value("sapling_tray_taken"),
            "tasks": cell.ws.store.tasks(PANEL),
            "slot": cell.ws.store.slot(PANEL, TEACH_SLOT),
            "seated": dict(cell.session.physics.seated),
            "active": cell.ws.store.active_demonstration("transplant"),
        }
    finally:
        cell.close()
    return facts


@pytest.fixture
def make_cell(tmp_path, taught):
    """``make_cell(**kw)``: a fresh cell (:class:`workstation_fixtures.Cell`) with the
    taught demonstration registered."""
    from workstation_fixtures import Cell

    cells: list = []

    def make(**kw):
        kw.setdefault("demo_path", taught["path"])
        c = Cell(tmp_path / f"cell{len(cells)}", **kw)
        cells.append(c)
        return c

    yield make
    for c in cells:
        c.close()
