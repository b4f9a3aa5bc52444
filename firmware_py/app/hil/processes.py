"""The processes `tt1d hil` starts and supervises, and free loopback ports.

* `SimulatorProcess`: ``python -m hil_sim.can_node`` or ``python -m
  hil_sim.mavlink_vehicle`` with this interpreter and the inherited environment, in the
  run's work directory; a reader thread parses its stdout (the `hil_sim.events`
  protocol) into `SimTruth`, the ground truth the loop never sees. `tt1d hil` and
  `tt1d sim` start their simulator through it.
* `RouterProcess`: a helper (MAVProxy) with its output in a file.

Every wait is bounded (wall s); `kill` ends a process whatever state it is in.
"""

from __future__ import annotations

import contextlib
import signal
import socket
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

from hil_sim.events import event_pose, parse_event

READY_TIMEOUT = 30.0      # wall s for the simulator (or the route through MAVProxy) to come up
EXIT_TIMEOUT = 10.0       # wall s for the simulator to exit after SIGTERM


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that was free a moment ago (bind to 0, read, close)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


@dataclass
class SimTruth:
    """What the simulator process reported (ground truth; never given to the loop)."""

    pose: tuple[float, float, float] | None = None   # last status pose (x m, z m, phi rad)
    final: dict | None = None                         # the exit event (the final report)
    ready: dict | None = None                         # the ready event
    events: list = field(default_factory=list)        # every other event (acks, faults, ...)
    statustext: list = field(default_factory=list)    # texts of the statustext events


def file_tail(handle, path: Path, n: int) -> str:
    """The last n characters of a child's log file (flushed first unless closed); ""
    when unreadable."""
    try:
        if not handle.closed:
            handle.flush()
        return path.read_text(encoding="utf-8", errors="replace")[-n:].strip()
    except (OSError, ValueError):
        return ""


class SimulatorStartError(RuntimeError):
    """The simulator did not come up; the message has its own reason (its ``bad_config``
    or ``fault`` event, else the tail of its stderr). ``bad_config``: it refused its
    arguments or files (exit code 2)."""

    def __init__(self, message: str, bad_config: bool = False):
        super().__init__(message)
        self.bad_config = bad_config


class SimulatorProcess:
    """The simulator subprocess (``python -m`` + ``args``); its stdout is copied to
    ``simulator.stdout`` and parsed by a reader thread, its stderr goes to
    ``simulator.stderr`` (both in ``workdir``, also its working directory), or to this
    process's stderr with ``echo_stderr`` (`tt1d sim`, in the foreground)."""

    def __init__(self, args: list[str], workdir: Path, *, echo_stderr: bool = False):
        self.truth = SimTruth()
        self._lock = threading.Lock()
        self._ready = threading.Event()
        self._ended = threading.Event()
        self.bad_lines = 0                    # stdout lines that are not protocol events
        self.killed = False
        self.stdout_path = workdir / "simulator.stdout"
        self.stderr_path = workdir / "simulator.stderr"
        self._out = open(self.stdout_path, "w", encoding="utf-8")  # noqa: SIM115 - closed in finish/kill
        self._err = open(self.stderr_path, "w", encoding="utf-8")  # noqa: SIM115 - closed in finish/kill
        self.args = [sys.executable, "-m", *args]
        self.proc = subprocess.Popen(  # noqa: S603 - this interpreter and a module of ours
            self.args, cwd=str(workdir), stdout=subprocess.PIPE,
            stderr=None if echo_stderr else self._err, stdin=subprocess.DEVNULL, text=True)
        self._reader = threading.Thread(target=self._read, name="hil-sim-reader", daemon=True)
        self._reader.start()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def _read(self) -> None:
        try:
            for line in self.proc.stdout:
                self._out.write(line)
                self._line(line)
        except (OSError, ValueError):
            pass
        finally:
            self._ended.set()
            self._ready.set()

    def _line(self, line: str) -> None:
        event = parse_event(line)
        if event is None:
            self.bad_lines += 1
            return
        name = event["event"]
        with self._lock:
            if name == "ready":
                self.truth.ready = event
                self._ready.set()
            elif name == "status":
                pose = event_pose(event)
                if pose is None:
                    self.bad_lines += 1
                else:
                    self.truth.pose = pose
            elif name == "exit":
                self.truth.final = event
            else:
                self.truth.events.append(event)
                if name == "statustext":
                    self.truth.statustext.append(event.get("text"))

    def wait_ready(self, timeout: float) -> dict:
        """The ready event; raises `SimulatorStartError` when the simulator exits or does
        not come up within ``timeout`` (wall s), with its own reason."""
        ended = self._ready.wait(timeout)     # ready, or its stdout closed (it exits)
        if not ended or self.truth.ready is None:
            code = None
            if ended:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    code = self.proc.wait(5.0)
            self.kill()             # its stdout read to the end, its stderr complete
            with self._lock:
                errors = [e for e in self.truth.events
                          if e["event"] in ("bad_config", "fault")]
            why = (str(errors[-1].get("error")) if errors
                   else self.stderr_tail() or "(nothing on its stderr)")
            when = (f"exited during start-up (exit code {code})" if code is not None
                    else f"did not start within {timeout:g} s")
            raise SimulatorStartError(
                f"the simulator {when}: {why}",
                bad_config=bool(errors) and errors[-1]["event"] == "bad_config")
        return self.truth.ready

    def stderr_tail(self, n: int = 800) -> str:
        return file_tail(self._err, self.stderr_path, n)

    def sigkill(self) -> None:
        """Fault injection: SIGKILL now."""
        if self.alive():
            self.killed = True
            self.proc.kill()

    def signal(self, sig: int) -> None:
        if self.alive():
            self.proc.send_signal(sig)

    def finish(self, timeout: float = EXIT_TIMEOUT) -> int | None:
        """SIGTERM, wait (bounded) for its exit event, SIGKILL if it hangs; exit code."""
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
        with contextlib.suppress(subprocess.TimeoutExpired):  # SIGKILL always ends it
            self.proc.wait(5.0)
        self._ended.wait(2.0)
        self._close_files()

    def _close_files(self) -> None:
        for f in (self._out, self._err):
            with contextlib.suppress(OSError):
                f.close()


class RouterProcess:
    """A helper process (MAVProxy) run in ``workdir`` with its output in
    ``<name>.stdout`` there; killed in `kill`."""

    def __init__(self, args: list[str], workdir: Path, name: str = "mavproxy"):
        self.args = list(args)
        self.stdout_path = workdir / f"{name}.stdout"
        self._out = open(self.stdout_path, "w", encoding="utf-8")  # noqa: SIM115 - closed in kill
        self.proc = subprocess.Popen(  # noqa: S603 - this interpreter and an installed module
            self.args, cwd=str(workdir), stdout=self._out, stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def output_tail(self, n: int = 800) -> str:
        return file_tail(self._out, self.stdout_path, n)

    def kill(self) -> int | None:
        """SIGTERM, SIGKILL after 3 s; its exit code."""
        if self.alive():
            self.proc.terminate()
            try:
                self.proc.wait(3.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        with contextlib.suppress(subprocess.TimeoutExpired):  # SIGKILL always ends it
            self.proc.wait(5.0)
        with contextlib.suppress(OSError):
            self._out.close()
        return self.proc.returncode
