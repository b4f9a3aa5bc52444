"""bench/loop.py runs on its own (short run; speed goals are the bench's, not asserted)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parent.parent / "bench" / "loop.py"


def load():
    spec = importlib.util.spec_from_file_location("bench_loop", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_bench_runs_short_and_reports_every_figure(capsys):
    mod = load()
    assert mod.main(["--duration", "0.3", "--rate", "50", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("jitter_p50_ms", "jitter_p99_ms", "jitter_max_ms", "cycle_p99_ms",
                "overruns", "missed_deadlines"):
        assert key in out
    assert out["cycles"] == 15 and out["fault"] is None and out["triplets"] == 100
    assert mod.main(["--duration", "0.1", "--no-record"]) == 0
    assert "jitter p99 (ms)" in capsys.readouterr().out


def test_bench_rejects_bad_flags():
    mod = load()
    with pytest.raises(SystemExit):
        mod.main(["--duration", "-1"])
