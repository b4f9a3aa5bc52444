"""`tt1d hil`: closed-loop hardware-in-the-loop homing across two processes.

    tt1d hil                                   # the embedded room-scale scene over CAN
    tt1d hil --transport mavlink --time-scale 4
    tt1d hil --initial=0.8,-1.2,20 --noise-deg 0.2 --outlier-ratio 0.2 --seed 3 --json
    tt1d hil --scenario config/scenarios/can-heartbeats-stop.yaml
    tt1d hil --transport mavlink --mavproxy     # routed through MAVProxy
    tt1d hil --camera rendered                  # bearings from rendered images

Starts the simulator process (``python -m hil_sim.can_node``, serving socketcand on
127.0.0.1 or on kernel vcan0; or ``python -m hil_sim.mavlink_vehicle`` on loopback UDP)
with the scenario (`hil_sim.scenario`; ``--scenario FILE`` and/or flags), takes the
target view it measures at the origin (the teach step), then runs the real firmware loop
(`firmware_py.app.wiring.build_loop`: the CAN or MAVLink driver and the UDP bearing source)
in this process until it is done or faults. With ``--mavproxy`` (scenario ``mavproxy``)
the MAVLink link goes through a headless MAVProxy process (vehicle -> ``--master``,
``--out`` -> controller); the run starts once a vehicle heartbeat came through it.
With ``--camera rendered`` the simulator streams its true pose instead of bearing
frames (`hil_sim.truth_udp`, simulator-only) and this process renders the scene at it
for the vision front end (`build_rendered_source`). Both processes run ``time_scale``
times faster than real time. Progress (phase, true distance to the target, elapsed time) goes to
stderr once a second (one refreshing line on a terminal).

Ground truth comes from the simulator process only: its final ``STATS`` line (CAN) or
``exit`` event (MAVLink), after the base came to rest (``settle_time``); the progress
display reads its ``STATUS`` lines. The loop never sees either.

Writes the run record (``<run-root>/<date-time>-hil/``: the loop's record plus
``scenario.yaml``, ``hil.json`` with the final error, the simulator's ground-truth log,
target view, stdout and stderr), prints the final error (``--json``: one JSON object on
stdout instead). Exit code 0: done within the scenario's tolerances (3 cm, 1 deg by
default), 1: anything else (fault, timeout, out of tolerance), 2: bad usage or bad
scenario/configuration.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

log = logging.getLogger("tt1d.hil")

ROOT = Path(__file__).resolve().parents[2]
CONFIG_DIR = ROOT / "config"
READY_TIMEOUT = 30.0      # wall s for the simulator to come up
EXIT_TIMEOUT = 10.0       # wall s for the simulator to exit after SIGTERM
PROGRESS_PERIOD = 1.0     # wall s between progress lines


class UsageError(ValueError):
    """Bad scenario, flags or configuration (exit code 2)."""


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that was free a moment ago (bind to 0, read, close)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


# ----------------------------------------------------------------------------- simulator
@dataclass
class SimTruth:
    """What the simulator process reported (ground truth; never given to the loop)."""

    pose: tuple[float, float, float] | None = None   # last STATUS pose (x m, z m, phi rad)
    final: dict | None = None                         # final STATS truth / exit event
    ready: dict | None = None
    events: list = field(default_factory=list)        # MAVLink events (acks, statustext)
    statustext: list = field(default_factory=list)


def _file_tail(handle, path: Path, n: int) -> str:
    """The last n characters of a child's log file (flushed first); "" when unreadable."""
    try:
        handle.flush()
        return path.read_text(encoding="utf-8", errors="replace")[-n:].strip()
    except OSError:
        return ""


