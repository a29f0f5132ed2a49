"""The house rules on imports: layers point down only, and no pipeline layer sees the
simulator (its ground truth stays with the judge)."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "cvfd"
#: Top to bottom; a layer may import itself and the layers below it. ``screw`` is SE(3)
#: math alone (pinocchio, nothing of cvfd's but its errors): the bottom, which the HAL's
#: pose conversions use too.
LAYERS = ["daemon", "calibration", "perception", "planning", "skill", "hal", "screw"]
PIPELINE = {"screw", "skill", "planning", "perception", "calibration", "daemon"}
SIM = Path(__file__).resolve().parents[1] / "sim_backend"
#: What the simulator may not import: anything above the HAL and the pipeline (the
#: daemon, the wiring of the cells, the bench, the entry points).
ABOVE_THE_PIPELINE = {"daemon", "cells", "experiment", "cli", "daemon_cli", "calibrate_cli", "sim_run", "bench",
                      "bench_perception", "bench_soak", "plots", "doctor", "config"}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def _files(layer: str):
    return sorted((ROOT / layer).rglob("*.py")) if (ROOT / layer).is_dir() else []


@pytest.mark.parametrize("layer", LAYERS)
def test_layers_import_downwards_only(layer):
    above = set(LAYERS[: LAYERS.index(layer)])
    for f in _files(layer):
        for name in _imports(f):
            parts = name.split(".")
            if parts[0] == "cvfd" and len(parts) > 1:
                assert parts[1] not in above, f"{f.relative_to(ROOT.parent)} imports {name} from a layer above"
                assert parts[1] not in {"cli", "config", "sim_run", "bench", "plots"}, f"{f} imports entry point {name}"


@pytest.mark.parametrize("layer", sorted(PIPELINE | {"hal"}))
def test_pipeline_and_hal_never_import_the_simulator(layer):
    for f in _files(layer):
        assert not any(n.split(".")[0] == "sim_backend" for n in _imports(f)), f"{f} imports sim_backend"


def test_the_simulator_imports_nothing_above_the_pipeline():
    files = sorted(SIM.rglob("*.py"))
    assert files
    for f in files:
        for name in _imports(f):
            parts = name.split(".")
            if parts[0] == "cvfd" and len(parts) > 1:
                assert parts[1] not in ABOVE_THE_PIPELINE, f"{f.relative_to(SIM.parent)} imports {name}"
