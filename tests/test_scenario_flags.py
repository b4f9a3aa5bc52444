"""The scenario flags (`firmware_py.app.hil.scenario_flags`), generated from the
`Scenario` model for every front end: `tt1d hil` and `tt1d sim` refuse a bad value at
parse time, exit 2, with the message the same key gets in a scenario file."""

from __future__ import annotations

import pytest

from firmware_py.app import cli
from firmware_py.app.hil.scenario_flags import RUN_FLAGS, SCENE_FLAGS
from hil_sim.cli_args import model_field
from hil_sim.scenario import Scenario, ScenarioError, validate_scenario

FRONT_ENDS = ("hil", "sim")

#: (flags, the same value in a scenario file)
SCENE_CASES = [
    (["--landmarks", "-5"], {"world": {"landmarks": -5}}),
    (["--landmarks", "many"], {"world": {"landmarks": "many"}}),
    (["--noise-deg", "-0.1"], {"sensor": {"noise_deg": -0.1}}),
    (["--noise-deg", "nan"], {"sensor": {"noise_deg": float("nan")}}),
    (["--outlier-ratio", "1"], {"sensor": {"outlier_ratio": 1.0}}),
    (["--dropout-ratio", "1.5"], {"sensor": {"dropout_ratio": 1.5}}),
    (["--seed", "-1"], {"seed": -1}),
    (["--time-scale", "1000"], {"time_scale": 1000}),
    (["--time-scale", "0"], {"time_scale": 0}),
    (["--bearing-rate", "0"], {"bearing_rate": 0}),
    (["--transport", "serial"], {"transport": "serial"}),
    (["--can-interface", "pcan"], {"can_interface": "pcan"}),
    (["--can-channel", "a b"], {"can_channel": "a b"}),
    (["--initial=0,0,0"], {"initial": [0, 0, 0]}),
]
RUN_CASES = [
    (["--max-wall-time", "0"], {"max_wall_time": 0}),
    (["--kill-simulator-at", "-1"], {"inject": {"kill_simulator_at": -1}}),
    (["--stop-heartbeats-at", "-1"], {"inject": {"stop_heartbeats_at": -1}}),
    (["--camera", "photo"], {"camera": "photo"}),
]


def _refused(command: str, argv: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as info:
        cli.main([command, *argv])
    assert info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    prefix = f"tt1d {command}: error: argument {argv[0].split('=')[0]}: "
    assert err.startswith(prefix), err
    return err[len(prefix):]


def _file_message(data: dict) -> str:
    with pytest.raises(ScenarioError) as info:
        validate_scenario(data)
    assert len(info.value.problems) == 1, info.value.problems
    return info.value.problems[0]


def _without_input(message: str) -> str:
    return message.rsplit(" (got ", 1)[0]


@pytest.mark.parametrize("command", FRONT_ENDS)
@pytest.mark.parametrize("argv, data", SCENE_CASES)
def test_every_front_end_refuses_a_bad_scene_value_as_the_scenario_file_does(
        command, argv, data, capsys):
    said = _refused(command, argv, capsys)
    assert _without_input(said) == _without_input(_file_message(data))
    assert said.endswith(f"(got {argv[-1].split('=')[-1]})")


@pytest.mark.parametrize("argv, data", RUN_CASES)
def test_hil_refuses_a_bad_run_value_as_the_scenario_file_does(argv, data, capsys):
    said = _refused("hil", argv, capsys)
    assert _without_input(said) == _without_input(_file_message(data))


def test_the_issues_example_landmarks_minus_five(capsys):
    for command in FRONT_ENDS:
        assert _refused(command, ["--landmarks", "-5"], capsys) == (
            "world.landmarks: input should be greater than or equal to 1 (got -5)")


def test_sim_takes_the_scene_flags_only(capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["sim", "--kill-simulator-at", "3"])
    assert info.value.code == 2
    assert "unrecognized arguments: --kill-simulator-at" in capsys.readouterr().err


def test_every_flag_names_a_scenario_key_once():
    flags = SCENE_FLAGS + RUN_FLAGS
    assert len({f.flag for f in flags}) == len(flags)
    for f in flags:
        model_field(Scenario, f.key)   # KeyError if the model has no such key


def test_good_values_reach_the_scenario_on_both_front_ends():
    from firmware_py.app import sim
    from firmware_py.app.hil.run import build_scenario

    argv = ["--initial=0.5,-1.2,15", "--landmarks", "40", "--noise-deg", "0.3",
            "--outlier-ratio", "0.2", "--dropout-ratio", "0.1", "--seed", "7",
            "--time-scale", "2", "--bearing-rate", "20", "--transport", "mavlink"]
    scenarios = []
    for command, build in (("hil", build_scenario), ("sim", sim.build_scenario)):
        args = cli.build_parser([command]).parse_args([command, *argv])
        scenarios.append(build(args))
    hil_sc, sim_sc = scenarios
    assert hil_sc.name == "custom"
    assert hil_sc.model_copy(update={"name": sim_sc.name}) == sim_sc
    assert (sim_sc.world.landmarks, sim_sc.sensor.dropout_ratio, sim_sc.time_scale) == (
        40, 0.1, 2.0)
