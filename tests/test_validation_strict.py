"""Strict validation of every file tt1d reads (issue 15, item 8): floats finite (no limit
is spelled null, never .inf), no NUL in paths, bounded paths and strings. Each value is
refused by `load_config` and `tt1d check-config` with exit 2 and one message naming the
key; every bundled file still validates."""

from __future__ import annotations

import subprocess
import sys

import pytest

from firmware_py.app.campaign.spec import SpecError, bundled_campaigns, load_spec, validate_spec
from firmware_py.app.check_config import check_main
from firmware_py.app.config import load_config, validate_config
from firmware_py.core.schema import (
    MAX_NAME_BYTES,
    MAX_PATH_BYTES,
    MAX_STRING_CHARS,
    ConfigError,
    check_path,
)
from firmware_py.data import data_file
from firmware_py.runtime.supervisor import SupervisorConfig
from hil_sim.scenario import ScenarioError, bundled_scenarios, load_scenario, validate_scenario

LONG = "x" * (MAX_STRING_CHARS + 1)

#: (YAML, key path of the one problem, words of its reason)
REFUSED = [
    # .inf for supervisor timeouts
    ("supervisor: {estimate_timeout: .inf}", "supervisor.estimate_timeout", "finite"),
    ("supervisor: {feedback_timeout: .inf}", "supervisor.feedback_timeout", "finite"),
    ("supervisor: {arm_timeout: .inf}", "supervisor.arm_timeout", "finite"),
    ("supervisor: {max_run_time: .inf}", "supervisor.max_run_time", "finite"),
    ("supervisor: {max_hold_time: .inf}", "supervisor.max_hold_time", "finite"),
    ("supervisor: {hold_recovery_time: .inf}", "supervisor.hold_recovery_time", "finite"),
    # .inf max_frame_age (accepted, then "cannot start: ValueError")
    ("loop: {max_frame_age: .inf}", "loop.max_frame_age", "finite"),
    # .inf robot limits and gains
    ("robot: {gear_ratio: .inf}", "robot.gear_ratio", "finite"),
    ("robot: {max_wheel_speed: .inf}", "robot.max_wheel_speed", "finite"),
    ("robot: {linear: {x: {max_velocity: .inf}}}", "robot.linear.x.max_velocity", "finite"),
    ("robot: {angular: {z: {max_acceleration: .inf}}}", "robot.angular.z.max_acceleration",
     "finite"),
    ("controller: {k1: .inf}", "controller.k1", "finite"),
    ("controller: {k_w: .inf}", "controller.k_w", "finite"),
    ("controller: {max_linear_velocity: .inf}", "controller.max_linear_velocity", "finite"),
    ("controller: {tau: .nan}", "controller.tau", "finite"),
    # NaN camera / render values
    ("camera: {mode: panorama, row_max: .nan}", "camera.row_max", "finite"),
    ("camera: {mode: panorama, forward_column: .nan}", "camera.forward_column", "finite"),
    ("render: {exposure_gain: [.nan, 1.0]}", "render.exposure_gain[0]", "finite"),
    ("render: {exposure_offset: [-10.0, .nan]}", "render.exposure_offset[1]", "finite"),
    ("camera: {u0: .nan}", "camera.u0", "finite"),
    # paths: NUL, length
    ('supervisor: {estop_file: "/run/tt1d/estop\\0"}', "supervisor.estop_file", "NUL"),
    ('supervisor: {estop_file: ""}', "supervisor.estop_file", "empty"),
    ('target: {view_file: "view\\0.npz"}', "target.view_file", "NUL"),
    ('logging: {lock_file: "/tmp/a\\0"}', "logging.lock_file", "NUL"),
    ('capture: {source: "cam\\0"}', "capture.source", "NUL"),
    (f'logging: {{root_dir: "/{"d" * (MAX_NAME_BYTES + 1)}"}}', "logging.root_dir",
     "component"),
    (f'logging: {{root_dir: "{"/d" * (MAX_PATH_BYTES // 2 + 1)}"}}', "logging.root_dir",
     "at most"),
    ('transport: {kind: can, can: {interface: "socketcand\\0"}}', "transport.can.interface",
     "NUL"),
    # strings bounded
    (f'transport: {{kind: can, can: {{channel: "{LONG}"}}}}', "transport.can.channel",
     "at most 4096 characters"),
    (f'logging: {{root_dir: "{LONG}"}}', "logging.root_dir", "at most 4096 characters"),
    ('transport: {kind: mavlink, mavlink: {record_tlog: "/tmp/x\\0"}}',
     "transport.mavlink.record_tlog", "NUL"),
]


class Args:
    def __init__(self, **kw):
        self.__dict__.update(kw)


@pytest.mark.parametrize(("text", "key", "reason"), REFUSED,
                         ids=[f"{k}-{i}" for i, (_, k, _) in enumerate(REFUSED)])
