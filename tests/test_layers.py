"""The house rules on imports (README, "Layout"): the folder tree is the layer diagram,
layers point down only, nothing imports in a circle, and no pipeline layer sees the
simulator (its ground truth stays with the judge)."""

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ROOT = REPO / "cvfd"
SIM = REPO / "sim_backend"
#: Top to bottom: a package (or top-level module) of cvfd may import itself and what is
#: below it. The entry points, the bench and the wiring of the cells sit above the
#: daemon; the bus below it (the monitor and the conveyor use it without the daemon);
#: the cell's description (panel spec, furniture) and SE(3) math at the bottom, with the
#: errors, the typed-config helpers and the log setup that every layer may use.
LAYERS = [
    "__main__",
    "cli",
    "bench",
    "web",
    "watch",
    "wiring",
    "config",
    "daemon",
    "bus",
    "calibration",
    "perception",
    "planning",
    "skill",
    "hal",
    "cell",
    "screw",
    "logs",
    "typed_config",
    "errors",
    "__init__",
]
#: The layers whose code runs in the pipeline: none may import the simulator.
NO_SIMULATOR = set(LAYERS[LAYERS.index("config") :])
#: What the simulator may import of cvfd: the pipeline below the daemon, the cell's
#: description, the HAL's types and the errors (never the daemon, the bus, the wiring,
#: the bench or the entry points).
SIM_MAY_IMPORT = set(LAYERS[LAYERS.index("calibration") :])


def _module(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """Every module ``path`` imports, at the top, inside functions and under
    TYPE_CHECKING alike (``from a import b`` counts as ``a`` and ``a.b``)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def _layer(module: str) -> str:
    """``cvfd.daemon.store`` -> ``daemon``; ``cvfd`` -> ``__init__``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _graph() -> dict[str, set[str]]:
    """Module -> the modules of cvfd and sim_backend it imports."""
    files = {_module(p): p for root in (ROOT, SIM) for p in root.rglob("*.py")}
    return {m: {n for n in _imports(p) if n in files and n != m} for m, p in files.items()}


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    """Every import of cvfd's that runs up :data:`LAYERS`, as text."""
    found = []
    for m, targets in graph.items():
        if not m.startswith("cvfd"):
            continue
        for n in targets:
            if n.startswith("cvfd") and LAYERS.index(_layer(n)) < LAYERS.index(_layer(m)):
                found.append(f"{m} ({_layer(m)}) imports {n} ({_layer(n)}), a layer above it")
    return sorted(found)


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


def test_every_package_and_module_of_cvfd_has_a_layer():
    names = {
        p.name if p.is_dir() else p.stem
        for p in ROOT.iterdir()
        if p.suffix == ".py" or (p.is_dir() and (p / "__init__.py").exists())
    }
    assert names - set(LAYERS) == set(), "add the new package to LAYERS (and to the README's layout)"


def test_layers_import_downwards_only():
    assert upward_imports(_graph()) == []


def test_no_module_imports_in_a_circle():
    assert import_cycles(_graph()) == []


@pytest.mark.parametrize("layer", sorted(NO_SIMULATOR))
def test_the_pipeline_never_imports_the_simulator(layer):
    for m, targets in _graph().items():
        if m.startswith("cvfd") and _layer(m) == layer:
            assert not any(n.startswith("sim_backend") for n in targets), f"{m} imports sim_backend"


def test_the_simulator_imports_nothing_above_the_pipeline():
    graph = _graph()
    sim = [m for m in graph if m.startswith("sim_backend")]
    assert sim
    for m in sim:
        for n in graph[m]:
            if n.startswith("cvfd"):
                assert _layer(n) in SIM_MAY_IMPORT, f"{m} imports {n} ({_layer(n)})"


def test_the_rules_see_a_forbidden_import(tmp_path):
    """The checks above are not vacuous: an upward import and a circle are found."""
    graph = _graph()
    graph["cvfd.planning.planner"] = graph["cvfd.planning.planner"] | {"cvfd.daemon.store"}
    assert any("cvfd.planning.planner (planning) imports cvfd.daemon.store" in s for s in upward_imports(graph))
    graph["cvfd.daemon.store"] = graph["cvfd.daemon.store"] | {"cvfd.daemon.workstation"}
    assert any({"cvfd.daemon.store", "cvfd.daemon.workstation"} <= set(c) for c in import_cycles(graph))


#: The largest a source file may grow (lines): past it, split it by concern.
MAX_LINES = 600


def test_no_source_file_is_a_big_room():
    big = {
        str(p.relative_to(REPO)): n
        for root in (ROOT, SIM)
        for p in root.rglob("*.py")
        if (n := len(p.read_text().splitlines())) >= MAX_LINES
    }
    assert big == {}, f"split these by concern (at most {MAX_LINES - 1} lines each)"