class SimulatorProcess:
    """The simulator subprocess; its stdout is parsed by a reader thread (bounded waits
    everywhere, killed in `kill`)."""

    def __init__(self, args: list[str], transport: str, workdir: Path):
        self.transport = transport
        self.truth = SimTruth()
        self._lock = threading.Lock()
        self._ready = threading.Event()
        self._ended = threading.Event()
        self.bad_lines = 0                    # simulator output lines that did not parse
        self.stdout_path = workdir / "simulator.stdout"
        self.stderr_path = workdir / "simulator.stderr"
        self._out = open(self.stdout_path, "w", encoding="utf-8")  # noqa: SIM115
        self._err = open(self.stderr_path, "w", encoding="utf-8")  # noqa: SIM115
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(
            [str(ROOT)] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else []))}
        self.args = [sys.executable, "-m", *args]
        self.proc = subprocess.Popen(self.args, cwd=str(ROOT), env=env, stdout=subprocess.PIPE,
                                     stderr=self._err, stdin=subprocess.DEVNULL, text=True)
        self._reader = threading.Thread(target=self._read, name="hil-sim-reader", daemon=True)
        self._reader.start()
        self.killed = False

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def _read(self) -> None:
        try:
            for line in self.proc.stdout:
                self._out.write(line)
                try:
                    self._line(line.strip())
                except (KeyError, TypeError, ValueError, IndexError):
                    self.bad_lines += 1       # keep draining the pipe whatever it says
        except (OSError, ValueError):
            pass
        finally:
            self._ended.set()
            self._ready.set()

    def _line(self, line: str) -> None:
        if self.transport == "can":
            head, _, rest = line.partition(" ")
            try:
                data = json.loads(rest) if rest else None
            except json.JSONDecodeError:
                return
            with self._lock:
                if head == "READY":
                    self.truth.ready = data
                    self._ready.set()
                elif head == "STATUS" and isinstance(data, dict):
                    self.truth.pose = (data["x"], data["z"], data["phi"])
                elif head == "STATS" and isinstance(data, dict):
                    self.truth.final = dict(data.get("truth") or {}, counters=data.get(
                        "counters"), server=data.get("server"))
            return
        try:
            data = json.loads(line)
        except json.JSONDecodeError:
            return
        if not isinstance(data, dict):
            return
        with self._lock:
            event = data.get("event")
            if event is None and "pose" in data:
                self.truth.pose = tuple(data["pose"])
            elif event == "started":
                self.truth.ready = data
                self._ready.set()
            elif event == "exit":
                self.truth.final = data
            elif event is not None:
                self.truth.events.append(data)
                if event == "statustext":
                    self.truth.statustext.append(data.get("text"))

    def wait_ready(self, timeout: float) -> dict:
        """The READY / started record; raises RuntimeError when the simulator exits or
        does not come up within timeout (wall s)."""
        if not self._ready.wait(timeout) or self.truth.ready is None:
            self.kill()
            raise RuntimeError(f"simulator did not start within {timeout:g} s "
                               f"(exit code {self.proc.poll()}): {self.stderr_tail()}")
        return self.truth.ready

    def stderr_tail(self, n: int = 800) -> str:
        return _file_tail(self._err, self.stderr_path, n)

    def sigkill(self) -> None:
        """Fault injection: SIGKILL now."""
        if self.alive():
            self.killed = True
            self.proc.kill()

    def signal(self, sig: int) -> None:
        if self.alive():
            self.proc.send_signal(sig)

    def finish(self, timeout: float = EXIT_TIMEOUT) -> int | None:
        """SIGTERM, wait (bounded) for its final report, SIGKILL if it hangs; exit code."""
        if self.alive():
            self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5.0)
        self._ended.wait(5.0)
        self._close_files()
        return self.proc.returncode

    def kill(self) -> None:
        if self.alive():
            self.proc.kill()
        try:
            self.proc.wait(5.0)
        except subprocess.TimeoutExpired:  # pragma: no cover - SIGKILL always ends it
            pass
        self._ended.wait(2.0)
        self._close_files()

    def _close_files(self) -> None:
        for f in (self._out, self._err):
            try:
                f.close()
            except OSError:
                pass


# ----------------------------------------------------------------------------- set-up
def _transport_dict(data: dict) -> dict:
    t = data.get("transport")
    if not isinstance(t, dict):
        t = {}
        data["transport"] = t
    return t


def controller_config_data(sc, config_path: str | None) -> tuple[dict, str]:
    """(the controller's YAML as a mapping, its path): ``config_path``, the scenario's
    ``controller_config`` or the bundled config/hil-<transport>.yaml."""
    from firmware_py.core.schema import ConfigError, parse_yaml

    path = Path(config_path or sc.controller_config or CONFIG_DIR / f"hil-{sc.transport}.yaml")
    try:
        data = parse_yaml(path.read_text(encoding="utf-8"), str(path))
    except OSError as exc:
        raise UsageError(f"{path}: cannot read the file: {exc}") from None
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    kind = _transport_dict(data).get("kind")
    if kind != sc.transport:
        raise UsageError(f"{path}: transport.kind is {kind!r} but the scenario's transport is "
                         f"{sc.transport!r}")
    return data, str(path)


