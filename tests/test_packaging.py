"""The package works installed from a wheel, outside the checkout: the wheel holds every
module and the bundled data, and from another directory `tt1d check-config` (the
embedded default) and `tt1d hil --time-scale 3` exit 0, from the system interpreter or
from inside a virtual environment (docs/testing.md)."""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
import sysconfig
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


def running_site_dirs() -> list[str]:
    """The site directories of the interpreter running the suite: a venv's own
    site-packages when the suite runs inside one (plus the base's, if that venv was made
    with --system-site-packages), else the system's; the user site if it is enabled."""
    dirs = [*site.getsitepackages(), *(sysconfig.get_paths()[k] for k in ("purelib", "platlib"))]
    if site.ENABLE_USER_SITE:
        dirs.append(site.getusersitepackages())
    return [d for d in dict.fromkeys(dirs) if Path(d).is_dir() and Path(d).resolve() != ROOT]


@pytest.mark.hil
def test_installed_wheel_runs_outside_the_checkout(wheel, tmp_path):
    venv = tmp_path / "venv"
    # A venv of its own (no --system-site-packages: made from inside a venv, that would
    # give the base interpreter's packages, not the ones the suite runs with) into which
    # the wheel goes; the dependencies come from the running interpreter's site
    # directories, which a .pth written after the install appends to sys.path as plain
    # entries (their own .pth files, such as an editable tt1d's finder, are not run). The
    # test checks the package, not PyPI; tt1d itself must come from the wheel.
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120, env=env)
    py = venv / "bin" / "python"
    subprocess.run([str(py), "-m", "pip", "install", "--quiet", "--no-deps",
                    "--disable-pip-version-check", str(wheel)], check=True, timeout=300,
                   env=env)
    purelib = subprocess.run([str(py), "-c", "import sysconfig; "
                              "print(sysconfig.get_paths()['purelib'])"], env=env,
                             capture_output=True, text=True, check=True, timeout=60)
    dependencies = running_site_dirs()
    Path(purelib.stdout.strip(), "_tt1d_test_dependencies.pth").write_text(
        "".join(f"{d}\n" for d in dependencies))
    work = tmp_path / "elsewhere"
    work.mkdir()
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    where = subprocess.run([str(py), "-c", "import json, sys, firmware_py, firmware_py.data, "
                            "drivers, hil_sim; print(json.dumps({'files': [m.__file__ for m in "
                            "(firmware_py, firmware_py.data, drivers, hil_sim)], 'path': "
                            "sys.path, 'finders': [repr(f) for f in sys.meta_path]}))"],
                           cwd=work, env=env, capture_output=True, text=True, timeout=60,
                           check=True)
    found = json.loads(where.stdout)
    assert len(found["files"]) == 4, where.stdout
    assert all(p.startswith(str(venv)) for p in found["files"]), where.stdout
    # the checkout is not on the path, and no editable install's finder leads back to it
    assert not any(p and Path(p).resolve() == ROOT for p in found["path"]), found["path"]
    assert not any("editable" in f.lower() for f in found["finders"]), found["finders"]
    assert set(dependencies) <= set(found["path"]), (dependencies, found["path"])
    tt1d = str(venv / "bin" / "tt1d")
    check = subprocess.run([tt1d, "check-config"], cwd=work, env=env, capture_output=True,
                           text=True, timeout=120)
    assert check.returncode == 0, check.stderr
    assert "OK" in check.stdout
    hil = subprocess.run([tt1d, "hil", "--time-scale", "3", "--run-root", str(work / "runs")],
                         cwd=work, env=env, capture_output=True, text=True, timeout=600)
    assert hil.returncode == 0, hil.stdout + hil.stderr[-3000:]
    assert "SUCCESS" in hil.stdout
