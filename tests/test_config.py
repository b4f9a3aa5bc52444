"""Configuration: the shipped files validate, broken files give one precise line per
problem naming the key path, and the CLI exits 2 on them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from test_loop_support import frame

from firmware_py.app.check_config import check_main
from firmware_py.app.config import (
    DEFAULT_CONFIG,
    Tt1dConfig,
    load_config,
    resolved,
    validate_config,
)
from firmware_py.app.run import InstanceLock, run_main
from firmware_py.core.schema import ConfigError, parse_yaml
from firmware_py.vision.target_view import TargetViewError, load_target_view, save_target_view

ROOT = Path(__file__).resolve().parent.parent
BAD = sorted((Path(__file__).parent / "bad_configs").glob("*.yaml"))


class Args:
    def __init__(self, **kw):
        self.__dict__.update(kw)


def expectations(path: Path) -> list[str]:
    return [line.split("# expect:", 1)[1].strip() for line in path.read_text().splitlines()
            if line.startswith("# expect:")]


def test_there_is_a_set_of_broken_files():
    assert len(BAD) >= 15
    assert all(expectations(p) for p in BAD), "every bad config says what it expects"


@pytest.mark.parametrize("path", BAD, ids=[p.stem for p in BAD])
def test_broken_file_gives_precise_messages_and_exit_code_2(path, capsys):
    with pytest.raises(ConfigError) as info:
        load_config(path)
    problems = info.value.problems
    expected = expectations(path)
    assert len(problems) == len(expected), problems
    for exp in expected:
        assert any(p.startswith(exp) for p in problems), (exp, problems)
    assert check_main(Args(file=str(path), print=False)) == 2
    err = capsys.readouterr().err
    for exp in expected:
        assert f"{path}: {exp}" in err


def test_run_refuses_a_broken_file_with_exit_code_2(capsys, tmp_path):
    code = run_main(Args(config=str(BAD[0]), run_root=str(tmp_path), max_cycles=1,
                         journald=False))
    assert code == 2 and "problem" not in capsys.readouterr().out
    assert not any(tmp_path.iterdir())   # nothing started, nothing recorded


@pytest.mark.parametrize("name", ["default.yaml", "field-can.yaml", "field-mavlink.yaml"])
def test_shipped_configs_validate(name, tmp_path):
    path = ROOT / "config" / name
    cfg = load_config(path)   # field examples name a target file; validation does not read it
    assert isinstance(cfg, Tt1dConfig)
    assert check_main(Args(file=str(path), print=False)) == 0


def test_default_is_the_embedded_simulator():
    cfg = load_config(None)
    assert DEFAULT_CONFIG == "default.yaml"
    assert cfg.transport.kind == "sim" and cfg.loop.rate_hz == 30.0


def test_print_gives_a_resolved_config_that_validates_again(capsys):
    assert check_main(Args(file=str((ROOT / "config" / DEFAULT_CONFIG)), print=True)) == 0
    data = yaml.safe_load(capsys.readouterr().out)
    assert data["robot"]["linear"]["x"]["max_velocity"] == 0.5
    assert "estimation" in data and "threshold_deg" in data["estimation"]
    assert validate_config(data) == load_config((ROOT / "config" / DEFAULT_CONFIG))


def test_empty_file_means_all_defaults_and_resolved_round_trips():
    cfg = validate_config(parse_yaml(""))
    assert cfg == Tt1dConfig()
    assert validate_config(json.loads(json.dumps(resolved(cfg)))) == cfg


def test_unreadable_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "nope.yaml")
    (tmp_path / "bin.yaml").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ConfigError):
        load_config(tmp_path / "bin.yaml")


def test_target_view_files(tmp_path):
    f = frame(0.0)
    save_target_view(tmp_path / "t.json", f)
    back = load_target_view(tmp_path / "t.json")
    assert (back.ids == f.ids).all() and (back.bearings == f.bearings).all()
    (tmp_path / "bad.json").write_text('{"ids": [1, 1], "bearings_rad": [0, 1]}')
    with pytest.raises(TargetViewError, match="duplicate"):
        load_target_view(tmp_path / "bad.json")
    (tmp_path / "bad2.json").write_text("[1, 2]")
    with pytest.raises(TargetViewError, match="ids"):
        load_target_view(tmp_path / "bad2.json")
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(TargetViewError, match="target view"):
        load_target_view(tmp_path / "bad.npz")


def test_relative_target_path_is_relative_to_the_config_file(tmp_path):
    (tmp_path / "sub").mkdir()
    cfg_path = tmp_path / "sub" / "c.yaml"
    cfg_path.write_text("target:\n  view_file: target.json\n")
    cfg = load_config(cfg_path)
    assert cfg.target.view_file == str((tmp_path / "sub" / "target.json").resolve())


def test_instance_lock_allows_one_holder(tmp_path):
    a = InstanceLock(tmp_path / "tt1d.lock")
    a.acquire()
    b = InstanceLock(tmp_path / "tt1d.lock")
    with pytest.raises(RuntimeError, match="another tt1d run"):
        b.acquire()
    a.release()
    b.acquire()
    b.release()


def test_second_instance_exits_1(tmp_path, capsys):
    lock_path = tmp_path / "tt1d.lock"
    cfg_path = tmp_path / "c.yaml"
    cfg_path.write_text(f"logging:\n  lock_file: {lock_path}\n  root_dir: {tmp_path}/runs\n")
    with InstanceLock(lock_path):
        code = run_main(Args(config=str(cfg_path), run_root=None, max_cycles=1,
                             journald=False))
    assert code == 1
    assert not (tmp_path / "runs").exists()


def test_check_config_without_a_file_checks_the_embedded_default(capsys):
    from firmware_py.app.cli import main

    assert main(["check-config"]) == 0
    assert capsys.readouterr().out.strip() == "<embedded default.yaml>: OK"
    assert main(["check-config", "--print"]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    assert validate_config(printed) == load_config(None)