def patch_config(data: dict, sc, *, bearing_port: int, mavlink_port: int | None = None,
                 can_port: int | None = None, view_file: str | None = None,
                 run_root: str | None = None) -> dict:
    """The controller's configuration for this HIL run (a new mapping)."""
    import copy

    d = copy.deepcopy(data)
    t = _transport_dict(d)
    t["hil"] = True
    t["seed"] = int(sc.seed)
    t.setdefault("bearing_udp", {})
    t["bearing_udp"] = {**(t["bearing_udp"] or {}), "host": "127.0.0.1", "port": bearing_port}
    d.setdefault("loop", {})
    d["loop"] = {**(d["loop"] or {}), "time_scale": float(sc.time_scale)}
    if sc.transport == "can":
        can = dict(t.get("can") or {})
        can["interface"] = sc.can_interface
        can["channel"] = sc.can_channel
        can["host"] = "127.0.0.1"
        if can_port is not None:
            can["port"] = can_port
        t["can"] = can
    else:
        mav = dict(t.get("mavlink") or {})
        if mavlink_port is not None:
            mav["connection"] = f"udpin:127.0.0.1:{mavlink_port}"
        t["mavlink"] = mav
    d.setdefault("target", {})
    d["target"] = {**(d["target"] or {}), "view_file": view_file}
    if run_root:
        d.setdefault("logging", {})
        d["logging"] = {**(d["logging"] or {}), "root_dir": run_root}
    return d


def validate(data: dict, source: str):
    from firmware_py.app.config import validate_config
    from firmware_py.core.schema import ConfigError

    try:
        return validate_config(data, source)
    except ConfigError as exc:
        raise UsageError(str(exc)) from None


def simulator_args(sc, cfg, workdir: Path, *, bearing_port: int, mavlink_port: int | None,
                   record: str | None, vehicle_port: int | None = None,
                   truth_port: int | None = None) -> list[str]:
    """Command line (after ``python -m``) of the simulator process for scenario ``sc``.
    The MAVLink vehicle sends (udpout) to ``vehicle_port`` (MAVProxy's master port when
    routed) or else straight to the controller's ``mavlink_port``. ``camera: rendered``:
    no bearing frames, the true pose goes to ``truth_port`` instead (`hil_sim.truth_udp`)."""
    from hil_sim.scenario import node_config

    view = workdir / "target_view.json"
    # bounded lifetime: the harness's wall limit plus the settle time and some slack
    wall = sc.max_wall_time + sc.settle_time / sc.time_scale + 30.0
    rendered = sc.camera == "rendered"
    if rendered and truth_port is None:
        raise ValueError("camera: rendered needs the truth pose port")
    truth = ["--truth-udp", f"127.0.0.1:{truth_port}"] if rendered else []
    if sc.transport == "can":
        node_yaml = workdir / "node.yaml"
        can = cfg.transport.can.model_dump(mode="json")
        node_yaml.write_text(yaml.safe_dump(node_config(
            sc, cfg.robot.model_dump(mode="json"), can, None if rendered else bearing_port),
            sort_keys=False))
        args = ["hil_sim.can_node", "--config", str(node_yaml), "--target-view", str(view),
                "--truth-log", str(workdir / "truth.csv"), "--status-rate", "2",
                "--duration", f"{wall:.1f}", *truth]
        if sc.can_interface == "socketcand":
            args += ["--serve", "--port", "0"]
        else:
            args += ["--interface", "socketcan", "--channel", sc.can_channel, "--no-serve"]
        if record:
            args += ["--record-can", record]
        return args
    scen = workdir / "vehicle-scenario.yaml"
    scen.write_text(yaml.safe_dump(sc.resolved(), sort_keys=False))
    port = mavlink_port if vehicle_port is None else vehicle_port
    bearings = [] if rendered else ["--bearings-out", f"127.0.0.1:{bearing_port}"]
    args = ["hil_sim.mavlink_vehicle", "--connection", f"udpout:127.0.0.1:{port}",
            "--scenario", str(scen), *bearings, *truth,
            "--target-view", str(view), "--status-rate", f"{2.0 / sc.time_scale:.6g}",
            "--duration", f"{wall * sc.time_scale:.1f}"]
    if record:
        args += ["--record-mavlink", record]
    return args


