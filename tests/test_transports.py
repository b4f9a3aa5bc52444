"""The transport registry (`firmware_py.app.transports`): every front end takes its
transport kinds from it, and a kind registered there (its section model, its builder,
one entry) is read, validated and built with no other change."""

from __future__ import annotations

import json
import subprocess
import sys
import typing
from pathlib import Path
from typing import Literal

import pytest
from pydantic import BaseModel, TypeAdapter, ValidationError

from firmware_py.app import transports
from firmware_py.app.campaign.spec import HilSettings
from firmware_py.app.config import Tt1dConfig, validate_config
from firmware_py.app.transports import TRANSPORTS, TransportKind, hil_kinds, kinds
from firmware_py.core.schema import STRICT, ConfigError
from hil_sim.scenario import SIMULATORS, Scenario

ROOT = Path(__file__).resolve().parents[1]


def _literal(model: type[BaseModel], field: str) -> tuple:
    return typing.get_args(model.model_fields[field].annotation)


def _choices(command: str, flag: str) -> tuple:
    from firmware_py.app.cli import build_parser

    sub = build_parser([command])._subparsers._group_actions[0].choices[command]
    action = next(a for a in sub._actions if flag in a.option_strings)
    return tuple(action.choices)


def test_the_registry_lists_sim_can_and_mavlink():
    assert kinds() == ("sim", "can", "mavlink")
    assert hil_kinds() == ("can", "mavlink")


def test_every_derived_list_is_the_registrys():
    """The config union, its error message, the scenario, the campaign's HIL link and
    the --transport choices of tt1d hil and tt1d sim."""
    union = Tt1dConfig.model_fields["transport"].annotation   # Annotated stripped
    tags = tuple(t for m in typing.get_args(union) for t in _literal(m, "kind"))
    assert tags == kinds()
    with pytest.raises(ConfigError) as info:
        validate_config({"transport": {"kind": "serial"}})
    assert info.value.problems == [
        f"transport.kind: must be one of {', '.join(kinds())} (got 'serial')"]
    assert set(SIMULATORS) <= set(kinds())      # the simulator plays registered kinds only
    assert _literal(Scenario, "transport") == hil_kinds()
    assert _literal(HilSettings, "link") == hil_kinds()
    assert _choices("hil", "--transport") == hil_kinds()
    assert _choices("sim", "--transport") == hil_kinds()


@pytest.mark.parametrize("kind", list(TRANSPORTS))
def test_each_entry_names_its_section_and_its_builder(kind):
    model = transports.config_model(kind)
    assert _literal(model, "kind") == (kind,)
    assert callable(transports.builder(kind))
    assert TRANSPORTS[kind].summary


class _Loopback(BaseModel):
    model_config = STRICT
    kind: Literal["loopback"]
    gain: float = 1.0


def test_a_registered_section_joins_the_union(monkeypatch):
    monkeypatch.setitem(TRANSPORTS, "loopback", TransportKind(
        config=f"{__name__}:_Loopback", builder=f"{__name__}:_Loopback", summary="test"))
    union = TypeAdapter(transports.config_union())
    assert union.validate_python({"kind": "loopback", "gain": 2}).gain == 2.0
    assert union.validate_python({"kind": "can"}).kind == "can"
    with pytest.raises(ValidationError):
        union.validate_python({"kind": "loopback", "gain": "x"})


def test_a_section_whose_kind_does_not_match_its_entry_is_refused(monkeypatch):
    monkeypatch.setitem(TRANSPORTS, "bogus", TransportKind(
        config="drivers.config:CanTransport", builder="x:y", summary="test"))
    with pytest.raises(TypeError, match="Literal\\['bogus'\\]"):
        transports.config_model("bogus")


# A process that registers a new kind before reading any configuration, as a plugin
# would: the whole configuration file accepts it and build_transport / build_loop build it.
_PLUGIN = '''
import json, sys
from typing import Literal
import numpy as np
from pydantic import BaseModel
from firmware_py.core.ports import BearingSource
from firmware_py.core.schema import STRICT
from firmware_py.app import transports

class LoopbackTransport(BaseModel):
    model_config = STRICT
    kind: Literal["loopback"]
    arm_polls: int = 1

class NoFrames(BearingSource):
    def poll(self):
        return None

def build(cfg, clock, target):
    from drivers.fakes import FakeBase
    from firmware_py.app.wiring import Transport
    return Transport(driver=FakeBase(arm_polls=cfg.transport.arm_polls), source=NoFrames(),
                     target=target, rng=np.random.default_rng(0))

transports.TRANSPORTS["loopback"] = transports.TransportKind(
    config="__main__:LoopbackTransport", builder="__main__:build", summary="a test")

from firmware_py.app.config import load_config, validate_config
from firmware_py.app.wiring import build_loop
from firmware_py.core.clock import SimClock
from firmware_py.core.schema import ConfigError

cfg = load_config(sys.argv[1])
built = build_loop(cfg, clock=SimClock(0.0), record=False)
out = {"kind": cfg.transport.kind, "arm_polls": built.transport.driver.arm_polls,
       "target": len(built.transport.target.ids)}
try:
    validate_config({"transport": {"kind": "serial"}})
except ConfigError as exc:
    out["unknown"] = exc.problems
try:
    validate_config({"transport": {"kind": "loopback", "arm_polls": "many"}})
except ConfigError as exc:
    out["bad"] = exc.problems
print(json.dumps(out))
'''


def test_a_kind_registered_before_the_configuration_is_read_is_validated_and_built(
        tmp_path):
    view = tmp_path / "view.json"
    view.write_text(json.dumps({"ids": list(range(12)),
                                "bearings_rad": [0.1 * i for i in range(12)]}))
    cfg = tmp_path / "loopback.yaml"
    cfg.write_text("transport:\n  kind: loopback\n  arm_polls: 4\n"
                   "target:\n  view_file: view.json\n")
    p = subprocess.run([sys.executable, "-c", _PLUGIN, str(cfg)], capture_output=True,
                       text=True, timeout=120, cwd=ROOT, check=False)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout.splitlines()[-1])
    assert (out["kind"], out["arm_polls"], out["target"]) == ("loopback", 4, 12)
    assert out["unknown"] == [
        "transport.kind: must be one of sim, can, mavlink, loopback (got 'serial')"]
    assert out["bad"] == [
        "transport.arm_polls: input should be a valid integer, unable to parse string as "
        "an integer (got 'many')"]

