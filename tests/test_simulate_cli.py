"""`tt1d simulate` and `tt1d paper-table` through their main path (firmware_py.app.cli.main),
headless: JSON output, plots, configuration files (the whole file acts: robot limits,
supervisor, loop), and bad input (exit code 2)."""

import csv
import json
import math

import pytest
import yaml

from firmware_py.app.cli import main
from firmware_py.data import data_file

QUICK = ["--initial=0,-3,0", "--rate", "20"]


def run_cli(capsys, argv):
    code = main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_simulate_json_metric(capsys):
    code, out, _ = run_cli(capsys, ["simulate", *QUICK, "--tensor", "metric", "--json"])
    d = json.loads(out)
    assert set(d["final"]) == {"x", "z", "phi_deg"}
    for key in ("switch_time", "success", "chattering", "phase_durations", "done"):
        assert key in d
    assert d["strategy"] == "aligned" and d["tensor"] == "metric" and d["rate_hz"] == 20.0
    assert d["done"] and code == (0 if d["success"] else 1)
    assert math.hypot(d["final"]["x"], d["final"]["z"]) < 0.1   # 3 m run ends near the target
    assert d["initial"] == {"x": 0.0, "z": -3.0, "phi_deg": 0.0}


def test_simulate_text_report_and_paper_strategy(capsys):
    code, out, _ = run_cli(capsys, ["simulate", "--initial=0,-10,0", "--strategy", "paper",
                                    "--phi1", "zero", "--rate", "50"])
    assert "final" in out and "switch time" in out and "chattering" in out
    assert "strategy     paper, phi1 zero" in out
    assert code in (0, 1)


def test_simulate_is_deterministic(capsys):
    argv = ["simulate", "--initial=1,-4,10", "--tensor", "bearings", "--rate", "10",
            "--duration", "4", "--seed", "3", "--json"]
    _, a, _ = run_cli(capsys, argv)
    _, b, _ = run_cli(capsys, argv)
    assert a == b
    d = json.loads(a)
    assert d["tensor"] == "bearings" and d["seed"] == 3 and d["duration_s"] <= 4.2


def test_simulate_plots(tmp_path, capsys):
    code, out, _ = run_cli(capsys, ["simulate", *QUICK, "--tensor", "bearings", "--duration",
                                    "3", "--plot", str(tmp_path / "fig"), "--json"])
    json.loads(out)
    for name in ("paths", "states", "outputs", "inputs", "tensor"):
        p = tmp_path / "fig" / f"{name}.png"
        assert p.exists() and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_simulate_config_file(tmp_path, capsys):
    cfg = tmp_path / "sim.yaml"
    cfg.write_text("preset: paper\ncontroller:\n  strategy: paper\n  phi1_mode: zero\n"
                   "loop:\n  rate_hz: 25\ntransport:\n  kind: sim\n  frame_rate_hz: 25\n"
                   "simulation:\n  duration_s: 5\n")
    code, out, _ = run_cli(capsys, ["simulate", "--initial=0,-10,0", "--config", str(cfg),
                                    "--json"])
    d = json.loads(out)
    assert d["strategy"] == "paper" and d["phi1"] == "zero" and d["rate_hz"] == 25.0
    assert not d["done"] and code == 1           # 5 s is too short to arrive
    # flags override the file
    _, out, _ = run_cli(capsys, ["simulate", "--initial=0,-10,0", "--config", str(cfg),
                                 "--rate", "10", "--json"])
    assert json.loads(out)["rate_hz"] == 10.0


@pytest.mark.parametrize("text,needle", [
    ("controller:\n  stratgy: paper\n", "controller"),          # unknown key
    ("simulation:\n  duration_s: -3\n", "simulation"),          # out of range
    ("simulation:\n  rate_hz: 20\n", "simulation"),             # the loop's key now
    ("transport:\n  kind: can\n", "transport.kind"),           # not the simulator
    ("preset: office\n", "preset"),
    ("simulation: 5\n", "mapping"),
    ("- a\n- b\n", "mapping"),
    ("a: [1, 2\n", "YAML"),
    ("robot:\n  wheel_radius: -1\n", "wheel_radius"),                 # app config section
    ("controller:\n  k1: 1\ncontroller:\n  k1: 2\n", "controller"),  # duplicate key
])
def test_simulate_bad_config_exits_2(tmp_path, capsys, text, needle):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(text)
    code, out, err = run_cli(capsys, ["simulate", *QUICK, "--config", str(cfg)])
    assert code == 2 and needle in err and out == ""


def test_simulate_accepts_the_application_config(capsys):
    code, out, _ = run_cli(capsys, ["simulate", *QUICK, "--config", "config/default.yaml",
                                    "--duration", "2", "--json"])
    assert json.loads(out)["duration_s"] <= 2.1 and code == 1