# ----------------------------------------------------------------------------- rendered camera
def build_rendered_source(cfg, sc, clock, receiver):
    """The simulated camera of ``--camera rendered`` in the controller process:
    `hil_sim.render.make_rendered_source` with the scenario's ``scene`` / ``render`` (they
    take precedence over the controller config's), the controller's ``camera`` and
    ``vision``, taught at the origin from rendered frames, the pose from ``receiver``
    (None while no fresh truth pose: no frame, the loop holds on frame age)."""
    import numpy as np

    from hil_sim.render import make_rendered_source

    return make_rendered_source(cfg, receiver.pose, clock=clock,
                                seed=np.random.SeedSequence([int(sc.seed), 0x7E4D]),
                                scene=sc.scene, render=sc.render)


# ----------------------------------------------------------------------------- MAVProxy
def mavproxy_command() -> list[str] | None:
    """How to start MAVProxy with this interpreter (``python -m MAVProxy.mavproxy``), or
    None when it is not installed. The module, not the ``mavproxy.py`` script: under
    pyenv the script on PATH can be a shell shim."""
    import importlib.util

    try:
        found = importlib.util.find_spec("MAVProxy.mavproxy") is not None
    except (ImportError, ValueError):
        found = False
    return [sys.executable, "-m", "MAVProxy.mavproxy"] if found else None


def mavproxy_args(command: list[str], *, master_port: int, out_port: int,
                  state_dir: Path) -> list[str]:
    """MAVProxy headless between the vehicle (``--master``: it listens, the vehicle sends
    there) and the controller (``--out``: it sends to the controller's udpin port, which
    answers to its source address): no modules, no stream requests, its own tlog
    (``mav.tlog``) in ``state_dir``."""
    return [*command, f"--master=udpin:127.0.0.1:{master_port}",
            f"--out=udpout:127.0.0.1:{out_port}", "--daemon", "--non-interactive",
            f"--state-basedir={state_dir}", "--default-modules=", "--streamrate=-1"]


class RouterProcess:
    """A helper process (MAVProxy) with its output in files; killed in `kill`."""

    def __init__(self, args: list[str], workdir: Path, name: str = "mavproxy"):
        self.args = list(args)
        self.stdout_path = workdir / f"{name}.stdout"
        self._out = open(self.stdout_path, "w", encoding="utf-8")  # noqa: SIM115
        self.proc = subprocess.Popen(self.args, cwd=str(workdir), stdout=self._out,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def output_tail(self, n: int = 800) -> str:
        return _file_tail(self._out, self.stdout_path, n)

    def kill(self) -> int | None:
        if self.alive():
            self.proc.terminate()
            try:
                self.proc.wait(3.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        try:
            self.proc.wait(5.0)
        except subprocess.TimeoutExpired:  # pragma: no cover - SIGKILL always ends it
            pass
        try:
            self._out.close()
        except OSError:
            pass
        return self.proc.returncode


def wait_for_vehicle_heartbeat(port: int, system_id: int, timeout: float,
                               alive=lambda: True) -> bool:
    """Listen on 127.0.0.1:``port`` (the controller's port, before the controller binds
    it) until a HEARTBEAT of ``system_id`` arrives: the route through MAVProxy works.
    False after ``timeout`` wall s or as soon as ``alive()`` is False."""
    from drivers.mavlink_rover import ensure_mavlink2

    mavlink = ensure_mavlink2()
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    end = time.monotonic() + timeout
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))
        s.settimeout(0.1)
        while time.monotonic() < end and alive():
            try:
                data = s.recv(65535)
            except socket.timeout:
                continue
            try:
                msgs = parser.parse_buffer(data) or []
            except mavlink.MAVError:
                continue
            if any(m.get_type() == "HEARTBEAT" and m.get_srcSystem() == system_id
                   for m in msgs):
                return True
    return False


# ----------------------------------------------------------------------------- monitor
def _pose_of(report) -> tuple[float, float, float] | None:
    """(x m, z m, phi rad) from a simulator report ({x, z, phi} or {pose: [x, z, phi]}),
    None when it is malformed or not finite."""
    try:
        if isinstance(report, dict) and "x" in report:
            pose = (report["x"], report["z"], report["phi"])
        else:
            pose = tuple(report["pose"])
        pose = tuple(float(v) for v in pose)
    except (KeyError, TypeError, ValueError):
        return None
    return pose if len(pose) == 3 and all(math.isfinite(v) for v in pose) else None


