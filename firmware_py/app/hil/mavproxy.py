"""MAVProxy between the vehicle and the controller (``tt1d hil --mavproxy``).

```
vehicle udpout:127.0.0.1:A ──> MAVProxy --master=udpin:127.0.0.1:A
                                MAVProxy --out=udpout:127.0.0.1:B ──> controller udpin:B
```

`mavproxy_command` finds it, `mavproxy_args` is its headless command line (it runs as a
`processes.RouterProcess`), `wait_for_vehicle_heartbeat` checks the route before the
controller takes port B.
"""

from __future__ import annotations

import importlib.util
import socket
import sys
import time
from pathlib import Path


def mavproxy_command() -> list[str] | None:
    """How to start MAVProxy with this interpreter (``python -m MAVProxy.mavproxy``), or
    None when it is not installed. The module, not the ``mavproxy.py`` script: under
    pyenv the script on PATH can be a shell shim."""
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


def wait_for_vehicle_heartbeat(port: int, system_id: int, timeout: float,
                               alive=lambda: True) -> bool:
    """Listen on 127.0.0.1:``port`` (the controller's port, before the controller binds
    it) until a HEARTBEAT of ``system_id`` arrives: the route through MAVProxy works.
    False after ``timeout`` wall s or as soon as ``alive()`` is False."""
    # here, not at the top: `tt1d hil` over CAN imports this module and loads no pymavlink
    from drivers.mavlink_protocol import ensure_mavlink2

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
