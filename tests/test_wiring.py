"""The composition root (`firmware_py.app.wiring`): what it builds from a configuration."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_py.app.config import Tt1dConfig, validate_config
from firmware_py.app.wiring import Transport, build_loop, build_transport, make_clock
from firmware_py.core.clock import MonotonicClock, ScaledClock, SimClock
from firmware_py.core.estimator import MetricEstimator, OnlineEstimator
from firmware_py.core.schema import ConfigError, parse_yaml
from firmware_py.data import data_file
from firmware_py.runtime.phases import Phase
from firmware_py.vision.target_view import save_target_view


def _sim(**transport) -> Tt1dConfig:
    """The embedded default (room-scale in-process simulator) with ``transport`` keys."""
    data = parse_yaml(data_file("default.yaml").read_text(encoding="utf-8"))
    data["transport"].update(transport)
    data["logging"]["record"] = False
    return validate_config(data)


def test_metric_sim_homes_on_the_ground_truth_tensor():
    cfg = _sim(tensor="metric")
    built = build_loop(cfg, clock=SimClock(0.0))
    assert isinstance(built.loop.estimator, MetricEstimator)
    res = built.loop.run(max_cycles=int(60 * cfg.loop.rate_hz))
    assert res.fault is None and res.final_phase is Phase.DONE, res.transitions
    x, z, _ = built.transport.truth()
    assert np.hypot(x, z) < 0.03


def test_bearings_sim_uses_the_online_estimator_and_no_record_when_told():
    built = build_loop(_sim(), clock=SimClock(0.0), record=False)
    assert isinstance(built.loop.estimator, OnlineEstimator)
    assert built.record is None


def test_a_given_transport_is_used_as_is():
    cfg = _sim()
    clock = SimClock(0.0)
    made = build_transport(cfg, clock)
    mine = Transport(driver=made.driver, source=made.source, target=made.target,
                     rng=np.random.default_rng(1))
    built = build_loop(cfg, clock=clock, transport=mine, record=False)
    assert built.transport is mine and built.loop.driver is made.driver


def test_the_clock_follows_the_time_scale():
    assert isinstance(make_clock(Tt1dConfig()), MonotonicClock)
    assert isinstance(make_clock(validate_config({"loop": {"time_scale": 4.0}})), ScaledClock)


def test_an_unusable_target_view_is_a_configuration_error_naming_the_key(tmp_path):
    bad = tmp_path / "t.json"
    bad.write_text("[1, 2]")
    cfg = validate_config({"target": {"view_file": str(bad)}})
    with pytest.raises(ConfigError, match=r"^target\.view_file: .*ids"):
        build_transport(cfg, SimClock(0.0))


def test_a_taught_view_replaces_the_simulated_measurement(tmp_path):
    made = build_transport(_sim(), SimClock(0.0))
    view = tmp_path / "t.json"
    save_target_view(view, made.target)
    cfg = validate_config({"transport": {"kind": "sim"}, "target": {"view_file": str(view)}})
    taught = build_transport(cfg, SimClock(0.0)).target
    assert np.array_equal(taught.ids, made.target.ids)
    assert np.allclose(taught.bearings, made.target.bearings)