def test_value_is_refused_with_one_message_naming_the_key(text, key, reason, tmp_path, capsys):
    path = tmp_path / "c.yaml"
    path.write_text(text + "\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    problems = info.value.problems
    assert len(problems) == 1, problems
    assert problems[0].startswith(f"{key}: "), problems
    assert reason in problems[0], problems
    assert len(problems[0]) < 300
    assert check_main(Args(file=str(path), print=False)) == 2
    assert f"{path}: {key}: " in capsys.readouterr().err


def test_tt1d_check_config_exits_2_on_a_nul_in_the_estop_file(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text('supervisor: {estop_file: "/run/tt1d/estop\\0", max_hold_time: .inf}\n')
    proc = subprocess.run([sys.executable, "-m", "firmware_py.app.cli", "check-config",
                           str(path)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert f"{path}: supervisor.estop_file: a NUL character is not allowed" in proc.stderr
    assert f"{path}: supervisor.max_hold_time: input should be a finite number" in proc.stderr


def test_a_union_field_gives_one_message():
    """``capture.source`` is a device index or a path: one line, not one per alternative."""
    with pytest.raises(ConfigError) as info:
        validate_config({"capture": {"source": [1]}})
    assert info.value.problems == ["capture.source: must be an integer or a string (got [1])"]


def test_no_limit_is_spelled_null():
    cfg = load_config(None)
    assert cfg.supervisor.max_run_time is not None
    cfg = validate_config({"supervisor": {"max_run_time": None, "max_hold_time": None},
                           "robot": {"max_wheel_speed": None,
                                     "linear": {"x": {"max_velocity": None}}}})
    assert cfg.supervisor.max_run_time is None and cfg.robot.linear.x.max_velocity is None


def test_a_path_built_in_code_is_checked_too():
    with pytest.raises(ValueError, match="a path cannot contain a NUL character"):
        SupervisorConfig(estop_file="/run/tt1d/estop\0")
    with pytest.raises(ValueError, match="a path cannot be empty"):
        SupervisorConfig(estop_file="")


def test_check_path_accepts_ordinary_paths():
    for p in ("runs", "/var/lib/tt1d/runs", "../view.npz", "/" + "d" * MAX_NAME_BYTES,
              "rtsp://cam.local/stream1", "é/ü"):
        assert check_path(p) == p


@pytest.mark.parametrize(("data", "key"), [
    ({"time_scale": float("inf")}, "time_scale"),
    ({"max_wall_time": float("nan")}, "max_wall_time"),
    ({"inject": {"kill_simulator_at": float("inf")}}, "inject.kill_simulator_at"),
    ({"position_tolerance": float("inf")}, "position_tolerance"),
    ({"sensor": {"max_range": float("inf")}}, "sensor.max_range"),
    ({"plant": {"max_velocity": float("inf")}}, "plant.max_velocity"),
    ({"controller_config": "ctl\0.yaml"}, "controller_config"),
    ({"name": LONG}, "name"),
    ({"name": "room\0"}, "name"),
])
def test_scenarios_are_strict(data, key):
    with pytest.raises(ScenarioError) as info:
        validate_scenario(data)
    assert len(info.value.problems) == 1 and info.value.problems[0].startswith(f"{key}: ")


@pytest.mark.parametrize(("data", "key"), [
    ({"poses": {"list": [[1.0, 1.0, 0.0]]}, "controller": {"tau": float("inf")}},
     "controller.tau"),
    ({"poses": {"list": [[1.0, 1.0, 0.0]]}, "estimation": {"rethreshold_sigmas": float("nan")}},
     "estimation.rethreshold_sigmas"),
    ({"poses": {"list": [[1.0, float("inf"), 0.0]]}}, "poses.list[0][1]"),
])
def test_campaign_specs_are_strict(data, key):
    with pytest.raises(SpecError) as info:
        validate_spec({"name": "x", "scale": "room", **data})
    assert len(info.value.problems) == 1 and info.value.problems[0].startswith(f"{key}: "), \
        info.value.problems


@pytest.mark.parametrize(("poses", "key"), [
    ({"random": {"count": 10, "radius_m": [0.8, 1e308]}}, "poses.random.radius_m"),
    ({"grid": {"x": [-1e308, 1e308, 3], "z": [1.0, 2.0, 2], "phi_deg": [0.0, 0.0, 1]}},
     "poses.grid.x"),
])
def test_campaign_poses_that_cannot_be_drawn_are_refused(poses, key):
    """Found by tests/test_fuzz.py: accepted, then `expand` overflowed (numpy)."""
    with pytest.raises(SpecError) as info:
        validate_spec({"name": "x", "scale": "room", "poses": poses})
    assert info.value.problems[0].startswith(f"{key}: ")


@pytest.mark.timeout(30)
def test_a_campaign_with_many_seeds_validates_in_linear_time():
    """The distinct-values check of the axes is linear: 100k seeds take about 0.05 s (it
    was quadratic: minutes for the 150k a 1 MB file holds)."""
    spec = validate_spec({"name": "x", "scale": "room", "poses": {"list": [[1.0, 1.0, 0.0]]},
                          "seeds": list(range(100_000))})
    assert len(spec.seeds) == 100_000
    with pytest.raises(SpecError, match=r"seeds: item 100000 repeats item 7"):
        validate_spec({"name": "x", "scale": "room", "poses": {"list": [[1.0, 1.0, 0.0]]},
                       "seeds": [*range(100_000), 7]})


CONFIGS = sorted(f.name for f in data_file("").iterdir() if f.name.endswith(".yaml"))


@pytest.mark.parametrize("name", CONFIGS)
def test_every_bundled_config_validates(name):
    load_config(data_file(name))


@pytest.mark.parametrize("name", bundled_scenarios())
def test_every_bundled_scenario_validates(name):
    load_scenario(name)


@pytest.mark.parametrize("name", bundled_campaigns())
def test_every_bundled_campaign_validates(name):
    load_spec(name)


def test_the_bundled_sets_are_complete():
    assert len(CONFIGS) >= 5 and len(bundled_scenarios()) >= 8
    assert len(bundled_campaigns()) >= 8
