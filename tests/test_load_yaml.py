"""One loader (`firmware_py.data.load_yaml`) for the three kinds of YAML file tt1d
validates: configurations (`load_config`), HIL scenarios (`load_scenario`) and campaign
specs (`load_spec`). Each takes a file or a bundled bare name and raises its own
`ConfigError` subclass with key-path problems."""

from __future__ import annotations

import pytest
from pydantic import BaseModel

from firmware_py.app.campaign.spec import SpecError, bundled_campaigns, load_spec
from firmware_py.app.config import DEFAULT_CONFIG, bundled_configs, load_config
from firmware_py.core.schema import STRICT, ConfigError, validate
from firmware_py.data import data_file, load_yaml
from hil_sim.scenario import ScenarioError, bundled_scenarios, load_scenario

#: (loader, its error, a bundled name, its file, a valid small document)
LOADERS = [
    (load_config, ConfigError, "field-can", ("field-can.yaml",), "robot: {wheel_radius: 0.1}\n"),
    (load_scenario, ScenarioError, "room", ("scenarios", "room.yaml"), "seed: 3\n"),
    (load_spec, SpecError, "paper-catchment", ("campaigns", "paper-catchment.yaml"),
     "name: x\nscale: room\nposes: {list: [[-1, -1.5, 0]]}\n"),
]
IDS = ["config", "scenario", "spec"]


@pytest.mark.parametrize("load, error, name, parts, text", LOADERS, ids=IDS)
def test_a_bare_name_is_the_bundled_file(load, error, name, parts, text):
    assert load(name) == load(data_file(*parts))


@pytest.mark.parametrize("load, error, name, parts, text", LOADERS, ids=IDS)
def test_a_file_of_that_name_here_wins_over_the_bundled_one(load, error, name, parts, text,
                                                           tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / name).write_text(text)
    assert load(name) == load(tmp_path / name)
    assert load(name) != load(data_file(*parts))


@pytest.mark.parametrize("load, error, name, parts, text", LOADERS, ids=IDS)
def test_read_problems_and_bad_values_are_the_loaders_own_error(load, error, name, parts,
                                                               text, tmp_path):
    with pytest.raises(error, match="cannot read the file"):
        load(tmp_path / "missing.yaml")
    with pytest.raises(error, match="cannot read the file"):
        load("no-such-bundled-name")
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1,\n")
    with pytest.raises(error) as info:
        load(bad)
    assert info.value.source == str(bad)
    assert info.value.problems[0].startswith("YAML syntax: line ")
    bad.write_text(text + "no_such_key: 1\n")
    with pytest.raises(error) as info:
        load(bad)
    assert len(info.value.problems) == 1
    assert info.value.problems[0].startswith("no_such_key: unknown key")


def test_the_bundled_names_are_the_folders_files():
    assert {"default", "field-can", "field-mavlink", "hil-can", "hil-mavlink"} <= set(
        bundled_configs())
    assert "room" in bundled_scenarios() and "paper-catchment" in bundled_campaigns()


def test_none_is_the_embedded_default():
    assert load_config(None) == load_config("default") == load_config(data_file(DEFAULT_CONFIG))


def test_relative_paths_are_resolved_against_the_file(tmp_path):
    (tmp_path / "cfg").mkdir()
    (tmp_path / "cfg" / "a.yaml").write_text("target: {view_file: view.json}\n")
    assert load_config(tmp_path / "cfg" / "a.yaml").target.view_file == str(
        (tmp_path / "cfg" / "view.json").resolve())
    (tmp_path / "s.yaml").write_text("controller_config: ctl.yaml\n")
    assert load_scenario(tmp_path / "s.yaml").controller_config == str(
        (tmp_path / "ctl.yaml").resolve())


class _Doc(BaseModel):
    model_config = STRICT
    n: int = 0


class _DocError(ConfigError):
    pass


def test_load_yaml_serves_any_model(tmp_path):
    p = tmp_path / "doc.yaml"
    p.write_text("n: 4\n")

    def check(data, source):
        return validate(_Doc, data, source, _DocError)
    assert load_yaml(p, check).n == 4
    assert load_yaml(p, check, resolve=lambda doc, d: doc.model_copy(update={"n": 5})).n == 5
    p.write_text("n: x\n")
    with pytest.raises(_DocError, match="n: input should be a valid integer"):
        load_yaml(p, check, error=_DocError)
    with pytest.raises(_DocError, match="cannot read"):
        load_yaml(tmp_path / "none.yaml", check, error=_DocError)
