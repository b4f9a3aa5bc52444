"""Interoperability with software nobody here wrote: the `odrive-can` package (test extra),
across processes, over the project's socketcand endpoint with python-can's stock
``socketcand`` interface (127.0.0.1 only).

(a) odrive-can's ``ODriveCAN`` client drives the HIL node (``python -m hil_sim.can_node``,
    firmware 0.6); (b) the project's ODrive driver drives two of odrive-can's
    ``ODriveCANMock`` axes (a separate process) through ``python -m
    hil_sim.socketcand_server``. Every wait is bounded; every process is killed in
    teardown.
"""

from __future__ import annotations

import asyncio
import json
import logging
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import can
import pytest

from drivers import cansimple as cs
from drivers.config import CanTransportConfig
from drivers.odrive_can import OdriveCanDriver
from firmware_py.core.robot import RobotConfig

pytest.importorskip("odrive_can", reason="odrive-can (test extra) not installed")
from odrive_can.odrive import DriveError, ODriveCAN

pytestmark = pytest.mark.hil

ROOT = Path(__file__).resolve().parents[1]


def socketcand_bus(port: int) -> can.BusABC:
    return can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="vcan0",
                   tcp_tune=True)


def first_line(proc: subprocess.Popen, timeout: float = 20.0) -> str:
    """The process' first stdout line, within timeout."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if line:
            return line.strip()
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    raise AssertionError(f"no output within {timeout} s (exit {proc.poll()})")


@pytest.fixture
def processes():
    made = []

    def start(args):
        p = subprocess.Popen([sys.executable, *args], cwd=ROOT, stdout=subprocess.PIPE,
                             stderr=subprocess.DEVNULL, text=True)
        made.append(p)
        return p

    yield start
    for p in made:
        if p.poll() is None:
            p.kill()
        p.wait(10)


# ------------------------------------------------- (a) odrive-can's client, our node


async def reach_state(drv: ODriveCAN, state: str, timeout: float = 5.0) -> int:
    """Request ``state`` with odrive-can's client until its heartbeat reports it; the
    number of requests sent. odrive-can's own ``set_axis_state`` gives up after 1 s of
    wall time, which a loaded CI machine can exceed between two 0.1 s heartbeats."""
    deadline = time.monotonic() + timeout
    sent = 0
    while time.monotonic() < deadline:
        drv.set_axis_state_no_wait(state)
        sent += 1
        resend = time.monotonic() + 1.0
        while time.monotonic() < min(resend, deadline):
            if drv.axis_state == state:
                return sent
            await asyncio.sleep(0.02)
    raise TimeoutError(f"axis state {state} not reported within {timeout} s ({sent} requests)")


async def request_encoder_estimates(drv: ODriveCAN) -> dict:
    """odrive-can's ``get_encoder_estimates`` (an RTR request), made safe from a race in
    the client (2.1.0): its message handler takes every frame with the requested ID as
    the response, into a queue of one, until the request's ``finally`` clears the ID. The
    node's 10 ms cyclic estimates share that ID, so when frames queue up behind a stalled
    event loop (a loaded machine; CI hit it), the handler blocks on the full queue for
    good: no heartbeat is read again and every state wait times out. The event loop is
    stalled here on purpose (50 ms, five cyclic frames) so that the race happens on every
    run; then the stale responses are taken out until the handler runs again."""
    time.sleep(0.05)
    answer = await drv.get_encoder_estimates()
    for _ in range(3):
        while not drv._response_queue.empty():
            drv._response_queue.get_nowait()
        await asyncio.sleep(0.02)
    await asyncio.wait_for(drv.wait_for_heartbeat(), 2.0)
    return answer


async def drive_the_node_with_odrive_can(bus: can.BusABC) -> dict:
    cyclic = []
    drv = ODriveCAN(axis_id=0, can_bus=bus)
    drv.feedback_callback = lambda msg, _: cyclic.append(dict(msg.data))
    out = {}
    try:
        await asyncio.wait_for(drv.start(), 10)
        drv.clear_errors()
        await drv.wait_for_heartbeat()
        await drv.wait_for_heartbeat()
        drv.check_errors()
        out["start_state"] = str(drv.axis_state)
        drv.set_controller_mode("VELOCITY_CONTROL", "VEL_RAMP")
        out["requests"] = [await reach_state(drv, "CLOSED_LOOP_CONTROL")]
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.0:
            drv.set_input_vel(2.0)
            await asyncio.sleep(0.05)
        out["cyclic"] = cyclic[-1]
        out["cyclic_count"] = len(cyclic)
        out["requested"] = await request_encoder_estimates(drv)
        out["requests"].append(await reach_state(drv, "IDLE"))
        out["idle_state"] = str(drv.axis_state)
        # closed loop again, then silence: the node's watchdog (0.5 s) disarms the axis
        drv.clear_errors()
        out["requests"].append(await reach_state(drv, "CLOSED_LOOP_CONTROL"))
        await asyncio.sleep(0.8)
        await drv.wait_for_heartbeat()
        out["after_silence"] = {k: str(v) for k, v in drv._last_heartbeat.data.items()}
        try:
            drv.check_errors()
        except DriveError as exc:
            out["drive_error"] = str(exc)
    finally:
        drv.stop()
    return out


def test_odrive_can_client_drives_the_hil_node(processes):
    node = processes(["-m", "hil_sim.can_node", "--port", "0", "--duration", "120"])
    ready = json.loads(first_line(node))
    assert ready["event"] == "ready"
    bus = socketcand_bus(ready["port"])
    try:
        out = asyncio.run(asyncio.wait_for(drive_the_node_with_odrive_can(bus), 40))
    finally:
        bus.shutdown()
    assert out["start_state"] == "IDLE"
    assert out["cyclic_count"] > 50  # 10 ms estimates, taken through its callback
    assert out["cyclic"]["Vel_Estimate"] == pytest.approx(2.0, abs=0.05)
    assert out["requested"]["Vel_Estimate"] == pytest.approx(2.0, abs=0.05)
    assert out["idle_state"] == "IDLE"
    assert out["after_silence"]["Axis_State"] == "IDLE"
    assert out["after_silence"]["Axis_Error"] == "WATCHDOG_TIMER_EXPIRED"  # the 0.6 name
    assert out["drive_error"] == "Axis Error: WATCHDOG_TIMER_EXPIRED"
    node.terminate()
    stats = next(json.loads(ln) for ln in node.stdout if '"exit"' in ln)
    c = stats["counters"]
    assert c["answered_Get_Encoder_Estimates"] >= 1  # its request, a zero-length frame
    assert c["rx_Set_Axis_State"] >= 3 and c.get("garbage", 0) == 0
    assert stats["left_error"] == cs.ODriveError.WATCHDOG_TIMER_EXPIRED


# ------------------------------------------------- (b) our driver, odrive-can's mock

MOCKS = textwrap.dedent("""
    import asyncio, logging, sys
    import can
    from odrive_can.mock import ODriveCANMock
    logging.basicConfig(level=logging.ERROR)
    def bus():
        return can.Bus(interface="socketcand", host="127.0.0.1", port=int(sys.argv[1]),
                       channel="vcan0", tcp_tune=True)
    async def main():
        mocks = [ODriveCANMock(axis_id=n, can_bus=bus()) for n in (0, 1)]
        print("MOCKS", flush=True)
        async with asyncio.TaskGroup() as tg:
            for m in mocks:
                tg.create_task(m.main())
    asyncio.run(main())
