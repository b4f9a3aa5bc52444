"""The package works installed from a wheel, outside the checkout: the wheel holds every
module and the bundled data, and from another directory `tt1d check-config` (the
embedded default) and `tt1d hil --time-scale 3` exit 0."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


SOURCES = ("pyproject.toml", "README.md", "firmware_py", "drivers", "hil_sim", "config")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """A wheel built from a copy of the sources (the build leaves the checkout alone)."""
    src, out = tmp_path_factory.mktemp("src"), tmp_path_factory.mktemp("wheel")
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in SOURCES:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, ignore=ignore)
        else:
            shutil.copy2(ROOT / name, src / name)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                    "--quiet", "--wheel-dir", str(out), str(src)],
                   check=True, timeout=300, cwd=out)
    (whl,) = out.glob("tt1d-*.whl")
    return whl


def test_the_wheel_holds_every_module_and_the_bundled_data(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    sources = {str(p.relative_to(ROOT)) for pkg in ("firmware_py", "drivers", "hil_sim")
               for p in (ROOT / pkg).rglob("*.py")}
    assert sources - names == set()
    data = {f"firmware_py/data/{p.relative_to(ROOT / 'config')}"
            for p in (ROOT / "config").rglob("*") if p.is_file() and "__pycache__" not in p.parts}
    assert data - names == set()


@pytest.mark.hil
def test_installed_wheel_runs_outside_the_checkout(wheel, tmp_path):
    venv = tmp_path / "venv"
    # dependencies come from this interpreter's site-packages: the test checks the
    # package, not PyPI; tt1d itself must come from the wheel (asserted below)
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)],
                   check=True, timeout=120)
    py = venv / "bin" / "python"
    subprocess.run([str(py), "-m", "pip", "install", "--quiet", "--no-deps",
                    "--disable-pip-version-check", str(wheel)], check=True, timeout=300)
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    where = subprocess.run([str(py), "-c", "import firmware_py, firmware_py.data, drivers, "
                            "hil_sim; print(firmware_py.__file__, firmware_py.data.__file__, "
                            "drivers.__file__, hil_sim.__file__)"],
                           cwd=work, env=env, capture_output=True, text=True, timeout=60,
                           check=True)
    paths = where.stdout.split()
    assert len(paths) == 4 and all(p.startswith(str(venv)) for p in paths), where.stdout
    tt1d = str(venv / "bin" / "tt1d")
    check = subprocess.run([tt1d, "check-config"], cwd=work, env=env, capture_output=True,
                           text=True, timeout=120)
    assert check.returncode == 0, check.stderr
    assert "OK" in check.stdout
    hil = subprocess.run([tt1d, "hil", "--time-scale", "3", "--run-root", str(work / "runs")],
                         cwd=work, env=env, capture_output=True, text=True, timeout=600)
    assert hil.returncode == 0, hil.stdout + hil.stderr[-3000:]
    assert "SUCCESS" in hil.stdout
