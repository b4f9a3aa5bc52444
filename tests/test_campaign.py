"""`tt1d campaign` on a local Dask cluster (worker processes on this machine): the output
directory (results.parquet, summary.json, figures), resume, --force, failures listed with
exit code 1, each run bit for bit the run of `tt1d simulate`; a loopback Dask cluster
(`dask scheduler` and `dask worker` processes on 127.0.0.1) giving the same rows; the
failures of single runs (exception, wall-time limit) without a cluster; the bench.

The campaigns are room scale (about 1 s per run), two worker processes at most.
"""

from __future__ import annotations

import json
import math
import os
import re
import runpy
import signal
import subprocess
import time
from pathlib import Path

import pytest
import yaml

from firmware_py.app import wiring
from firmware_py.app.campaign import execute
from firmware_py.app.campaign.engine import dask_client
from firmware_py.app.campaign.reproduce import simulate_argv
from firmware_py.app.campaign.spec import validate_spec
from firmware_py.app.campaign.store import read_results
from firmware_py.app.cli import main
from firmware_py.app.usage import UsageError
from firmware_py.core.control import HomingController

ROOT = Path(__file__).resolve().parents[1]
ISSUE_COLUMNS = ("x0", "z0", "phi0_deg", "noise_deg", "outlier_ratio", "landmarks", "seed",
                 "done", "success", "position_error_m", "heading_error_deg", "duration_s",
                 "wall_s", "failure")
SMALL = {"name": "small", "scale": "room", "tensor": "bearings", "seeds": 2,
         "poses": {"list": [[-0.55, -1.35, -35.0], [0.8, -1.1, 25.0], [-1.2, -0.6, 80.0]]}}
#: Every run ends in the bootstrap after 2 simulated s: not done, a failure.
SHORT = {"name": "short", "scale": "room", "duration_s": 2.0,
         "poses": {"list": [[0.8, -1.1, 25.0], [-1.2, -0.6, 80.0]]}}


