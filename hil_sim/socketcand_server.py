"""A small socketcand-protocol server: the simulator's own CAN bus endpoint.

Where the kernel has no SocketCAN (no vcan), the simulator serves the bus itself so that
the controller and the simulated base both use python-can's stock ``socketcand``
interface (``can.Bus(interface="socketcand", host="127.0.0.1", port=..., channel="vcan0")``).

Behaviour (matches python-can 4.x ``can/interfaces/socketcand/socketcand.py``):

* Handshake, each reply in its own write: on accept the server sends ``< hi >``; the
  client sends ``< open CHANNEL >`` -> ``< ok >``; ``< rawmode >`` -> ``< ok >``. The
  client reads each of these with one ``recv`` and compares exactly, so nothing else may
  share a TCP segment with them: frames for a client that has just been sent its last
  ``< ok >`` are queued (not dropped) for ``settle_s`` and only then written.
* Bus semantics like a vcan: a frame a client sends (``< send ID LEN B0 B1 ... >``, bytes
  in hex without padding) goes to every *other* joined client on the same channel name,
  never back to the sender. Clients on different channel names are different buses.
* Frames to clients: ``< frame ID SEC.USEC HEXDATA >``: ID with 3 hex digits for a
  standard id, 8 for an extended one; SEC.USEC is the server's receive time (wall clock,
  s); data bytes run together in hex.
* Malformed input is counted and dropped (a client that breaks the handshake or sends
  an unterminated message longer than `MAX_MESSAGE` is disconnected); a client that
  stops reading is dropped once its output queue exceeds ``max_out_bytes``.

Everything runs in one thread around a `selectors` loop; `start()` runs it in the
background, `serve_forever()` in the caller's thread. Network: 127.0.0.1 by default.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import selectors
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

log = logging.getLogger(__name__)

DEFAULT_PORT = 29536
MAX_MESSAGE = 512  # bytes between '<' and '>' before a client is considered broken


@dataclass
class _Client:
    sock: socket.socket
    addr: tuple
    phase: str = "open"  # open -> rawmode -> settling -> joined
    channel: str = ""
    inbuf: bytes = b""
    outbuf: bytearray = field(default_factory=bytearray)
    pending: list[bytes] = field(default_factory=list)
    settle_deadline: float = 0.0
    writing: bool = False


def format_frame(arb_id: int, extended: bool, data: bytes, stamp: float) -> bytes:
    """One ``< frame ... >`` message as sent to clients."""
    sec = int(stamp)
    usec = min(int(round((stamp - sec) * 1e6)), 999_999)
    ident = f"{arb_id & 0x1FFFFFFF:08X}" if extended else f"{arb_id & 0x7FF:03X}"
    return f"< frame {ident} {sec}.{usec:06d} {bytes(data).hex().upper()} >".encode("ascii")


def parse_send(tokens: list[str]) -> tuple[int, bool, bytes]:
    """Parse the tokens of ``< send ID LEN B0 ... >`` -> (id, extended, data); ValueError."""
    if len(tokens) < 3 or tokens[0] != "send":
        raise ValueError("not a send command")
    ident, length = tokens[1], int(tokens[2], 16)
    extended = len(ident) == 8
    arb_id = int(ident, 16)
    if arb_id < 0 or arb_id > (0x1FFFFFFF if extended else 0x7FF):
        raise ValueError(f"id {ident} out of range")
    if not 0 <= length <= 8:
        raise ValueError(f"length {length} is not 0..8")
    raw = tokens[3:]
    if len(raw) != length or any(not 1 <= len(b) <= 2 for b in raw):
        raise ValueError(f"{len(raw)} data bytes for length {length}")
    return arb_id, extended, bytes(int(b, 16) for b in raw)


class SocketcandServer:
    """A socketcand-protocol CAN bus on TCP (see the module docstring).

    host, port: listening address (port 0: ephemeral, read `port` after `start`).
    settle_s:   delay, s, between a client's last handshake ``< ok >`` and its first frame.
    clock:      wall clock (s) used for frame time stamps.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *,
                 settle_s: float = 0.05, max_out_bytes: int = 1 << 20,
                 clock: Callable[[], float] = time.time):
        self.host = host
        self.port = int(port)
        self.settle_s = float(settle_s)
        self.max_out_bytes = int(max_out_bytes)
        self.clock = clock
        self.stats = {"accepted": 0, "joined": 0, "disconnected": 0, "frames_in": 0,
                      "frames_out": 0, "bad_messages": 0, "dropped_slow": 0}
        self._listener: socket.socket | None = None
        self._sel: selectors.DefaultSelector | None = None
        self._clients: dict[int, _Client] = {}
        self._thread: threading.Thread | None = None
        self._running = False
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None

    # lifecycle -----------------------------------------------------------------------

    def bind(self) -> "SocketcandServer":
        """Open the listening socket (idempotent); sets `port`."""
        if self._listener is not None:
            return self
        lst = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        lst.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            lst.bind((self.host, self.port))
            lst.listen(16)
        except OSError:
            lst.close()
            raise
        lst.setblocking(False)
        self._listener = lst
        self.port = lst.getsockname()[1]
        self._sel = selectors.DefaultSelector()
        self._sel.register(lst, selectors.EVENT_READ, "listen")
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._running = True
        return self

    def start(self) -> "SocketcandServer":
        """Bind and serve in a daemon thread."""
        self.bind()
        self._thread = threading.Thread(target=self._serve, name="socketcand-server",
                                        daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        """Bind and serve in the calling thread until `stop`."""
        self.bind()
        self._serve()

    def stop(self, timeout: float = 2.0) -> None:
        """Stop serving and close every socket."""
        self._running = False
        if self._wake_w is not None:
            with contextlib.suppress(OSError):
                self._wake_w.send(b"x")
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)
            self._thread = None

    def __enter__(self) -> "SocketcandServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # the loop ------------------------------------------------------------------------

    def _serve(self) -> None:
        if self._sel is None:
            raise RuntimeError("bind() before serving")
        try:
            while self._running:
                timeout = 0.5
                now = time.monotonic()
                for c in list(self._clients.values()):
                    if c.phase == "settling":
                        timeout = min(timeout, max(0.0, c.settle_deadline - now))
                for key, events in self._sel.select(timeout):
                    if key.data == "listen":
                        self._accept()
                    elif key.data == "wake":
                        with contextlib.suppress(OSError):
                            self._wake_r.recv(64)
                    else:
                        client = self._clients.get(key.fd)
                        if client is None:
                            continue
                        if events & selectors.EVENT_READ:
                            self._on_readable(client)
                        if events & selectors.EVENT_WRITE and key.fd in self._clients:
                            self._flush(client)
                self._advance_settling()
        finally:
            self._close_all()

    def _close_all(self) -> None:
        for c in list(self._clients.values()):
            self._drop(c, count=False)
        for s in (self._listener, self._wake_r, self._wake_w):
            if s is not None:
                with contextlib.suppress(OSError):
                    s.close()
        if self._sel is not None:
            self._sel.close()
        self._listener = self._wake_r = self._wake_w = None

    def _accept(self) -> None:
        try:
            sock, addr = self._listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            log.warning("accept failed: %s", exc)
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        client = _Client(sock=sock, addr=addr)
        self._clients[sock.fileno()] = client
        self._sel.register(sock, selectors.EVENT_READ, "client")
        self.stats["accepted"] += 1
        self._write(client, b"< hi >")

    def _drop(self, client: _Client, count: bool = True) -> None:
        fd = client.sock.fileno()
        if self._clients.pop(fd, None) is None:
            return
        with contextlib.suppress(KeyError, ValueError, OSError):
            self._sel.unregister(client.sock)
        with contextlib.suppress(OSError):
            client.sock.close()
        if count:
            self.stats["disconnected"] += 1

    def _on_readable(self, client: _Client) -> None:
        try:
            chunk = client.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(client)
            return
        if not chunk:
            self._drop(client)
            return
        client.inbuf += chunk
        while client.inbuf and client.sock.fileno() in self._clients:
            start = client.inbuf.find(b"<")
            if start < 0:
                self.stats["bad_messages"] += 1
                client.inbuf = b""
                break
            if start > 0:
                if client.inbuf[:start].strip():
                    self.stats["bad_messages"] += 1
                client.inbuf = client.inbuf[start:]
            end = client.inbuf.find(b">")
            if end < 0:
                if len(client.inbuf) > MAX_MESSAGE:
                    self.stats["bad_messages"] += 1
                    self._drop(client)
                break
            message = client.inbuf[1:end]
            client.inbuf = client.inbuf[end + 1:]
            self._on_message(client, message)

    def _on_message(self, client: _Client, message: bytes) -> None:
        try:
            tokens = message.decode("ascii").split()
        except UnicodeDecodeError:
            tokens = []
        if client.phase == "open":
            if len(tokens) == 2 and tokens[0] == "open":
                client.channel = tokens[1]
                client.phase = "rawmode"
                self._write(client, b"< ok >")
            else:
                self.stats["bad_messages"] += 1
                self._drop(client)
            return
        if client.phase == "rawmode":
            if tokens == ["rawmode"]:
                client.phase = "settling"
                client.settle_deadline = time.monotonic() + self.settle_s
                self.stats["joined"] += 1
                self._write(client, b"< ok >")
            else:
                self.stats["bad_messages"] += 1
                self._drop(client)
            return
        # settling or joined: raw mode
        if tokens and tokens[0] == "send":
            try:
                arb_id, extended, data = parse_send(tokens)
            except ValueError:
                self.stats["bad_messages"] += 1
                return
            self.stats["frames_in"] += 1
            self._broadcast(client, format_frame(arb_id, extended, data, self.clock()))
        elif tokens == ["echo"]:
            if client.phase == "joined":
                self._write(client, b"< echo >")
        else:
            self.stats["bad_messages"] += 1

    def _broadcast(self, sender: _Client, frame: bytes) -> None:
        for other in list(self._clients.values()):
            if other is sender or other.channel != sender.channel:
                continue
            if other.phase == "joined":
                self.stats["frames_out"] += 1
                self._write(other, frame)
            elif other.phase == "settling":
                other.pending.append(frame)

    def _advance_settling(self) -> None:
        now = time.monotonic()
        for c in list(self._clients.values()):
            if c.phase == "settling" and now >= c.settle_deadline and not c.outbuf:
                c.phase = "joined"
                pending, c.pending = c.pending, []
                for frame in pending:
                    self.stats["frames_out"] += 1
                    self._write(c, frame)

    def _write(self, client: _Client, data: bytes) -> None:
        client.outbuf += data
        if len(client.outbuf) > self.max_out_bytes:
            self.stats["dropped_slow"] += 1
            self._drop(client)
            return
        self._flush(client)

    def _flush(self, client: _Client) -> None:
        try:
            while client.outbuf:
                n = client.sock.send(client.outbuf)
                del client.outbuf[:n]
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            self._drop(client)
            return
        want_write = bool(client.outbuf)
        if want_write != client.writing:
            client.writing = want_write
            events = selectors.EVENT_READ | (selectors.EVENT_WRITE if want_write else 0)
            try:
                self._sel.modify(client.sock, events, "client")
            except (KeyError, ValueError, OSError):
                self._drop(client)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Serve a CAN bus over the socketcand protocol.")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="0: ephemeral")
    args = parser.parse_args(argv)
    server = SocketcandServer(args.host, args.port)
    try:
        server.bind()
    except OSError as exc:
        print(f"cannot listen on {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 2

    def _term(signum, frame):
        server.stop()

    signal.signal(signal.SIGTERM, _term)
    signal.signal(signal.SIGINT, _term)
    print(f"LISTENING {server.host} {server.port}", flush=True)
    server.serve_forever()
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
