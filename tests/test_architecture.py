"""The layout holds: the robot side of the configuration loads no simulator code, OpenCV
or matplotlib; data comes from the package, not from the checkout."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

HEAVY = ("cv2", "matplotlib", "can", "cantools", "pymavlink")


def _modules_after(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", code + "\nimport sys, json\n"
                          "print(json.dumps(sorted(sys.modules)))"],
                         capture_output=True, text=True, timeout=60, cwd=ROOT, check=True)
    return set(json.loads(out.stdout.splitlines()[-1]))


def _loaded(modules: set[str], names) -> list[str]:
    return sorted(m for m in modules if any(m == n or m.startswith(n + ".") for n in names))


def test_runtime_and_core_load_no_driver_simulator_or_heavy_library():
    mods = _modules_after("import firmware_py.runtime.loop, firmware_py.runtime.supervisor, "
                          "firmware_py.runtime.records, firmware_py.core.estimator, "
                          "firmware_py.core.control")
    assert _loaded(mods, ("hil_sim", "firmware_py.vision", "firmware_py.app") + HEAVY) == []
    assert _loaded(mods, ("drivers",)) == []


def package_imports(package: str) -> dict[str, set[str]]:
    """Each module of ``package`` (dotted, e.g. "firmware_py.runtime") -> the modules of the
    same package it imports anywhere in its source (``TYPE_CHECKING`` blocks and functions
    included: a cycle there is a cycle of the design too)."""
    directory = ROOT.joinpath(*package.split("."))
    names = {p.stem for p in directory.glob("*.py") if p.stem != "__init__"}
    graph: dict[str, set[str]] = {}
    for name in names:
        imported: set[str] = set()
        for node in ast.walk(ast.parse((directory / f"{name}.py").read_text("utf-8"))):
            if isinstance(node, ast.Import):
                imported |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = package if node.level else (node.module or "")
                if node.level and node.module:
                    base = f"{package}.{node.module}"
                imported.add(base)
                imported |= {f"{base}.{a.name}" for a in node.names}
        graph[name] = {m.split(".")[len(package.split("."))] for m in imported
                       if m.startswith(package + ".")} & (names - {name})
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The cycles a depth-first walk of ``graph`` meets (each as a closed path)."""
    cycles: list[list[str]] = []
    state: dict[str, str] = {}

    def visit(node: str, path: list[str]) -> None:
        state[node] = "open"
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                cycles.append(path[path.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    return cycles


def test_the_cycle_finder_finds_a_cycle():
    assert import_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [
        ["a", "b", "c", "a"]]
    assert import_cycles({"a": {"b"}, "b": set()}) == []


@pytest.mark.parametrize("package", ["firmware_py.runtime", "firmware_py.core"])
def test_no_module_of_the_runtime_or_the_core_imports_in_a_cycle(package):
    graph = package_imports(package)
    assert "records" in graph.get("loop", {"records"})   # the walk sees the imports
    assert sum(map(len, graph.values())) > 5
    assert import_cycles(graph) == []


def test_reading_a_configuration_loads_only_section_schemas():
    """`import firmware_py.app.config` and loading the field and embedded configurations
    load no simulator code, protocol library, OpenCV or matplotlib: of `hil_sim` and
    `drivers` only their light section modules (and the driver interfaces)."""
    mods = _modules_after("from firmware_py.app.config import load_config\n"
                          f"load_config({str(ROOT / 'config' / 'field-can.yaml')!r})\n"
                          f"load_config({str(ROOT / 'config' / 'field-mavlink.yaml')!r})\n"
                          "load_config(None)")
    assert _loaded(mods, HEAVY) == []
    assert _loaded(mods, ("hil_sim",)) == ["hil_sim", "hil_sim.config"]
    assert _loaded(mods, ("drivers",)) == ["drivers", "drivers.config"]
    assert _loaded(mods, ("firmware_py.vision",)) == [
        "firmware_py.vision", "firmware_py.vision.config"]


def test_tt1d_run_loads_no_renderer_opencv_matplotlib_or_other_command():
    mods = _modules_after("from firmware_py.app.cli import build_parser\n"
                          "build_parser(['run'])")
    assert _loaded(mods, ("cv2", "matplotlib", "hil_sim.render", "firmware_py.app.rendered",
                          "firmware_py.app.hil", "firmware_py.app.simulate",
                          "firmware_py.vision.frontend")) == []


def test_every_command_registers_its_own_name():
    from firmware_py.app.cli import COMMANDS, build_parser

    for name in COMMANDS:
        subparsers = build_parser([name])._subparsers._group_actions[0]
        assert list(subparsers.choices) == [name]


def test_no_module_finds_files_relative_to_its_source():
    """Bundled data is read with importlib.resources (`firmware_py.data.data_file`)."""
    offenders = [str(p.relative_to(ROOT)) for pkg in ("firmware_py", "drivers", "hil_sim")
                 for p in (ROOT / pkg).rglob("*.py") if "__file__" in p.read_text("utf-8")]
    assert offenders == []


def test_the_suite_runs_the_code_of_this_checkout():
    """The installed package (editable) is this checkout, data included."""
    import drivers
    import firmware_py
    import firmware_py.data
    import hil_sim

    for module in (firmware_py, firmware_py.data, drivers, hil_sim):
        assert Path(module.__file__).resolve().is_relative_to(ROOT), module.__file__


def test_bundled_data_is_package_data():
    from firmware_py.data import data_file

    names = {f.name for f in data_file().iterdir()}
    assert {"default.yaml", "hil-can.yaml", "hil-mavlink.yaml", "field-can.yaml",
            "field-mavlink.yaml", "odrive-cansimple.dbc", "tt1d.service"} <= names
    assert data_file("scenarios", "room.yaml").is_file()
