"""bench/soak.py: the CI-sized soak (about 80 s of back-to-back HIL homings under garbage,
spoofs and floods, one simulator restart) ends with every record complete and the memory
flat; and its record check catches what a lost record looks like."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parent.parent / "bench" / "soak.py"


def load():
    spec = importlib.util.spec_from_file_location("bench_soak", BENCH)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def _complete_record(tmp_path: Path, rows: int) -> Path:
    run = tmp_path / "run"
    run.mkdir()
    (run / "summary.json").write_text(json.dumps({"result": "done"}), encoding="utf-8")
    lines = ["t,phase"] + [f"{0.1 * i},run" for i in range(rows)]
    (run / "telemetry.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")
    (run / "run.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\0" * 32 + b"\x89MCAP0\r\n")
    return run


def test_record_check_accepts_a_complete_record(tmp_path):
    assert load().check_record(_complete_record(tmp_path, 5), 5) is None


@pytest.mark.parametrize("damage, why", [
    ("running", "not finalised"),
    ("rows", "rows for"),
    ("mcap", "closing magic"),
    ("no_summary", "summary.json"),
])
def test_record_check_names_what_is_lost(tmp_path, damage, why):
    run = _complete_record(tmp_path, 5)
    cycles = 5
    if damage == "running":
        (run / "summary.json").write_text('{"result": "running"}', encoding="utf-8")
    elif damage == "rows":
        cycles = 7
    elif damage == "mcap":
        (run / "run.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\0" * 32)
    else:
        (run / "summary.json").unlink()
    assert why in load().check_record(run, cycles)


@pytest.mark.hil
def test_ci_soak_keeps_every_record_and_flat_memory():
    proc = subprocess.run([sys.executable, str(BENCH), "--ci", "--json"],
                          capture_output=True, text=True, timeout=300)
    assert proc.stdout, proc.stderr[-2000:]
    r = json.loads(proc.stdout)
    assert r["verdict"] == {"no_record_lost": True, "no_exception": True,
                            "restart_faulted": True, "rss_growth_ok": True}, r
    assert proc.returncode == 0
    assert r["runs"] >= 5 and r["simulated_s"] >= 200.0
    assert r["unexpected_faults"] == []
    for kind in ("bearing_garbage", "bearing_spoof", "can_garbage", "mavlink_flood"):
        assert r["injected"].get(kind, 0) > 0, kind
    assert r["inject_errors"] == {}
    # every kind of garbage reached the record's counters
    c = r["counters"]
    for name in ("bearing.bad", "bearing.foreign_sender", "base.garbage",
                 "base.foreign_address"):
        assert c.get(name, 0) > 0, (name, c)