class Monitor:
    """A thread beside the loop: fault injection at loop times, the wall-time limit, and
    the progress display (stderr). Reads the loop's phase and clock; touches nothing of
    the loop but `trigger_estop` (the wall limit)."""

    def __init__(self, loop, sim: SimulatorProcess, sc, stream=None):
        self.loop = loop
        self.sim = sim
        self.sc = sc
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.injected: list[dict] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="hil-monitor", daemon=True)
        self.wall0 = time.monotonic()
        self._pending = []
        inj = sc.inject
        if inj.kill_simulator_at is not None:
            self._pending.append((inj.kill_simulator_at, "kill_simulator"))
        if inj.stop_heartbeats_at is not None:
            self._pending.append((inj.stop_heartbeats_at, "stop_heartbeats"))
        self._pending.sort()
        self.progress_lines = 0

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        if self.tty and self.progress_lines:
            self.stream.write("\n")
            self.stream.flush()

    def loop_time(self) -> float | None:
        t0 = self.loop.t_start
        return None if t0 is None else self.loop.clock.now() - t0

    def _run(self) -> None:
        next_progress = time.monotonic()
        while not self._stop.wait(0.02):
            t = self.loop_time()
            while self._pending and t is not None and t >= self._pending[0][0]:
                at, what = self._pending.pop(0)
                if what == "kill_simulator":
                    self.sim.sigkill()
                else:
                    self.sim.signal(signal.SIGUSR1)
                self.injected.append({"fault": what, "at": at, "loop_t": t})
                log.warning("injected fault: %s at t=%.2f s", what, t)
            if time.monotonic() - self.wall0 > self.sc.max_wall_time:
                self.loop.trigger_estop(f"tt1d hil: max_wall_time {self.sc.max_wall_time:g} s "
                                        "exceeded")
            if time.monotonic() >= next_progress:
                next_progress += PROGRESS_PERIOD
                try:
                    self._progress(t)
                except Exception:  # noqa: BLE001 - display only; the wall limit must live on
                    log.exception("hil: progress display failed")

    def progress_text(self, t: float | None) -> str:
        pose = self.sim.truth.pose
        if pose is not None:
            from hil_sim.scenario import pose_error
            d, h = pose_error(pose)
            where = f"true distance {d:6.3f} m  heading {h:+7.2f} deg"
        else:
            where = "true distance   ?"
        ts = "-" if t is None else f"{t:6.1f}"
        return (f"hil {self.sc.transport} x{self.sc.time_scale:g}: phase "
                f"{str(self.loop.phases.phase):<11} {where}  t {ts} s "
                f"(wall {time.monotonic() - self.wall0:5.1f} s)")

    def _progress(self, t: float | None) -> None:
        text = self.progress_text(t)
        try:
            if self.tty:
                self.stream.write("\r\x1b[K" + text)
            else:
                self.stream.write(text + "\n")
            self.stream.flush()
            self.progress_lines += 1
        except (OSError, ValueError):
            pass


# ----------------------------------------------------------------------------- the run
def build_scenario(args):
    from hil_sim.scenario import Scenario, ScenarioError, load_scenario

    try:
        sc = load_scenario(args.scenario) if args.scenario else Scenario()
        overrides = {
            "transport": args.transport, "initial": args.initial, "seed": args.seed,
            "world.landmarks": args.landmarks, "sensor.noise_deg": args.noise_deg,
            "sensor.outlier_ratio": args.outlier_ratio,
            "sensor.dropout_ratio": args.dropout_ratio, "time_scale": args.time_scale,
            "bearing_rate": args.bearing_rate, "can_interface": args.can_interface,
            "can_channel": args.can_channel, "max_wall_time": args.max_wall_time,
            "inject.kill_simulator_at": args.kill_simulator_at,
            "inject.stop_heartbeats_at": args.stop_heartbeats_at,
            "inject.refuse_mode": True if args.refuse_mode else None,
            "inject.refuse_arm": True if args.refuse_arm else None,
            "mavproxy": True if args.mavproxy else None,
            "camera": args.camera,
        }
        if args.initial is not None:
            overrides["name"] = "custom"
        return sc.with_overrides(**overrides)
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None


