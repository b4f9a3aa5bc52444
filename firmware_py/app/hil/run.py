"""One `tt1d hil` run, step by step (docs/hil.md, "A run"):

1. `plan_run`: the scenario, the controller configuration, the ports and the
   preconditions, all checked before anything starts (`UsageError`: exit 2);
2. `HilRun.start_simulator`: MAVProxy when routed, the simulator process, its ready
   event; `HilRun.check_route`: a vehicle heartbeat came through MAVProxy;
3. `HilRun.start_controller`: the configuration with the real ports, the loop, and with
   ``--live`` the Foxglove server (`firmware_py.app.live`);
4. `HilRun.run_loop`: the loop and the monitor thread until done, fault or stop;
5. `HilRun.stop_simulator`: the base comes to rest, the simulator's final report;
6. `HilRun.summarise`, `artefacts.save_run_record`: verdict, summary, run record.

The work directory (the simulator's files and working directory) is removed by `close`
unless a file could not be saved into the run record: then it is kept and its path is
in the summary (``work_dir_kept``). If this process dies without `close` (SIGKILL), the
simulator serves on, lets its base watchdog stop the wheels, then moves the files
listed in ``handoff.json`` into the run record and removes the directory itself
(`hil_sim.handoff`).
"""

from __future__ import annotations

import logging
import shutil
import signal
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from firmware_py.app.hil.artefacts import keep_files, save_in_workdir, save_run_record
from firmware_py.app.hil.controller_config import (
    controller_config_data,
    patch_config,
    validate_controller_config,
)
from firmware_py.app.hil.mavproxy import (
    mavproxy_args,
    mavproxy_command,
    wait_for_vehicle_heartbeat,
)
from firmware_py.app.hil.monitor import Monitor
from firmware_py.app.hil.processes import (
    READY_TIMEOUT,
    RouterProcess,
    SimulatorProcess,
    SimulatorStartError,
    free_udp_port,
)
from firmware_py.app.hil.result import final_truth, loop_summary, verdict
from firmware_py.app.hil.scenario_flags import RUN_FLAGS, SCENE_FLAGS, scenario_of
from firmware_py.app.hil.simulator_command import kernel_can_unavailable, simulator_args
from firmware_py.app.live import LiveError, start_live
from firmware_py.app.output_paths import check_output_dir, check_output_file
from firmware_py.app.rendered import build_rendered_source
from firmware_py.app.usage import UsageError
from firmware_py.app.wiring import build_loop, make_clock
from firmware_py.core.clock import ScaledClock
from hil_sim.scenario import ScenarioError
from hil_sim.truth_udp import TruthPoseReceiver

log = logging.getLogger("tt1d.hil")


JPEG_QUALITY = 80


class _RunError(Exception):
    """A run that cannot go on; the message is the summary's ``error``, ``code`` the
    exit code (1; 2 when the simulator refused its arguments)."""

    def __init__(self, message: str, code: int = 1):
        super().__init__(message)
        self.code = code


def encode_jpeg(image: np.ndarray) -> bytes:
    """A grey or colour image as JPEG bytes (the record's camera channel)."""
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise ValueError("cannot encode the image as JPEG")
    return data.tobytes()


def build_scenario(args):
    """The scenario of the command line: ``--scenario FILE`` (or the defaults) with the
    flags on top (`scenario_flags`; a start pose of its own names it ``custom``). Raises
    UsageError."""
    try:
        extra = {"name": "custom"} if args.initial is not None else {}
        return scenario_of(args, SCENE_FLAGS + RUN_FLAGS, **extra)
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None


@dataclass
class RunPlan:
    """A run checked before anything starts.

    sc:           the `hil_sim.scenario.Scenario`.
    data, cfg_source: the controller's configuration mapping and where it came from.
    cfg:          that configuration patched and validated with a placeholder view.
    bearing_port, mavlink_port: the controller's UDP ports (mavlink_port: MAVLink only).
    router_cmd:   how to start MAVProxy (None: not routed).
    record:       absolute path of the simulator's bus recording (None: none).
    run_root:     where the run record goes (None: the configuration's).
    live:         (host, port) of the live Foxglove server (None: none).
    """

    sc: object
    data: dict
    cfg_source: str
    cfg: object
    bearing_port: int
    mavlink_port: int | None
    router_cmd: list[str] | None
    record: str | None
    run_root: str | None
    live: tuple[str, int] | None = None


