"""A client of the recording daemon's control socket that stays attached.

It subscribes to the daemon's snapshot stream, keeps the newest snapshot, hands over every event
exactly once (by sequence number, across reconnects), and sends commands. When the connection
drops it reconnects on its own, asking for the events it missed; a daemon that restarted (a new
``run_id``) starts the count afresh. User interfaces build on this; it imports no UI toolkit.
"""

from __future__ import annotations

import enum
import itertools
import json
import logging
import queue
import socket
import threading
import time
from concurrent.futures import Future
from pathlib import Path

from app.frontends.control import encode
from app.recording.snapshot import Event, Snapshot

log = logging.getLogger(__name__)

RECONNECT_MIN_S = 0.1
RECONNECT_MAX_S = 1.0


class ConnectionStatus(enum.StrEnum):
    CONNECTING = "connecting"  # no connection made yet
    CONNECTED = "connected"
    DISCONNECTED = "disconnected"  # it was connected; reconnecting


class NotConnectedError(RuntimeError):
    """No connection to the daemon right now: the command was not sent."""


class DaemonClient:
    """Attached to the daemon at ``path``; ``status`` says whether it is (:class:`ConnectionStatus`)."""

    def __init__(self, path: Path, *, rate_hz: float = 15.0, on_change=None):
        self.path = Path(path)
        self.rate_hz = rate_hz
        self.on_change = on_change  # called from the client's thread after each snapshot or event
        self.status = ConnectionStatus.CONNECTING
        self.last_error = ""
        self.hello: dict | None = None
        self.snapshot: Snapshot | None = None
        self.connections = 0  # how many times a connection was made (a reconnect makes it > 1)
        self._events: queue.Queue[Event] = queue.Queue()
        self._last_seq = 0
        self._run_id: str | None = None
        self._sock: socket.socket | None = None
        self._send_lock = threading.Lock()
        self._ids = itertools.count(1)
        self._pending: dict[int, Future] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="daemon-client", daemon=True)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "DaemonClient":
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        sock = self._sock
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        self._thread.join(2.0)

    @property
    def is_connected(self) -> bool:
        return self.status == ConnectionStatus.CONNECTED

    # ------------------------------------------------------------------ using it
    def send(self, cmd: str, **args) -> Future:
        """Sends a request now, from the caller's thread; the future resolves with the reply."""
        sock = self._sock
        if sock is None or self.status != ConnectionStatus.CONNECTED:
            raise NotConnectedError(f"not connected to the daemon at {self.path} ({self.last_error or self.status})")
        request_id = next(self._ids)
        future: Future = Future()
        self._pending[request_id] = future
        try:
            with self._send_lock:
                sock.sendall(encode({"cmd": cmd, "id": request_id, **args}))
        except OSError as exc:
            self._pending.pop(request_id, None)
            raise NotConnectedError(f"sending {cmd!r} failed: {exc.strerror or exc}") from None
        return future

    def request(self, cmd: str, timeout: float = 5.0, **args) -> dict:
        """Sends and waits for the reply."""
        return self.send(cmd, **args).result(timeout)

    def pop_events(self) -> list[Event]:
        out = []
        while True:
            try:
                out.append(self._events.get_nowait())
            except queue.Empty:
                return out

    def wait_until(self, predicate, timeout: float) -> bool:
        """Polls ``predicate(client)`` until true (for scripts and tests)."""
        deadline = time.monotonic() + timeout
        while not predicate(self):
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)
        return True

    # ------------------------------------------------------------------ the reading thread
    def _run(self) -> None:
        delay = RECONNECT_MIN_S
        while not self._stop.is_set():
            try:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                sock.settimeout(2.0)
                sock.connect(str(self.path))
            except OSError as exc:
                sock.close()
                self.last_error = (f"no daemon at {self.path}" if isinstance(exc, (FileNotFoundError,
                                                                                     ConnectionRefusedError))
                                   else f"cannot connect to {self.path}: {exc.strerror or exc}")
                self._set_status(ConnectionStatus.CONNECTING if self.connections == 0 else ConnectionStatus.DISCONNECTED)
                self._stop.wait(delay)
                delay = min(RECONNECT_MAX_S, delay * 2)
                continue
            delay = RECONNECT_MIN_S
            try:
                self._serve(sock)
            except (OSError, ValueError) as exc:
                self.last_error = f"connection lost: {exc}"
            finally:
                self._sock = None
                sock.close()
                for future in self._pending.values():
                    if not future.done():
                        future.set_exception(NotConnectedError("the connection closed before the reply"))
                self._pending.clear()
            if not self._stop.is_set():
                self.last_error = self.last_error or "the daemon closed the connection"
                self._set_status(ConnectionStatus.DISCONNECTED)
                self._stop.wait(RECONNECT_MIN_S)

    def _serve(self, sock: socket.socket) -> None:
        sock.settimeout(None)
        reader = sock.makefile("rb")
        sock.sendall(encode({"cmd": "hello", "id": 0}))
        hello = json.loads(reader.readline() or b"null")
        if not isinstance(hello, dict) or not hello.get("ok"):
            raise ValueError(f"unexpected hello reply: {hello!r}")
        if hello.get("run_id") != self._run_id:  # a new daemon run: its events count from 1
            self._run_id = hello.get("run_id")
            self._last_seq = 0
        self.hello = hello
        sock.sendall(encode({"cmd": "subscribe", "id": 0, "rate_hz": self.rate_hz, "since": self._last_seq}))
        self._sock = sock
        self.connections += 1
        self.last_error = ""
        self._set_status(ConnectionStatus.CONNECTED)
        for line in reader:
            if self._stop.is_set():
                return
            message = json.loads(line)
            kind = message.get("type")
            if kind == "snapshot":
                self.snapshot = Snapshot.from_wire(message)
            elif kind == "event":
                event = Event.from_wire(message)
                if event.seq <= self._last_seq:
                    continue  # already handed over (a reconnect's replay)
                self._last_seq = event.seq
                self._events.put(event)
            elif kind == "reply":
                future = self._pending.pop(message.get("id"), None) if message.get("id") else None
                if future is not None and not future.done():
                    future.set_result(message)
                continue
            if self.on_change is not None:
                self.on_change()
        self.last_error = "the daemon closed the connection"

    def _set_status(self, status: ConnectionStatus) -> None:
        if status != self.status:
            self.status = status
            if self.on_change is not None:
                self.on_change()