def _limited_default(tmp_path, **linear_x) -> str:
    """The embedded default with robot.linear.x changed, as a file."""
    data = yaml.safe_load(data_file("default.yaml").read_text(encoding="utf-8"))
    data["robot"]["linear"] = {"x": linear_x}
    path = tmp_path / "limited.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


def _recorded_speeds(root) -> tuple[float, float]:
    """Largest |v| sent and largest |v| of the base's feedback in the run record, m/s."""
    (telemetry,) = root.glob("*/telemetry.csv")
    rows = list(csv.DictReader(telemetry.open()))
    def peak(key):
        return max(abs(float(r[key])) for r in rows if r.get(key) not in (None, "", "nan"))
    return peak("v"), peak("fb_v")


def test_simulate_runs_the_whole_file_the_robot_limit_acts(tmp_path, capsys):
    """The issue's acceptance: the embedded default with robot.linear.x.max_velocity 0.03
    never drives faster than 0.03 m/s in its run record, and still homes."""
    root = tmp_path / "runs"
    code, out, _ = run_cli(capsys, ["simulate", "--config",
                                    _limited_default(tmp_path, max_velocity=0.03),
                                    "--record", str(root), "--json"])
    d = json.loads(out.splitlines()[0])
    sent, moved = _recorded_speeds(root)
    assert sent <= 0.03 + 1e-12 and moved <= 0.03 + 1e-12
    assert d["max_speed"] <= 0.03 + 1e-12
    assert code == 0 and d["done"] and d["success"]


def test_the_default_run_is_faster_than_the_limit_of_the_acceptance_test(tmp_path, capsys):
    root = tmp_path / "runs"
    code, out, _ = run_cli(capsys, ["simulate", "--config", "config/default.yaml",
                                    "--record", str(root), "--json"])
    sent, _ = _recorded_speeds(root)
    assert code == 0 and sent >= 0.15


def test_simulate_holds_on_the_supervisor_limits_of_the_file(tmp_path, capsys):
    """A supervisor section acts too: a run time limit shorter than the run faults."""
    data = yaml.safe_load(data_file("default.yaml").read_text(encoding="utf-8"))
    data["supervisor"]["max_run_time"] = 3.0
    path = tmp_path / "short.yaml"
    path.write_text(yaml.safe_dump(data))
    code, out, _ = run_cli(capsys, ["simulate", "--config", str(path), "--json"])
    d = json.loads(out)
    assert code == 1 and d["result"] == "fault" and "max run time" in d["fault"]


def test_simulate_missing_config_exits_2(tmp_path, capsys):
    code, _, err = run_cli(capsys, ["simulate", *QUICK, "--config", str(tmp_path / "no.yaml")])
    assert code == 2 and "no.yaml: cannot read the file" in err


@pytest.mark.parametrize("argv,needle", [
    (["--initial=1,2"], "x,z,phi_deg"),
    (["--initial=a,b,c"], "numbers"),
    (["--initial=1,nan,0"], "finite"),
    (["--initial=0,0,0"], "target"),
    (["--rate", "-5"], "must be > 0"),
    (["--rate", "nan"], "finite"),
    (["--rate", "0"], "must be > 0"),
    (["--noise-deg", "nan"], "finite"),
    (["--noise-deg", "-1"], ">= 0"),
    (["--outlier-ratio", "1.5"], "< 1"),
    (["--landmarks", "0"], ">= 1"),
    (["--landmarks", "2.5"], "integer"),
    (["--seed", "-1"], ">= 0"),
    (["--strategy", "fast"], "invalid choice"),
    (["--duration", "inf"], "finite"),
])
def test_simulate_bad_input_exits_2(capsys, argv, needle):
    try:
        code = main(["simulate", *argv])
    except SystemExit as exc:        # argparse usage errors
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2
    assert needle in err


def test_paper_table_json(capsys):
    code, out, _ = run_cli(capsys, ["paper-table", "--json"])
    d = json.loads(out)
    rows = d["rows"]
    assert len(rows) == 8 and {r["phi1"] for r in rows} == {"known", "zero"}
    assert [r["initial"]["phi_deg"] for r in rows[:4]] == [-33.69, -24.0, 0.0, -5.0]
    assert rows[1]["paper"] == {"x_cm": 0.7873, "z_cm": 0.5758, "phi_deg": -1.1477}
    assert all(r["done"] for r in rows)
    assert code == (0 if d["all_within_acceptance"] else 1)
    # the straight-ahead pose never reaches the decoupling singularity... or does, but the
    # switch (if any) happens after the law has run for most of tau
    for r in rows:
        assert r["switch_time"] is None or r["switch_time"] > 50.0


def test_paper_table_text(capsys):
    code, out, _ = run_cli(capsys, ["paper-table"])
    assert "Table I" in out and out.count("\n") >= 9