def run_hil(args, progress_stream=None) -> tuple[int, dict]:
    """One HIL run; returns (exit code, summary). Raises UsageError (exit 2)."""
    from firmware_py.app.wiring import build_loop, make_clock
    from firmware_py.runtime.records import write_json_atomic
    from hil_sim.scenario import pose_error

    sc = build_scenario(args)
    data, cfg_source = controller_config_data(sc, args.config)
    bearing_port = free_udp_port()
    mavlink_port = free_udp_port() if sc.transport == "mavlink" else None
    # validate everything before starting anything (placeholder target view)
    cfg = validate(patch_config(data, sc, bearing_port=bearing_port, mavlink_port=mavlink_port,
                                run_root=args.run_root), cfg_source)
    if sc.transport == "can" and sc.can_interface == "socketcan":
        reason = kernel_can_unavailable(sc.can_channel)
        if reason:
            raise UsageError(f"can_interface socketcan: {reason}")
    router_cmd = None
    if sc.mavproxy:
        router_cmd = mavproxy_command()
        if router_cmd is None:
            raise UsageError("mavproxy: MAVProxy is not installed (python3 -m pip install "
                             "--no-deps mavproxy; see .ci/run)")

    workdir = Path(tempfile.mkdtemp(prefix="tt1d-hil-"))
    sim = None
    router = None
    receiver = None
    rendered = None
    built = None
    monitor = None
    old_handlers = {}
    summary: dict = {"scenario": sc.resolved(), "transport": sc.transport,
                     "time_scale": sc.time_scale, "controller_config": cfg_source}
    wall0 = time.monotonic()
    try:
        vehicle_port = None
        if router_cmd is not None:
            vehicle_port = free_udp_port()
            (workdir / "mavproxy").mkdir()
            router = RouterProcess(mavproxy_args(router_cmd, master_port=vehicle_port,
                                                 out_port=mavlink_port,
                                                 state_dir=workdir / "mavproxy"), workdir)
        truth_port = None
        if sc.camera == "rendered":
            from hil_sim.truth_udp import TruthPoseReceiver

            # a truth pose older than 0.5 simulated s: no image (time of this process)
            receiver = TruthPoseReceiver("127.0.0.1", 0, timeout=0.5 / sc.time_scale)
            truth_port = receiver.port
        sim = SimulatorProcess(simulator_args(sc, cfg, workdir, bearing_port=bearing_port,
                                              mavlink_port=mavlink_port, record=args.record,
                                              vehicle_port=vehicle_port,
                                              truth_port=truth_port),
                               sc.transport, workdir)
        try:
            ready = sim.wait_ready(READY_TIMEOUT)
        except RuntimeError as exc:
            log.error("%s", exc)
            summary.update(result="error", success=False, error=str(exc))
            return 1, summary
        if router is not None:
            system_id = cfg.transport.mavlink.target_system
            if not wait_for_vehicle_heartbeat(mavlink_port, system_id, READY_TIMEOUT,
                                              alive=lambda: router.alive() and sim.alive()):
                error = (f"no vehicle heartbeat through MAVProxy within {READY_TIMEOUT:g} s "
                         f"(MAVProxy exit code {router.proc.poll()}): {router.output_tail()}")
                log.error("%s", error)
                summary.update(result="error", success=False, error=error)
                return 1, summary
            log.info("hil: MAVProxy (pid %d) routes vehicle -> udp %d -> controller udp %d",
                     router.pid, vehicle_port, mavlink_port)
        view = workdir / "target_view.json"
        can_port = ready.get("port") if sc.transport == "can" else None
        cfg = validate(patch_config(data, sc, bearing_port=bearing_port,
                                    mavlink_port=mavlink_port, can_port=can_port,
                                    view_file=str(view), run_root=args.run_root), cfg_source)
        try:
            clock = make_clock(cfg)
            if receiver is not None:
                rendered = build_rendered_source(cfg, sc, clock, receiver)
                log.info("hil: rendered camera, %d features taught at the target, %g Hz",
                         len(rendered.target_frame), sc.render.frame_rate_hz)
            built = build_loop(cfg, clock=clock, record_name="hil",
                               source=rendered.source if rendered else None,
                               target=rendered.target_frame if rendered else None)
        except Exception as exc:  # noqa: BLE001 - e.g. the bearing port was taken meanwhile
            log.error("cannot start the controller: %s: %s", type(exc).__name__, exc)
            summary.update(result="error", success=False,
                           error=f"cannot start the controller: {type(exc).__name__}: {exc}")
            return 1, summary
        loop = built.loop
        record_dir = built.record.path if built.record is not None else None
        log.info("hil: %s scenario %r, start (%.2f m, %.2f m, %.1f deg), simulator pid %d, "
                 "time scale %g, record %s", sc.transport, sc.name, *sc.initial, sim.pid,
                 sc.time_scale, record_dir or "(not recorded)")

        def on_stop(signum, _frame):
            loop.request_stop(signal.Signals(signum).name)

        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                old_handlers[sig] = signal.signal(sig, on_stop)
        monitor = Monitor(loop, sim, sc, stream=progress_stream)
        monitor.start()
        result = loop.run()
        monitor.stop()
        loop_end = monitor.loop_time()
        # let the base come to rest, then ask the simulator for the final truth
        if sim.alive() and sc.settle_time > 0:
            time.sleep(sc.settle_time / sc.time_scale)
        built.transport.close()
        sim_code = sim.finish()
        router_code = router.kill() if router is not None else None
        truth = sim.truth
        final_pose, source = None, None
        if truth.final is not None:
            final_pose = _pose_of(truth.final)
            source = "simulator final report"
        if final_pose is None and truth.pose is not None:
            final_pose = _pose_of({"pose": truth.pose})
            source = "simulator's last STATUS line (no usable final report)"
        pos_err = head_err = None
        if final_pose is not None:
            pos_err, head_err = pose_error(final_pose)
        success = (result.result == "done" and pos_err is not None
                   and pos_err <= sc.position_tolerance
                   and abs(head_err) <= sc.heading_tolerance)
        timing = {k: v for k, v in result.timing.items()}
        summary.update({
            "result": "success" if success else "failure",
            "success": bool(success),
            "loop_result": result.result,
            "final_phase": str(result.final_phase),
            "fault": result.fault,
            "stop_cause": result.stop_cause,
            "position_error_m": pos_err,
            "heading_error_deg": head_err,
            "final_pose": (None if final_pose is None else
                           {"x": final_pose[0], "z": final_pose[1],
                            "phi_deg": math.degrees(final_pose[2])}),
            "truth_source": source,
            "loop_time_s": loop_end,
            "wall_time_s": time.monotonic() - wall0,
            "cycles": result.cycles,
            "timing": timing,
            "transitions": [{"t": tr.t - (loop.t_start or 0.0), "from": str(tr.source),
                             "to": str(tr.target), "cause": tr.cause}
                            for tr in result.transitions],
            "injected": monitor.injected,
            "simulator": {"pid": sim.pid, "exit_code": sim_code, "killed": sim.killed,
                          "final": truth.final, "statustext": truth.statustext,
                          "events": truth.events[-50:]},
            "run_dir": str(record_dir) if record_dir else None,
        })
        if router is not None:
            summary["mavproxy"] = {"pid": router.pid, "exit_code": router_code,
                                   "args": router.args}
        if rendered is not None:
            summary["camera"] = {
                "kind": "rendered", "target_features": len(rendered.target_frame),
                "status_counts": dict(rendered.source.status_counts),
                "truth_udp": dict(receiver.counters)}
        if record_dir is not None:
            for name, dest in (("target_view.json",) * 2, ("truth.csv",) * 2,
                               ("node.yaml",) * 2, ("vehicle-scenario.yaml",) * 2,
                               ("simulator.stdout",) * 2, ("simulator.stderr",) * 2,
                               ("mavproxy.stdout",) * 2, ("mavproxy/mav.tlog", "mavproxy.tlog")):
                if (workdir / name).exists():
                    shutil.move(str(workdir / name), str(record_dir / dest))
            if rendered is not None:
                rendered.target.save(record_dir / "target_view_rendered.npz")
            (record_dir / "scenario.yaml").write_text(yaml.safe_dump(sc.resolved(),
                                                                     sort_keys=False))
            write_json_atomic(record_dir / "hil.json", summary)
        return (0 if success else 1), summary
    finally:
        if monitor is not None:
            monitor.stop()
        for sig, old in old_handlers.items():
            signal.signal(sig, old)
        if built is not None:
            built.transport.close()
        if sim is not None:
            sim.kill()
        if router is not None:
            router.kill()
        if receiver is not None:
            receiver.close()
        shutil.rmtree(workdir, ignore_errors=True)


