"""The scenario flags of `tt1d hil` and `tt1d sim`, generated from the
`hil_sim.scenario.Scenario` model: one flag per scenario key (``--noise-deg`` sets
``sensor.noise_deg``), checked at parse time by the key's own type and constraints
(`hil_sim.cli_args.field_type`: the model's message, so ``--landmarks -5`` is refused by
every front end as ``world.landmarks`` in a file is), its ``choices`` the key's values
when it has a fixed set (``--transport``: the kinds the HIL simulator plays, from the
transport registry's side, `firmware_py.app.transports.hil_kinds`).

`add_scenario_flags(parser, flags)` adds ``--scenario`` and the given flags;
`scenario_of(args, flags)` is the scenario they describe: ``--scenario FILE`` (or a
bundled name; default: the defaults) with every given flag on top, validated as a whole
(checks between keys, such as the MAVLink-only faults); raises `ScenarioError`.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from firmware_py.core.clock import MAX_TIME_SCALE
from hil_sim.cli_args import field_choices, field_type, pose_deg
from hil_sim.scenario import Scenario, bundled_scenarios, load_scenario


@dataclass(frozen=True)
class ScenarioFlag:
    """One flag: ``--<last part of key>`` (underscores as dashes) sets the scenario's
    dotted ``key``. ``parse``: text -> value before the model's check (a pose);
    ``switch``: a flag without a value that sets True."""

    key: str
    help: str | None = None
    metavar: str | None = None
    parse: Callable[[str], object] | None = None
    switch: bool = False

    @property
    def dest(self) -> str:
        return self.key.rsplit(".", 1)[-1]

    @property
    def flag(self) -> str:
        return "--" + self.dest.replace("_", "-")


#: What both commands take: the transport, the scene, the sensor, time and the bus.
SCENE_FLAGS: tuple[ScenarioFlag, ...] = (
    ScenarioFlag("transport", "the transport whose far side the simulator plays"),
    ScenarioFlag("initial", "start pose (m, m, deg); the target is the origin, heading 0",
                 "X,Z,PHI_DEG", parse=pose_deg),
    ScenarioFlag("world.landmarks", "landmarks in the world", "N"),
    ScenarioFlag("sensor.noise_deg", "bearing noise (std), deg", "DEG"),
    ScenarioFlag("sensor.outlier_ratio", "wrong matches, [0, 1)", "R"),
    ScenarioFlag("sensor.dropout_ratio", "missing features, [0, 1)", "R"),
    ScenarioFlag("seed", "seeds the world, the sensor, the encoder noise and the estimator"),
    ScenarioFlag("time_scale", f"simulated seconds per wall second (both processes; at "
                               f"most {MAX_TIME_SCALE:g})", "S"),
    ScenarioFlag("bearing_rate", "bearing frames per simulated second", "HZ"),
    ScenarioFlag("can_interface", "CAN: socketcand served by the node on 127.0.0.1, or "
                                  "kernel SocketCAN"),
    ScenarioFlag("can_channel", "CAN: e.g. vcan0", "CH"),
)

#: What only `tt1d hil` takes: its wall-time limit, fault injection, the route and camera.
RUN_FLAGS: tuple[ScenarioFlag, ...] = (
    ScenarioFlag("max_wall_time", "wall s after which the run is e-stopped", "S"),
    ScenarioFlag("inject.kill_simulator_at",
                 "fault injection: SIGKILL the simulator at loop time T s", "T"),
    ScenarioFlag("inject.stop_heartbeats_at",
                 "fault injection (CAN): the node stops its heartbeats at T s", "T"),
    ScenarioFlag("inject.refuse_mode", "fault injection (MAVLink): the vehicle denies GUIDED",
                 switch=True),
    ScenarioFlag("inject.refuse_arm", "fault injection (MAVLink): arming fails", switch=True),
    ScenarioFlag("mavproxy", "route the MAVLink link through MAVProxy (vehicle -> MAVProxy "
                             "-> controller; needs MAVProxy installed)", switch=True),
    ScenarioFlag("camera", "bearings from the simulator's sensor, or images rendered at the "
                           "simulator's true pose through the vision front end"),
)


def add_scenario_flags(parser: argparse.ArgumentParser,
                       flags: Sequence[ScenarioFlag]) -> None:
    """``--scenario`` and ``flags`` (each default None: the scenario's value)."""
    group = parser.add_argument_group("scenario (hil_sim.scenario; flags over --scenario)")
    group.add_argument("--scenario", metavar="FILE",
                       help="scenario YAML file, or the name of a bundled scenario ("
                            f"{', '.join(bundled_scenarios())})")
    for f in flags:
        if f.switch:
            group.add_argument(f.flag, dest=f.dest, action="store_true", default=None,
                               help=f.help)
            continue
        choices = field_choices(Scenario, f.key)
        group.add_argument(f.flag, dest=f.dest, type=field_type(Scenario, f.key, f.parse),
                           choices=choices, default=None,
                           metavar=None if choices else (f.metavar or f.dest.upper()),
                           help=f.help)


def scenario_overrides(args: argparse.Namespace,
                       flags: Sequence[ScenarioFlag]) -> dict[str, object]:
    """The scenario keys the given flags set (flags not given are left out)."""
    values = {f.key: getattr(args, f.dest) for f in flags}
    return {k: v for k, v in values.items() if v is not None}


def scenario_of(args: argparse.Namespace, flags: Sequence[ScenarioFlag],
                **extra) -> Scenario:
    """``--scenario`` (or the defaults) with the flags and ``extra`` keys on top;
    raises ScenarioError."""
    sc = load_scenario(args.scenario) if args.scenario else Scenario()
    return sc.with_overrides(**scenario_overrides(args, flags), **extra)