def write_spec(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return path


def campaign(capsys, *argv) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of `tt1d campaign ARGV` in this process."""
    code = main(["campaign", *map(str, argv)])
    out = capsys.readouterr()
    return code, out.out, out.err


def stop_group(p: subprocess.Popen) -> None:
    """SIGTERM the process group of ``p`` (its own session), SIGKILL after 20 s."""
    try:
        os.killpg(p.pid, signal.SIGTERM)
        p.wait(timeout=20)
    except ProcessLookupError:
        return
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(timeout=10)


def comparable(rows: list[dict]) -> list[dict]:
    """Rows without the wall time (the only column that differs between executions)."""
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    """SMALL on a local cluster of two worker processes: (dir, exit code, summary)."""
    tmp = tmp_path_factory.mktemp("campaign")
    spec = write_spec(tmp / "small.yaml", SMALL)
    code = main(["campaign", str(spec), "--out", str(tmp / "out"), "--workers", "2",
                 "--json"])
    return tmp / "out", code, spec


def test_small_campaign_on_the_local_cluster(local_run, capsys):
    out, code, _ = local_run
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs_total"] == summary["runs_executed"] == 6
    assert summary["workers"] == 2 and summary["interrupted"] is None
    rows = read_results(out / "results.parquet")
    assert len(rows) == 6 and [r["run"] for r in rows] == list(range(6))
    assert set(ISSUE_COLUMNS) <= set(rows[0])
    assert [(r["x0"], r["seed"]) for r in rows[:3]] == [(-0.55, 0), (-0.55, 1), (0.8, 0)]
    for r in rows:
        assert r["done"] is True and r["final_phase"] == "done", r
        assert (r["failure"] is None) == r["success"]
        assert math.isfinite(r["position_error_m"]) and r["wall_s"] > 0
        assert r["position_error_m"] < 0.10                    # room scale ends near
    ok = sum(r["success"] for r in rows)
    assert summary["runs_succeeded"] == ok and code == (0 if ok == 6 else 1)
    (g,) = summary["groups"]
    assert (g["noise_deg"], g["outlier_ratio"], g["landmarks"], g["runs"]) == (0.2, 0.2, 60, 6)
    errors = sorted(r["position_error_m"] for r in rows)
    assert g["position_error_m"]["max"] == errors[-1]
    assert g["position_error_m"]["median"] == pytest.approx((errors[2] + errors[3]) / 2)
    assert g["success_rate"] == ok / 6
    for name in ("catchment.png", "errors.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(list((out / "runs").glob("*.json"))) == 6
    assert (out / "spec.yaml").exists() and (out / "simulate.yaml").exists()


def test_the_same_command_again_runs_nothing(local_run, capsys):
    out, code, spec = local_run
    before = read_results(out / "results.parquet")
    again, text, _ = campaign(capsys, spec, "--out", out)
    assert again == code
    assert "6/6 runs finished, 0 executed" in text
    assert "noise 0.2 deg, wrong matches 20 %, 60 landmarks: " in text
    assert json.loads((out / "summary.json").read_text())["runs_executed"] == 0
    assert read_results(out / "results.parquet") == before       # wall_s included


def test_each_run_is_the_run_of_tt1d_simulate(local_run, capsys):
    out, _, _ = local_run
    for row in read_results(out / "results.parquet")[:2]:
        code = main(simulate_argv(row, out / "simulate.yaml") + ["--json"])
        d = json.loads(capsys.readouterr().out)
        assert (d["final"]["x"], d["final"]["z"], d["final"]["phi_deg"]) == (
            row["final_x"], row["final_z"], row["final_phi_deg"])
        assert (d["position_error_m"], d["duration_s"], d["switch_time"], d["done"]) == (
            row["position_error_m"], row["duration_s"], row["switch_time_s"], row["done"])
        assert code == (0 if row["success"] else 1)


def test_failed_runs_are_listed_and_a_changed_spec_needs_force(tmp_path, capsys):
    spec = write_spec(tmp_path / "short.yaml", SHORT)
    out = tmp_path / "out"
    code, text, _ = campaign(capsys, spec, "--out", out, "--workers", "1")
    assert code == 1
    assert "failed runs (2):" in text and "2/2 runs finished" in text
    assert re.search(r"run 1 \(-1\.2, -0\.6, 80 deg\) seed 0, noise 0\.2 deg.*: "
                     r"bootstrap: not done after 2\.\d s", text), text
    assert f"tt1d simulate --config {out / 'simulate.yaml'} --initial=" in text
    rows = read_results(out / "results.parquet")
    assert all(not r["done"] and not r["success"] and r["final_phase"] == "bootstrap"
               and re.match(r"bootstrap: not done after 2\.\d s", r["failure"]) for r in rows)

    wider = write_spec(tmp_path / "wider.yaml", {**SHORT, "seeds": [0, 1]})
    code, _, err = campaign(capsys, wider, "--out", out, "--workers", "1")
    assert code == 2 and "holds a different campaign" in err and "changed: seeds" in err
    assert read_results(out / "results.parquet") == rows
    code, _, _ = campaign(capsys, wider, "--out", out, "--workers", "1", "--force", "--json")
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["runs_total"], summary["runs_executed"], code) == (4, 2, 1)
    new = read_results(out / "results.parquet")
    assert [r["seed"] for r in new] == [0, 1, 0, 1]
    assert [new[0]["wall_s"], new[2]["wall_s"]] == [r["wall_s"] for r in rows]   # kept


@pytest.mark.hil
def test_a_loopback_dask_cluster_gives_the_rows_of_the_local_run(local_run, tmp_path,
                                                                 capsys):
    """`dask scheduler` + `dask worker` processes on 127.0.0.1, no dashboard."""
    out, code, spec = local_run
    address_file = tmp_path / "scheduler.json"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    procs = [subprocess.Popen(
        ["dask", "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
         "--scheduler-file", str(address_file), "--idle-timeout", "120"],
        cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        start_new_session=True)]
    try:
        deadline = time.monotonic() + 30.0
        while not address_file.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        address = json.loads(address_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        procs.append(subprocess.Popen(
            ["dask", "worker", "--scheduler-file", str(address_file), "--host", "127.0.0.1",
             "--nworkers", "2", "--nthreads", "1", "--no-dashboard", "--death-timeout", "60"],
            cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
            start_new_session=True))
        remote_code, _, _ = campaign(capsys, spec, "--out", tmp_path / "remote", "--scheduler",
                                  address, "--json")
    finally:
        for p in reversed(procs):
            stop_group(p)
    summary = json.loads((tmp_path / "remote" / "summary.json").read_text())
    assert summary["runs_executed"] == 6 and summary["workers"] == 2
    assert remote_code == code
    assert comparable(read_results(tmp_path / "remote" / "results.parquet")) == comparable(
        read_results(out / "results.parquet"))


def test_an_unreachable_scheduler_is_a_usage_error(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("firmware_py.app.campaign.engine.CONNECT_TIMEOUT_S", 1.0)
    with (pytest.raises(UsageError, match="cannot reach the Dask scheduler"),
          dask_client("tcp://127.0.0.1:9", None)):
        pass
    spec = write_spec(tmp_path / "s.yaml", SHORT)
    code, _, err = campaign(capsys, spec, "--out", tmp_path / "o", "--scheduler",
                            "tcp://127.0.0.1:9")
    assert code == 2 and "cannot reach" in err


# ----------------------------------------------------------------------------- single runs
def _run(spec: dict, clock=time.monotonic, **params) -> dict:
    s = validate_spec(spec)
    p = {"x0": 0.8, "z0": -1.1, "phi0_deg": 25.0, "noise_deg": 0.2, "outlier_ratio": 0.2,
         "landmarks": 60, "dropout_ratio": 0.0, "seed": 0, **params}
    return execute.run_task(s.settings(), p, "k", clock=clock)


def test_a_run_past_its_wall_time_limit_is_a_failed_run():
    ticks = iter(range(10**6))

    def clock():            # one wall second per cycle: the limit passes after 20 cycles
        return float(next(ticks))

    row = _run({**SHORT, "timeout_s": 20}, clock=clock)
    assert not row["success"] and not row["done"] and row["final_phase"] == "bootstrap"
    # 20 cycles of the room preset's 30 Hz loop (arming included), then one to stop
    assert re.fullmatch(r"bootstrap: wall-time limit 20 s reached at t=0\.7 s \(simulated\)",
                        row["failure"]), row["failure"]
    assert math.isnan(row["position_error_m"]) and row["wall_s"] > 20


def test_an_exception_in_a_run_is_a_failed_run(monkeypatch):
    row = _run(SHORT, landmarks=0)
    assert row["failure"].startswith("start: ConfigError: ") and not row["success"]
    assert "transport.world.landmarks" in row["failure"]

    def broken(*args, **kwargs):
        raise ZeroDivisionError("boom")

    monkeypatch.setattr(execute, "simulate", broken)
    row = _run(SHORT)
    assert row["failure"] == "start: ZeroDivisionError: boom" and not row["success"]
    assert row["key"] == "k" and row["x0"] == 0.8


def test_a_controller_that_raises_is_a_fault_of_the_run(monkeypatch):
    """The supervisor catches the controller's exception: the loop faults (zero sent)
    and the campaign records the fault with its phase."""
    class Breaks(HomingController):
        def step(self, t, estimate):
            if t >= 1.0:
                raise ZeroDivisionError("boom")
            return super().step(t, estimate)

    monkeypatch.setattr(wiring, "HomingController", Breaks)
    row = _run({**SHORT, "duration_s": 5.0})
    assert not row["success"] and not row["done"] and row["final_phase"] == "bootstrap"
    assert "controller exception: ZeroDivisionError: boom" in row["failure"], row["failure"]


def test_a_run_stuck_in_the_bootstrap_says_why():
    row = _run({**SHORT, "duration_s": 3.0, "controller": {"bootstrap_max_duration": 1.0}})
    assert not row["done"] and row["final_phase"] == "bootstrap"
    assert re.fullmatch(r"bootstrap: no trustworthy estimate after 1\.0 s / 0\.\d\d m "
                        r"travelled \(bounds 1 s, 0\.\d+ m\)", row["failure"]), row["failure"]
    # arming first (3 polls and 10 frames of the room preset's 30 Hz loop), then 1 s
    assert row["duration_s"] == pytest.approx(13 / 30.0 + 1.0, abs=0.2)


def test_a_run_done_outside_the_tolerances_says_by_how_much():
    row = _run({**SHORT, "duration_s": 80.0, "success": {"position_m": 1e-6,
                                                         "heading_deg": 1e-6}})
    assert row["done"] and not row["success"]
    assert re.fullmatch(r"done: position error 0\.\d{3} m \(\|x\| 0\.\d{3}, \|z\| 0\.\d{3}\) "
                        r"over 1e-06 m, heading error \d\.\d{3} deg over 1e-06 deg",
                        row["failure"]), row["failure"]


def test_the_bench_runs_on_the_campaign_engine(tmp_path, capsys):
    bench = runpy.run_path(str(ROOT / "bench" / "homing_noise.py"))
    assert bench["main"](["--scale", "room", "--seeds", "1", "--workers", "1", "--duration",
                          "2", "--out", str(tmp_path / "bench"), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    (level,) = d["levels"].values()
    assert level["summary"]["runs"] == 4 and level["summary"]["within"] == 0
    assert level["summary"]["pass"] is False
    assert all(r["failure"].startswith("bootstrap: not done") for r in level["runs"])
    assert (tmp_path / "bench" / "campaign" / "results.parquet").exists()


def test_a_grid_gets_a_success_map_per_heading(tmp_path):
    from firmware_py.app.campaign.figures import write_figures
    from firmware_py.app.campaign.spec import expand

    s = validate_spec({**SHORT, "seeds": 2, "noise_deg": [0.2, 0.5], "poses": {
        "grid": {"x": [-1, 1, 3], "z": [-1, 1, 3], "phi_deg": [-90, 90, 2]}}})
    rows = [{**r.as_dict(), "run": i, "success": i % 3 != 0, "position_error_m": 0.01 * (i + 1),
             "heading_error_deg": math.nan if i % 5 == 0 else 0.1}
            for i, r in enumerate(expand(s))]
    paths = write_figures(tmp_path, s, rows)
    assert [p.name for p in paths] == ["catchment.png", "errors.png", "success_phi_-090.png",
                                       "success_phi_+090.png"]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in paths)
