"""One closed loop: every simulated run (tt1d simulate, tt1d paper-table, campaign runs,
the benches) steps the controller through the firmware loop, never beside it."""

from __future__ import annotations

import ast
import inspect
import sys
import time
from pathlib import Path

import pytest

from firmware_py.app.campaign import execute
from firmware_py.app.campaign.spec import expand, load_spec
from firmware_py.app.cli import main
from firmware_py.core.control import HomingController

ROOT = Path(__file__).resolve().parents[1]
PRODUCT = ("firmware_py", "drivers", "hil_sim", "bench")


@pytest.fixture
def step_callers(monkeypatch):
    """The modules that call `HomingController.step` while the fixture is active."""
    callers: set[str] = set()
    real = HomingController.step

    def step(self, t, estimate):
        callers.add(sys._getframe(1).f_globals.get("__name__", "?"))
        return real(self, t, estimate)

    monkeypatch.setattr(HomingController, "step", step)
    return callers


def _only_the_runtime(callers: set[str]) -> None:
    assert callers, "the controller was never stepped"
    outside = sorted(m for m in callers if not m.startswith("firmware_py.runtime."))
    assert outside == [], f"stepped from outside firmware_py.runtime: {outside}"


def test_tt1d_simulate_steps_the_controller_only_in_the_runtime(step_callers, capsys):
    assert main(["simulate", "--initial=0,-3,0", "--tensor", "metric", "--json"]) == 0
    _only_the_runtime(step_callers)


def test_a_campaign_run_steps_the_controller_only_in_the_runtime(step_callers):
    spec = load_spec("ci-room")
    settings = spec.settings()
    run = expand(spec)[0]
    row = execute.run_task(settings, run.as_dict(), run.key(settings), time.monotonic)
    assert row["failure"] is None or row["done"] is not None
    _only_the_runtime(step_callers)


def test_the_paper_table_steps_the_controller_only_in_the_runtime(step_callers, monkeypatch):
    from firmware_py.app import paper_table
    monkeypatch.setattr(paper_table, "PAPER_POSES", paper_table.PAPER_POSES[2:3])
    monkeypatch.setattr(paper_table, "TABLE_I", {k: v[2:3] for k, v in
                                                 paper_table.TABLE_I.items()})
    rows, _ = paper_table.table()
    assert len(rows) == 2 and all(r["done"] for r in rows)
    _only_the_runtime(step_callers)


def _step_calls(tree: ast.AST) -> list[int]:
    """Lines of ``<something controller-like>.step(t, estimate)`` calls: two arguments on
    an object named like a controller (the plant's step takes three)."""
    out = []
    for node in ast.walk(tree):
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                and node.func.attr == "step" and len(node.args) + len(node.keywords) == 2):
            target = ast.unparse(node.func.value).lower()
            if any(word in target for word in ("controller", "ctl", "watched", "law")):
                out.append(node.lineno)
    return out


def test_no_product_module_outside_the_runtime_steps_a_controller():
    """Static: outside firmware_py/runtime (and the control law itself), no product or
    bench module calls a controller's step."""
    found = []
    for top in PRODUCT:
        for path in sorted((ROOT / top).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            if rel.startswith(("firmware_py/runtime/", "firmware_py/core/control.py",
                               "firmware_py/core/final_approach.py")):
                continue
            lines = _step_calls(ast.parse(path.read_text(encoding="utf-8")))
            found += [f"{rel}:{n}" for n in lines]
    assert found == []


def test_the_static_check_sees_a_controller_step():
    """The check above is not vacuous: it finds the loop's own call and a twin's."""
    from firmware_py.runtime import supervisor
    assert _step_calls(ast.parse(inspect.getsource(supervisor)))
    assert _step_calls(ast.parse("out = controller.step(t, est)\nplant.step(v, w, dt)\n")) == [1]
