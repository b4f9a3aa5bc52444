"""The CI-sized campaign at the paper's scale (`config/campaigns/ci-paper.yaml`: 40 random
starts 3-25 m, any heading, each with its own seed, 0.2 deg, 20 % wrong matches, 100
landmarks, 20 Hz) through `tt1d campaign` on a local Dask cluster: every run homes within
issue 14's goal (done within 2 cm and 0.3 deg), every run reports its Cramér-Rao floor,
and the median achieved/bound is at most 1.5. Marked ``hil`` (worker
processes); about 1-2 min with two workers on the shared machine (64 s on one worker)."""

from __future__ import annotations

import json
import math

import pytest

from firmware_py.app.campaign.store import read_results
from firmware_py.app.cli import main


@pytest.mark.hil
@pytest.mark.timeout(900)
def test_ci_paper_campaign_homes_every_run(tmp_path, capsys):
    out = tmp_path / "ci-paper"
    code = main(["campaign", "ci-paper", "--out", str(out), "--workers", "2"])
    text = capsys.readouterr().out
    print(text)
    summary = json.loads((out / "summary.json").read_text())
    rows = read_results(out / "results.parquet")
    assert code == 0, text
    assert summary["runs_total"] == summary["runs_succeeded"] == len(rows) == 40, text
    assert summary["failures"] == [] and summary["runs_lost"] == []
    assert all(r["done"] and r["success"] and r["failure"] is None for r in rows)
    assert all(r["position_error_m"] <= 0.02 and r["heading_error_deg"] <= 0.3 for r in rows)
    assert len({r["seed"] for r in rows}) == 40
    assert all(math.isfinite(r["crb_position_m"]) and r["crb_position_m"] > 0 for r in rows)
    (group,) = summary["groups"]
    assert 0 < group["position_over_bound"]["median"] <= 1.5 and "achieved/bound median" in text