def plan_run(args) -> RunPlan:
    """Scenario, controller configuration, ports and preconditions of the command line
    ``args``; raises UsageError (nothing has been started)."""
    sc = build_scenario(args)
    data, cfg_source = controller_config_data(sc, args.config)
    bearing_port = free_udp_port()
    mavlink_port = free_udp_port() if sc.transport == "mavlink" else None
    cfg = validate_controller_config(patch_config(data, sc, bearing_port=bearing_port,
                                                  mavlink_port=mavlink_port,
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
    record = str(check_output_file(args.record, "--record").resolve()) if args.record else None
    if cfg.logging.record:
        check_output_dir(cfg.logging.root_dir, "--run-root" if args.run_root
                         else f"logging.root_dir ({cfg_source})")
    if args.live is not None and not cfg.logging.record:
        raise UsageError("--live needs the run record (logging.record: true)")
    return RunPlan(sc, data, cfg_source, cfg, bearing_port, mavlink_port, router_cmd,
                   record, args.run_root, args.live)


class HilRun:
    """The processes, the loop and the summary of one planned run, in a temporary work
    directory; `close` releases everything whatever happened. ``clock``: simulated time
    at the scenario's scale for the harness's own waits and stamps (the loop gets its
    clock from `make_clock`)."""

    def __init__(self, plan: RunPlan, progress_stream=None):
        self.plan = plan
        self.sc = plan.sc
        self.progress_stream = progress_stream
        self.workdir = Path(tempfile.mkdtemp(prefix="tt1d-hil-"))
        self.clock = ScaledClock(self.sc.time_scale)
        self.sim: SimulatorProcess | None = None
        self.router: RouterProcess | None = None
        self.vehicle_port: int | None = None
        self.receiver = None
        self.rendered = None
        self.built = None
        self.monitor: Monitor | None = None
        self.live = None
        self.keep_workdir = False
        self._old_handlers: dict = {}
        self.summary: dict = {"scenario": self.sc.resolved(), "transport": self.sc.transport,
                              "time_scale": self.sc.time_scale,
                              "controller_config": plan.cfg_source}
        self.wall0 = time.monotonic()

    @property
    def record_dir(self) -> Path | None:
        record = self.built.record if self.built is not None else None
        return record.path if record is not None else None

    def execute(self) -> tuple[int, dict]:
        """(exit code, summary): 0 when the loop ended done within the tolerances."""
        try:
            ready = self.start_simulator()
            self.check_route()
            self.start_controller(ready)
        except _RunError as exc:
            log.error("%s", exc)
            self.summary.update(result="error", success=False, error=str(exc))
            return exc.code, self.summary
        try:
            result, loop_time = self.run_loop()
        except Exception as exc:  # noqa: BLE001 - the simulator's files and truth still count
            log.error("the loop failed: %s: %s", type(exc).__name__, exc)
            if self.monitor is not None:
                self.monitor.stop()
            self.stop_simulator()
            self.summary.update(result="error", success=False,
                                error=f"the loop failed: {type(exc).__name__}: {exc}")
            self.keep_workdir = True
            self.summary["work_dir_kept"] = str(self.workdir)
            save_in_workdir(self.workdir, self.summary)
            return 1, self.summary
        sim_code, router_code = self.stop_simulator()
        success = self.summarise(result, loop_time, sim_code, router_code)
        self.save_record()
        return (0 if success else 1), self.summary

    def save_record(self) -> None:
        """The run record (`save_run_record`); what could not be saved stays in the work
        directory, which is then kept (``record_errors``, ``work_dir_kept``)."""
        if self.record_dir is None:
            return
        errors = save_run_record(self.record_dir, self.workdir, self.sc, self.summary,
                                 self.rendered)
        if errors:
            self.keep_workdir = True
            self.summary.update(record_errors=errors, work_dir_kept=str(self.workdir))
            for line in errors:
                log.error("run record incomplete: %s", line)
            save_in_workdir(self.workdir, self.summary)

    def start_simulator(self) -> dict:
        """MAVProxy (when routed), the true-pose receiver (rendered camera) and the
        simulator process; returns its ready event."""
        plan, sc = self.plan, self.sc
        if plan.router_cmd is not None:
            self.vehicle_port = free_udp_port()
            state_dir = self.workdir / "mavproxy"
            state_dir.mkdir()
            self.router = RouterProcess(mavproxy_args(plan.router_cmd,
                                                      master_port=self.vehicle_port,
                                                      out_port=plan.mavlink_port,
                                                      state_dir=state_dir), self.workdir)
        truth_port = None
        if sc.camera == "rendered":
            # a truth pose older than 0.5 simulated s (arrival on this process's clock): no image
            self.receiver = TruthPoseReceiver("127.0.0.1", 0, timeout=0.5,
                                              clock=self.clock.now)
            truth_port = self.receiver.port
        self.sim = SimulatorProcess(simulator_args(
            sc, plan.cfg, self.workdir, bearing_port=plan.bearing_port,
            mavlink_port=plan.mavlink_port, record=plan.record, vehicle_port=self.vehicle_port,
            truth_port=truth_port), self.workdir)
        try:
            return self.sim.wait_ready(READY_TIMEOUT)
        except SimulatorStartError as exc:
            raise _RunError(str(exc), 2 if exc.bad_config else 1) from None

    def check_route(self) -> None:
        """Through MAVProxy: wait until a heartbeat of the vehicle came through it, on the
        controller's port before the controller binds it."""
        router, sim, plan = self.router, self.sim, self.plan
        if router is None:
            return
        system_id = plan.cfg.transport.mavlink.target_system
        if not wait_for_vehicle_heartbeat(plan.mavlink_port, system_id, READY_TIMEOUT,
                                          alive=lambda: router.alive() and sim.alive()):
            raise _RunError(f"no vehicle heartbeat through MAVProxy within "
                            f"{READY_TIMEOUT:g} s (MAVProxy exit code {router.proc.poll()}): "
                            f"{router.output_tail()}")
        log.info("hil: MAVProxy (pid %d) routes vehicle -> udp %d -> controller udp %d",
                 router.pid, self.vehicle_port, plan.mavlink_port)

    def start_controller(self, ready: dict) -> None:
        """The controller's configuration with the simulator's real ports and the taught
        view (UsageError when invalid), then the loop (`build_loop`) on its clock."""
        plan, sc = self.plan, self.sc
        can_port = ready.get("port") if sc.transport == "can" else None
        cfg = validate_controller_config(patch_config(
            plan.data, sc, bearing_port=plan.bearing_port, mavlink_port=plan.mavlink_port,
            can_port=can_port, view_file=str(self.workdir / "target_view.json"),
            run_root=plan.run_root), plan.cfg_source)
        try:
            clock = make_clock(cfg)
            if self.receiver is not None:
                self.rendered = build_rendered_source(cfg, sc, clock, self.receiver)
                log.info("hil: rendered camera, %d features taught at the target, %g Hz",
                         len(self.rendered.target_frame), sc.render.frame_rate_hz)
            tap = self.rendered.images if self.rendered is not None else None
            rendered, sim = self.rendered, self.sim
            self.built = build_loop(cfg, clock=clock, record_name="hil",
                                    source=rendered.source if rendered else None,
                                    target=rendered.target_frame if rendered else None,
                                    truth=lambda: sim.truth.pose, images=tap,
                                    image_encoder=encode_jpeg if tap else None)
        except Exception as exc:  # noqa: BLE001 - e.g. the bearing port was taken meanwhile
            raise _RunError(f"cannot start the controller: {type(exc).__name__}: {exc}") from None
        if self.record_dir is not None:
            problem = keep_files(self.workdir, self.record_dir)
            if problem:
                log.warning("%s", problem)
        if plan.live is not None:
            try:
                self.live = start_live(self.built.record, plan.live, name="tt1d hil")
            except LiveError as exc:
                raise _RunError(str(exc)) from None
        log.info("hil: %s scenario %r, start (%.2f m, %.2f m, %.1f deg), simulator pid %d, "
                 "time scale %g, record %s", sc.transport, sc.name, *sc.initial, self.sim.pid,
                 sc.time_scale, self.record_dir or "(not recorded)")

    def run_loop(self):
        """The loop with the monitor thread until done, fault or stop (SIGINT / SIGTERM
        ask it to stop); (its result, loop time in simulated s)."""
        loop = self.built.loop

        def on_stop(signum, _frame):
            loop.request_stop(signal.Signals(signum).name)

        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old_handlers[sig] = signal.signal(sig, on_stop)
        self.monitor = Monitor(loop, self.sim, self.sc, stream=self.progress_stream)
        self.monitor.start()
        result = loop.run()
        self.monitor.stop()
        if self.live is not None:
            self.live.stop()
            self.live = None
        return result, self.monitor.loop_time()

    def stop_simulator(self) -> tuple[int | None, int | None]:
        """Let the base come to rest (``settle_time``, simulated s) after the loop sent
        zero and stop, close the controller's transport, then end the simulator (its exit
        event is the final report) and MAVProxy; their exit codes."""
        if self.sim.alive() and self.sc.settle_time > 0:
            self.clock.sleep(self.sc.settle_time)
        self.built.transport.close()
        sim_code = self.sim.finish()
        router_code = self.router.kill() if self.router is not None else None
        return sim_code, router_code

    def summarise(self, result, loop_time, sim_code, router_code) -> bool:
        """Fill the summary (``hil.json``) from the loop and the simulator's ground truth;
        True on success."""
        sim, record_dir = self.sim, self.record_dir
        pose, source = final_truth(sim.truth)
        outcome = verdict(self.sc, result.result, pose)
        self.summary.update(outcome)
        self.summary.update(loop_summary(result, self.built.loop, loop_time))
        self.summary.update({
            "truth_source": source,
            "wall_time_s": time.monotonic() - self.wall0,
            "injected": self.monitor.injected,
            "simulator": {"pid": sim.pid, "exit_code": sim_code, "killed": sim.killed,
                          "final": sim.truth.final, "statustext": sim.truth.statustext,
                          "events": sim.truth.events[-50:]},
            "run_dir": str(record_dir) if record_dir else None,
        })
        if self.router is not None:
            self.summary["mavproxy"] = {"pid": self.router.pid, "exit_code": router_code,
                                        "args": self.router.args}
        if self.rendered is not None:
            self.summary["camera"] = {
                "kind": "rendered", "target_features": len(self.rendered.target_frame),
                "status_counts": dict(self.rendered.source.status_counts),
                "truth_udp": dict(self.receiver.counters)}
        return outcome["success"]

    def close(self) -> None:
        """Stop the monitor, restore the signal handlers, close the transport, kill what
        still runs and remove the work directory."""
        if self.monitor is not None:
            self.monitor.stop()
        if self.live is not None:
            self.live.stop()
        for sig, old in self._old_handlers.items():
            signal.signal(sig, old)
        if self.built is not None:
            self.built.transport.close()
            record = self.built.record
            if record is not None and not record.closed:
                record.close({"result": "error", "error": self.summary.get("error")})
        if self.sim is not None:
            self.sim.kill()
        if self.router is not None:
            self.router.kill()
        if self.receiver is not None:
            self.receiver.close()
        if self.keep_workdir:
            log.warning("simulator logs kept in %s", self.workdir)
        else:
            shutil.rmtree(self.workdir, ignore_errors=True)


def run_hil(args, progress_stream=None) -> tuple[int, dict]:
    """One HIL run of the command line ``args``; returns (exit code, summary). Raises
    UsageError (exit 2)."""
    run = HilRun(plan_run(args), progress_stream)
    try:
        return run.execute()
    finally:
        run.close()
