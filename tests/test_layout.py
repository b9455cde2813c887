"""The source tree's shape: imports run one way, no circles, small modules, small configs.

Read from the source files themselves (``ast``), every import counted,
including those inside functions and under ``TYPE_CHECKING``: a circle a
reader must follow is a circle even when Python resolves it lazily.
"""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import pytest
from periscope.engine.localize import SearchSchedule

ROOT = Path(__file__).resolve().parents[1]

#: Where each package's sources live (as pyproject.toml maps them).
SOURCES = {
    "periscope.engine": ROOT / "engine",
    "periscope.server": ROOT / "server",
    "periscope.client": ROOT / "client",
    "periscope.cli": ROOT / "src" / "periscope" / "cli",
}

#: Layers of the engine, lowest first: a module imports only from its own layer or below.
LAYERS = [
    {"errors", "arrays", "progress"},
    {"model"},
    {"capture"},
    {"inverse"},
    {"calibrate"},
    {"localize"},
    {"pipeline", "report"},
    {"distributed"},
    {"sim"},
    {"bench"},
]


def _modules() -> dict[str, Path]:
    out = {}
    for package, folder in SOURCES.items():
        for path in folder.rglob("*.py"):
            parts = path.relative_to(folder).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join([package, *parts])] = path
    return out


MODULES = _modules()


def _imports(path: Path) -> set[str]:
    """The periscope modules ``path`` imports (``from X import y``: X, or X.y if a module)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for alias in node.names:
                name = f"{node.module}.{alias.name}"
                found.add(name if name in MODULES else node.module)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
    return {m for m in found if m.startswith("periscope.")}


GRAPH = {m: _imports(p) & set(MODULES) for m, p in MODULES.items()}


def _layer(module: str) -> int | None:
    parts = module.split(".")
    if parts[:2] != ["periscope", "engine"] or len(parts) < 3:
        return None
    return next(i for i, names in enumerate(LAYERS) if parts[2] in names)


def test_every_engine_module_has_a_layer() -> None:
    for m in MODULES:
        if m.startswith("periscope.engine.") and m != "periscope.engine":
            assert _layer(m) is not None, m


def test_engine_imports_run_downwards() -> None:
    """A module of the engine imports only modules of its own layer or a lower one."""
    wrong = [
        f"{m} (layer {_layer(m)}) imports {d} (layer {_layer(d)})"
        for m, deps in GRAPH.items()
        if (lm := _layer(m)) is not None
        for d in deps
        if (ld := _layer(d)) is not None and ld > lm
    ]
    assert not wrong, "\n".join(wrong)


def test_engine_knows_nothing_of_the_service_and_the_client_nothing_of_either() -> None:
    for m, deps in GRAPH.items():
        if m.startswith("periscope.engine"):
            assert not any(d.startswith(("periscope.server", "periscope.client")) for d in deps), m
        if m.startswith("periscope.client"):
            assert not any(d.startswith(("periscope.engine", "periscope.server")) for d in deps), m


def test_no_import_circles() -> None:
    """Depth-first search of the module graph (package ``__init__`` re-exports aside)."""
    graph = {m: {d for d in deps if d != m} for m, deps in GRAPH.items()}
    # a package's __init__ re-exporting its own modules is not a circle
    for m in graph:
        if MODULES[m].name == "__init__.py":
            graph[m] = {d for d in graph[m] if not d.startswith(m + ".")}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                cycle = stack[stack.index(d) :] + [d]
                pytest.fail("import circle: " + " -> ".join(cycle))
            if d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_no_module_over_600_lines() -> None:
    long = {m: n for m, p in MODULES.items() if (n := len(p.read_text().splitlines())) > 600}
    assert not long, long


def test_each_stage_config_has_at_most_15_fields() -> None:
    schedule = SearchSchedule()
    for f in dataclasses.fields(schedule):
        config = getattr(schedule, f.name)
        if dataclasses.is_dataclass(config):
            assert dataclasses.fields(config), f.name
            assert len(dataclasses.fields(config)) <= 15, f.name
            assert type(config).__dataclass_params__.frozen, f.name  # type: ignore[attr-defined]
    assert len(dataclasses.fields(schedule)) <= 15


def test_public_names_import_from_the_engine_and_load_lazily() -> None:
    """``periscope.engine.run_job`` and the other public names work; importing the
    package alone loads no OpenCL (the service's API process imports it)."""
    import subprocess
    import sys

    code = (
        "import sys, periscope.engine as e; assert 'pyopencl' not in sys.modules; "
        "[getattr(e, n) for n in e.__all__]; assert 'pyopencl' in sys.modules; "
        "from periscope.engine import run_job, TransportModel, load_capture; print('ok')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
    import periscope.engine as engine

    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = engine.nope  # type: ignore[attr-defined]
