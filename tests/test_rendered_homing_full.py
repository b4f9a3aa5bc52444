"""One full rendered-camera homing across processes over CAN (issue 14's CI run).

`tt1d hil --camera rendered --transport can` in its own process: the firmware loop, the
renderer and the vision front end (on their own thread, `BackgroundBearingSource`) in
the `tt1d hil` process, `hil_sim.can_node` serving socketcand on 127.0.0.1 beside it.
The start pose, the controller's gains, the rate, the tolerances and the time scale are
those of the campaign ``config/campaigns/rendered-hil.yaml`` (through the campaign's own
`hil_run.scenario_data` / `controller_data`, with the run record switched on); the run
must end ``done`` with the simulator's true final pose within the campaign's 2 cm and
0.3 deg, read from the run record's ``hil.json``. About 40 s of wall time at the
campaign's scale 2 (the homing takes 70-90 simulated s); bounded by
``--max-wall-time`` and a subprocess timeout, its process group killed in teardown.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from firmware_py.app.campaign.hil_run import controller_data, scenario_data
from firmware_py.app.campaign.spec import expand, load_spec

pytestmark = pytest.mark.hil

ROOT = Path(__file__).resolve().parents[1]
POSE_INDEX = 2           # the campaign's third start pose (-0.93, -0.509, -5.33 deg)
MAX_WALL_S = 75.0        # the harness's e-stop (wall s); the subprocess gets 15 s more


def campaign_run(tmp: Path) -> tuple[Path, Path, dict, dict]:
    """(scenario file, controller config file, campaign settings, run axes) of the
    campaign's POSE_INDEX-th run, the run record on."""
    spec = load_spec("rendered-hil")
    settings = spec.settings()
    p = expand(spec)[POSE_INDEX].as_dict()
    scenario = {**scenario_data(settings, p), "name": "rendered-ci",
                "max_wall_time": MAX_WALL_S}
    config = controller_data(settings)
    config["logging"] = {**config["logging"], "record": True}
    sc_file, cfg_file = tmp / "scenario.yaml", tmp / "controller.yaml"
    sc_file.write_text(yaml.safe_dump(scenario), encoding="utf-8")
    cfg_file.write_text(yaml.safe_dump(config), encoding="utf-8")
    return sc_file, cfg_file, settings, p


def test_one_full_rendered_homing_over_can_ends_within_2_cm_and_0_3_deg(tmp_path):
    sc_file, cfg_file, settings, p = campaign_run(tmp_path)
    assert settings["hil"] == {"link": "can", "time_scale": settings["hil"]["time_scale"],
                               "camera": "rendered"}
    cmd = [sys.executable, "-m", "firmware_py.app.cli", "hil", "--json",
           "--scenario", str(sc_file), "--config", str(cfg_file),
           "--run-root", str(tmp_path / "runs")]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=MAX_WALL_S + 15.0)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate(timeout=10)
        raise AssertionError(f"tt1d hil did not finish; stderr:\n{err[-3000:]}") from None
    finally:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one JSON object on stdout: {out!r}\n{err[-3000:]}"
    printed = json.loads(lines[0])
    assert printed.get("run_dir"), (printed, err[-3000:])
    s = json.loads((Path(printed["run_dir"]) / "hil.json").read_text(encoding="utf-8"))
    detail = (f"{s.get('loop_result')} in {s.get('final_phase')}, fault {s.get('fault')}, "
              f"{s.get('position_error_m')} m, {s.get('heading_error_deg')} deg, "
              f"wall {s.get('wall_time_s')} s; transitions {s.get('transitions')}")
    # the campaign's start, the images' bearings, the true final pose of the simulator
    assert s["scenario"]["initial"] == pytest.approx([p["x0"], p["z0"], p["phi0_deg"]])
    assert s["camera"]["kind"] == "rendered" and s["camera"]["status_counts"].get("ok", 0) > 50
    assert s["simulator"]["final"]["counters"].get("tx_bearing_frames", 0) == 0
    assert s["truth_source"] == "simulator final report"
    assert s["loop_result"] == "done", detail
    sim = settings["simulation"]
    assert s["position_error_m"] <= sim["success_position_m"], detail
    assert abs(s["heading_error_deg"]) <= sim["success_heading_deg"], detail
    assert proc.returncode == 0, detail