""")
MOCK_HEARTBEAT = 0.2   # s, ODriveCANMock.heartbeat_loop
POLL = 0.02            # s, the loop period here (50 Hz)


def test_the_driver_drives_odrive_cans_mock(processes):
    server = processes(["-m", "hil_sim.socketcand_server", "--port", "0"])
    port = int(first_line(server).split()[2])
    mocks = processes(["-c", MOCKS, str(port)])
    assert first_line(mocks) == "MOCKS"
    logging.getLogger("can").setLevel(logging.ERROR)
    sniffer = socketcand_bus(port)
    # three heartbeat periods (0.4 s is four of the firmware's default 0.1 s)
    cfg = CanTransportConfig(port=port, heartbeat_timeout=round(3 * MOCK_HEARTBEAT, 3))
    robot = RobotConfig()
    drv = OdriveCanDriver(cfg, robot)
    drv.open()
    seen: dict[str, float] = {}
    gaps: list[float] = []

    def run(seconds, v=0.0, until=None):
        end = time.monotonic() + seconds
        fb = None
        while time.monotonic() < end:
            now = time.monotonic()
            fb = drv.poll(now)
            for a in (drv.left, drv.right):
                if a.last_hb is not None and seen.get(a.name) != a.last_hb:
                    if a.name in seen:
                        gaps.append(a.last_hb - seen[a.name])
                    seen[a.name] = a.last_hb
            if not fb.ready and drv.mode != "faulted":
                drv.arm(now)
            drv.send_velocity(v, 0.0, now)
            if until is not None and until(fb):
                return fb
            time.sleep(max(0.0, POLL - (time.monotonic() - now)))
        return fb

    try:
        fb = run(10.0, until=lambda fb: fb.ready)  # the mock takes 0.5 s per state change
        assert fb.ready and fb.error is None, fb.error
        fb = run(2.5, v=0.2)
        assert fb.ready and fb.error is None, fb.error
        assert fb.v == pytest.approx(0.2, abs=0.01) and fb.w == pytest.approx(0.0, abs=0.01)
        assert fb.wheel_pos[0] > 0.1 and fb.wheel_pos[1] > 0.1  # it rolled forward
        drv.stop()
        states: dict[int, int] = {}
        end = time.monotonic() + 5
        while time.monotonic() < end and states != {0: cs.AxisState.IDLE, 1: cs.AxisState.IDLE}:
            m = sniffer.recv(0.1)
            if m is not None and m.arbitration_id & 0x1F == cs.Cmd.HEARTBEAT:
                states[m.arbitration_id >> 5] = m.data[4]
        assert states == {0: cs.AxisState.IDLE, 1: cs.AxisState.IDLE}
    finally:
        drv.close()
        sniffer.shutdown()
    # the heartbeat-timeout margin: the longest gap seen at this loop rate
    assert len(gaps) > 10
    margin = cfg.heartbeat_timeout - max(gaps)
    print(f"heartbeat gaps: max {max(gaps):.3f} s over {len(gaps)}, timeout "
          f"{cfg.heartbeat_timeout} s, margin {margin:.3f} s")
    assert max(gaps) >= MOCK_HEARTBEAT - POLL and margin > POLL