def kernel_can_unavailable(channel: str) -> str | None:
    """None when kernel SocketCAN with ``channel`` is usable here, else why not."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no socket.AF_CAN"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return f"the kernel has no SocketCAN (AF_CAN: {exc})"
    try:
        s.bind((channel,))
    except OSError as exc:
        return f"no {channel} interface ({exc})"
    finally:
        s.close()
    return None


def _fmt_error(summary: dict) -> str:
    sc = summary.get("scenario", {})
    tol = (f"tolerance {100 * sc.get('position_tolerance', 0.03):g} cm, "
           f"{sc.get('heading_tolerance', 1.0):g} deg")
    if summary.get("position_error_m") is None:
        err = "final error unknown (no ground truth from the simulator)"
    else:
        err = (f"final error {100 * summary['position_error_m']:.2f} cm, "
               f"{summary['heading_error_deg']:+.3f} deg")
    how = summary.get("loop_result", summary.get("result"))
    fault = f"; fault: {summary['fault']}" if summary.get("fault") else ""
    t = summary.get("loop_time_s")
    when = f" after {t:.1f} s" if t is not None else ""
    verdict = "SUCCESS" if summary.get("success") else "FAILURE"
    return f"hil {summary.get('transport')}: {how}{when}; {err} ({tol}): {verdict}{fault}"


def hil_main(args) -> int:
    from firmware_py.app.run import setup_logging

    setup_logging("WARNING" if args.json else "INFO", journald=False)
    # python-can's socketcand client warns on every TCP read that splits a frame
    # ("Got incomplete message"): normal on loopback at these rates, and it buries progress
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)
    try:
        code, summary = run_hil(args)
    except UsageError as exc:
        print(str(exc), file=sys.stderr)
        if args.json:
            print(json.dumps({"result": "usage_error", "success": False, "error": str(exc)}))
        return 2
    if args.json:
        from firmware_py.runtime.records import _finite_json
        print(json.dumps(_finite_json(summary)), flush=True)
    else:
        print(_fmt_error(summary), flush=True)
        if summary.get("run_dir"):
            print(f"run record: {summary['run_dir']}", flush=True)
    return code


# ----------------------------------------------------------------------------- CLI
def _pose(text: str):
    parts = text.split(",")
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected x,z,phi_deg, got {text!r}") from None
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"expected three finite numbers x,z,phi_deg, got "
                                         f"{text!r}")
    return vals


def register(subparsers) -> None:
    p = subparsers.add_parser("hil", help="closed-loop HIL homing against a simulator process",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", metavar="FILE", help="scenario YAML (config/scenarios/)")
    p.add_argument("--transport", choices=("can", "mavlink"), default=None)
    p.add_argument("--initial", type=_pose, metavar="X,Z,PHI_DEG",
                   help="start pose (m, m, deg); the target is the origin, heading 0")
    p.add_argument("--landmarks", type=int, metavar="N")
    p.add_argument("--noise-deg", type=float, metavar="DEG", help="bearing noise (std), deg")
    p.add_argument("--outlier-ratio", type=float, metavar="R", help="wrong matches, [0, 1)")
    p.add_argument("--dropout-ratio", type=float, metavar="R", help="missing features, [0, 1)")
    p.add_argument("--seed", type=int)
    p.add_argument("--time-scale", type=float, metavar="S",
                   help="simulated seconds per wall second (both processes)")
    p.add_argument("--bearing-rate", type=float, metavar="HZ")
    p.add_argument("--can-interface", choices=("socketcand", "socketcan"), default=None,
                   help="socketcand served by the node on 127.0.0.1, or kernel SocketCAN")
    p.add_argument("--can-channel", metavar="CH", help="e.g. vcan0")
    p.add_argument("--config", metavar="FILE",
                   help="controller-side tt1d YAML (default: config/hil-<transport>.yaml)")
    p.add_argument("--run-root", metavar="DIR", help="where the run record goes")
    p.add_argument("--record", metavar="FILE",
                   help="record the bus in the simulator: .log/.asc/.blf (CAN) or .tlog")
    p.add_argument("--max-wall-time", type=float, metavar="S")
    p.add_argument("--kill-simulator-at", type=float, metavar="T",
                   help="fault injection: SIGKILL the simulator at loop time T s")
    p.add_argument("--stop-heartbeats-at", type=float, metavar="T",
                   help="fault injection (CAN): the node stops its heartbeats at T s")
    p.add_argument("--refuse-mode", action="store_true",
                   help="fault injection (MAVLink): the vehicle denies GUIDED")
    p.add_argument("--refuse-arm", action="store_true",
                   help="fault injection (MAVLink): arming fails")
    p.add_argument("--mavproxy", action="store_true",
                   help="route the MAVLink link through MAVProxy (vehicle -> MAVProxy -> "
                        "controller; needs MAVProxy installed)")
    p.add_argument("--camera", choices=("bearings", "rendered"), default=None,
                   help="bearings from the simulator's sensor, or images rendered at the "
                        "simulator's true pose through the vision front end")
    p.add_argument("--json", action="store_true", help="print one JSON object at the end")
    p.set_defaults(func=hil_main)
