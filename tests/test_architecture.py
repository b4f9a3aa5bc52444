"""The layout holds: the robot side of the configuration loads no simulator code, OpenCV
or matplotlib; data comes from the package, not from the checkout."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Simulator code that reading a configuration must never load; hil_sim's section
# schemas (world, sensor, plant, render_config) are light and allowed.
SIMULATOR_CODE = ("hil_sim.render", "hil_sim.offline", "hil_sim.can_node",
                  "hil_sim.mavlink_vehicle", "hil_sim.socketcand_server", "hil_sim.scenario",
                  "hil_sim.odrive_axis", "hil_sim.truth_udp")
HEAVY = ("cv2", "matplotlib")


def _modules_after(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", code + "\nimport sys, json\n"
                          "print(json.dumps(sorted(sys.modules)))"],
                         capture_output=True, text=True, timeout=60, cwd=ROOT, check=True)
    return set(json.loads(out.stdout.splitlines()[-1]))


def _loaded(modules: set[str], names) -> list[str]:
    return sorted(m for m in modules if any(m == n or m.startswith(n + ".") for n in names))


def test_runtime_and_core_load_no_simulator_opencv_or_matplotlib():
    mods = _modules_after("import firmware_py.runtime.loop, firmware_py.runtime.supervisor, "
                          "firmware_py.runtime.records, firmware_py.core.estimator, "
                          "firmware_py.core.control")
    assert _loaded(mods, ("hil_sim", "drivers.odrive_can", "drivers.mavlink_rover",
                          "drivers.camera") + HEAVY) == []


def test_reading_a_field_configuration_loads_no_simulator_code_opencv_or_matplotlib():
    mods = _modules_after("from firmware_py.app.config import load_config\n"
                          f"load_config({str(ROOT / 'config' / 'field-can.yaml')!r})\n"
                          "load_config(None)")
    assert _loaded(mods, SIMULATOR_CODE + HEAVY) == []
    assert "firmware_py.app.wiring" not in mods


def test_no_module_finds_data_relative_to_its_source_file():
    """Bundled data is read with importlib.resources (`firmware_py.data.data_file`)."""
    offenders = []
    for pkg in ("firmware_py", "drivers", "hil_sim"):
        for path in (ROOT / pkg).rglob("*.py"):
            text = path.read_text(encoding="utf-8")
            if "__file__" in text and "config" in text:
                offenders.append(str(path.relative_to(ROOT)))
    assert offenders == []


def test_bundled_data_is_package_data():
    from firmware_py.data import data_file

    names = {f.name for f in data_file().iterdir()}
    assert {"default.yaml", "hil-can.yaml", "hil-mavlink.yaml", "field-can.yaml",
            "field-mavlink.yaml", "odrive-cansimple.dbc", "tt1d.service"} <= names
    assert data_file("scenarios", "room.yaml").is_file()
