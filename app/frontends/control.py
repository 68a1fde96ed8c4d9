"""The recording daemon's control socket: the one interface every client uses.

A Unix stream socket readable and writable by its owner only (0600, created under a 0077 umask so
there is no window with wider permissions). One JSON object per line in each direction. Requests
are ``{"cmd": "<name>", "id": <any>, <arguments>}`` (the table in :mod:`app.commands`); every line
the daemon writes has a ``type``:

- ``reply``: the answer to one request (``ok``, the request's ``id``, ``cmd``, and its fields, or
  ``error``);
- ``snapshot``: after ``subscribe``, the session's newest snapshot at the requested rate;
- ``event``: after ``subscribe``, every event (message, alert, episode, estop) once, in sequence
  order; ``subscribe`` with ``since`` replays those a reconnecting client missed.

One I/O thread serves every client with non-blocking sockets, so no client can make the daemon
wait: a client that stops reading is dropped once its unsent output passes a bound or its socket takes nothing for
:data:`STALL_TIMEOUT_S`, lines longer
than :data:`MAX_LINE_BYTES` are refused, a client sending requests faster than
:data:`REQUESTS_PER_S` is simply read more slowly, and beyond :data:`MAX_CLIENTS` a connection
gets an error line and is closed.
"""

from __future__ import annotations

import json
import logging
import os
import selectors
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from app.recording.commands import COMMANDS, CommandError, CommandSpec, parse_request
from app.recording.snapshot import EventKind, EventLog, Snapshot

log = logging.getLogger(__name__)

MAX_CLIENTS = 32
MAX_LINE_BYTES = 64 * 1024
# Unsent output beyond which a client counts as not reading and is dropped (about 10 s of a
# 15 Hz snapshot stream).
MAX_PENDING_BYTES = 1024 * 1024
# A subscriber with this much unsent output gets no new snapshot until it catches up (the next
# one replaces it anyway); events are always queued.
SNAPSHOT_SKIP_PENDING_BYTES = 64 * 1024
# A client whose socket accepted nothing for this long while output waited is stuck: dropped.
STALL_TIMEOUT_S = 5.0
REQUESTS_PER_S = 200.0
REQUEST_BURST = 100
IDLE_WAKE_S = 0.05  # how often the I/O thread looks for new events when no snapshot is due
MAX_SOCKET_PATH_BYTES = 107  # sun_path holds 108 bytes with the terminating NUL


class ControlError(RuntimeError):
    """The daemon could not be reached or refused a command."""


class Backend(Protocol):
    """What the socket serves: the recording daemon, or a stand-in in tests."""

    events: EventLog

    def snapshot(self) -> Snapshot: ...

    def execute(self, spec: CommandSpec, args: dict) -> dict: ...


def encode(message: dict) -> bytes:
    return (json.dumps(message, separators=(",", ":"), default=_jsonable, allow_nan=False) + "\n").encode()


def _jsonable(value):
    if hasattr(value, "tolist"):
        return value.tolist()
    if hasattr(value, "to_wire"):
        return value.to_wire()
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "__dict__"):
        return vars(value)
    return str(value)


@dataclass(eq=False)
class _Client:
    sock: socket.socket
    number: int
    inbuf: bytearray = field(default_factory=bytearray)
    outbuf: bytearray = field(default_factory=bytearray)
    subscribed: bool = False
    period_s: float = 1.0 / 15.0
    next_snapshot: float = 0.0
    last_seq: int = 0
    closing: bool = False  # close once the output is flushed
    tokens: float = float(REQUEST_BURST)
    tokens_at: float = 0.0
    want_write: bool = False
    reading: bool = True
    registered: bool = True
    stalled_since: float | None = None  # output waiting and the socket taking none of it since then


class ControlServer:
    """Serves ``backend`` on ``path`` from one background thread."""

    def __init__(self, path: Path, backend: Backend, *, max_clients: int = MAX_CLIENTS,
                 max_pending_bytes: int = MAX_PENDING_BYTES, stall_timeout_s: float = STALL_TIMEOUT_S):
        self.path = Path(path)
        self.backend = backend
        self.max_clients = max_clients
        self.max_pending_bytes = max_pending_bytes
        self.stall_timeout_s = stall_timeout_s
        self._listener: socket.socket | None = None
        self._selector: selectors.DefaultSelector | None = None
        self._clients: dict[int, _Client] = {}
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._numbers = 0
        self._snapshot_cache: tuple[Snapshot | None, bytes] = (None, b"")
        self._event_cache: dict[int, bytes] = {}
        self._flush_deadline = 0.0
        self.dropped_clients = 0  # clients closed for not reading, for tests and logs
        self.refused_clients = 0

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        if len(os.fsencode(self.path)) > MAX_SOCKET_PATH_BYTES:
            raise ControlError(f"control socket path {self.path} is {len(os.fsencode(self.path))} bytes long; Unix "
                               f"sockets allow {MAX_SOCKET_PATH_BYTES}: choose a shorter [daemon].socket_path "
                               "(or --socket)")
        if self.path.exists() or self.path.is_symlink():
            if socket_is_live(self.path):
                raise ControlError(f"{self.path}: another daemon is already listening there")
            self.path.unlink()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old_umask = os.umask(0o077)
        try:
            listener.bind(str(self.path))
        finally:
            os.umask(old_umask)
        os.chmod(self.path, 0o600)
        listener.listen(128)
        listener.setblocking(False)
        self._listener = listener
        self._selector = selectors.DefaultSelector()
        self._selector.register(listener, selectors.EVENT_READ, None)
        self._selector.register(self._wake_r, selectors.EVENT_READ, None)
        self._thread = threading.Thread(target=self._run, name="control-socket", daemon=True)
        self._thread.start()

    def stop(self, *, flush_s: float = 0.5) -> None:
        """Closes every connection (after up to ``flush_s`` to deliver what is queued) and the socket."""
        if self._thread is not None:
            self._flush_deadline = time.monotonic() + flush_s
            self._stop.set()
            self.wake()
            self._thread.join(flush_s + 5.0)
            self._thread = None
        for sock in (self._wake_r, self._wake_w):
            sock.close()
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass

    def wake(self) -> None:
        """Makes the I/O thread look for new events now (e.g. right after an e-stop)."""
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass

    @property
    def client_count(self) -> int:
        return len(self._clients)

    # ------------------------------------------------------------------ the I/O thread
    def _run(self) -> None:
        selector = self._selector
        try:
            while not self._stop.is_set():
                timeout = self._timeout()
                for key, mask in selector.select(timeout):
                    if key.fileobj is self._listener:
                        self._accept()
                    elif key.fileobj is self._wake_r:
                        self._drain_wake()
                    else:
                        client = key.data
                        if mask & selectors.EVENT_READ:
                            self._read(client)
                        if mask & selectors.EVENT_WRITE and client.number in self._clients:
                            self._flush(client)
                self._serve_buffered_requests()
                self._publish()
            self._publish()
            self._drain_before_close()
        except Exception:  # noqa: BLE001 - logged; the recording goes on without its socket
            log.exception("the control socket's I/O thread failed")
        finally:
            for client in list(self._clients.values()):
                self._close(client, None)
            selector.close()
            if self._listener is not None:
                self._listener.close()

    def _timeout(self) -> float:
        timeout = IDLE_WAKE_S
        now = time.monotonic()
        for client in self._clients.values():
            if client.subscribed:
                timeout = min(timeout, client.next_snapshot - now)
            if not client.reading:  # throttled: back when its request budget has refilled
                timeout = min(timeout, (1.0 - client.tokens) / REQUESTS_PER_S)
        return max(0.0, timeout)

    def _drain_wake(self) -> None:
        try:
            while self._wake_r.recv(4096):
                pass
        except (BlockingIOError, InterruptedError):
            pass

    def _drain_before_close(self) -> None:
        deadline = self._flush_deadline
        while any(c.outbuf for c in self._clients.values()) and time.monotonic() < deadline:
            for client in list(self._clients.values()):
                if client.outbuf:
                    self._flush(client)
            time.sleep(0.01)

    def _accept(self) -> None:
        while True:
            try:
                sock, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                log.warning("accepting a control connection failed: %s", exc)
                return
            sock.setblocking(False)
            if len(self._clients) >= self.max_clients:
                self.refused_clients += 1
                try:
                    sock.send(encode({"type": "reply", "ok": False, "error": f"too many clients (at most "
                                      f"{self.max_clients}): connection closed"}))
                except OSError:
                    pass
                sock.close()
                continue
            self._numbers += 1
            client = _Client(sock, self._numbers, tokens_at=time.monotonic())
            self._clients[client.number] = client
            self._selector.register(sock, selectors.EVENT_READ, client)

    def _close(self, client: _Client, why: str | None) -> None:
        if self._clients.pop(client.number, None) is None:
            return
        if why:
            log.info("control client %d closed: %s", client.number, why)
        if client.registered:
            try:
                self._selector.unregister(client.sock)
            except (KeyError, ValueError):
                pass
        client.sock.close()

    def _update_interest(self, client: _Client) -> None:
        if client.closing and not client.outbuf:
            self._close(client, None)
            return
        mask = selectors.EVENT_READ if client.reading and not client.closing else 0
        if client.want_write:
            mask |= selectors.EVENT_WRITE
        try:
            if mask and client.registered:
                self._selector.modify(client.sock, mask, client)
            elif mask:
                self._selector.register(client.sock, mask, client)
                client.registered = True
            elif client.registered:
                self._selector.unregister(client.sock)
                client.registered = False
        except (KeyError, ValueError):
            pass

    def _read(self, client: _Client) -> None:
        try:
            data = client.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._close(client, f"receive failed: {exc}")
            return
        if not data:
            self._close(client, None)
            return
        client.inbuf += data
        self._serve_requests(client)

    def _serve_buffered_requests(self) -> None:
        for client in list(self._clients.values()):
            if not client.reading and not client.closing:
                self._serve_requests(client)

    def _serve_requests(self, client: _Client) -> None:
        now = time.monotonic()
        client.tokens = min(REQUEST_BURST, client.tokens + (now - client.tokens_at) * REQUESTS_PER_S)
        client.tokens_at = now
        reading = True
        while client.number in self._clients and not client.closing:
            newline = client.inbuf.find(b"\n", 0, MAX_LINE_BYTES + 1)
            if newline < 0:
                if len(client.inbuf) > MAX_LINE_BYTES:
                    self._reply_and_close(client, f"request line longer than {MAX_LINE_BYTES} bytes")
                break
            if client.tokens < 1.0:
                reading = False  # over the request rate: read no more until the budget refills
                break
            client.tokens -= 1.0
            line = bytes(client.inbuf[:newline])
            del client.inbuf[: newline + 1]
            if line.strip():
                self._handle_line(client, line)
        if client.number in self._clients and not client.closing and client.reading != reading:
            client.reading = reading
            self._update_interest(client)

    def _reply_and_close(self, client: _Client, error: str) -> None:
        client.inbuf.clear()
        self._queue(client, encode({"type": "reply", "ok": False, "error": error}))
        client.closing = True
        self._flush(client)
        if client.number in self._clients:
            self._update_interest(client)

    def _handle_line(self, client: _Client, line: bytes) -> None:
        request_id = None
        try:
            try:
                request = json.loads(line)
            except (ValueError, UnicodeDecodeError) as exc:
                raise CommandError(f"not valid JSON: {exc}") from None
            if isinstance(request, dict):
                request_id = request.get("id")
            spec, args = parse_request(request)
            if spec.name == "subscribe":
                reply = self._subscribe(client, args)
            else:
                reply = self.backend.execute(spec, args)
            reply = {"type": "reply", "cmd": spec.name, **reply}
        except CommandError as exc:
            reply = {"type": "reply", "ok": False, "error": str(exc)}
        except Exception as exc:  # noqa: BLE001 - a failing command never takes the socket down
            log.exception("control command failed")
            reply = {"type": "reply", "ok": False, "error": f"{type(exc).__name__}: {exc}"}
        if request_id is not None:
            reply["id"] = request_id
        try:
            data = encode(reply)
        except (TypeError, ValueError) as exc:
            data = encode({"type": "reply", "ok": False, "id": request_id,
                           "error": f"reply not serializable: {exc}"})
        self._queue(client, data)
        if client.subscribed and client.number in self._clients:
            self._send_events(client)
        self._flush(client)

    def _subscribe(self, client: _Client, args: dict) -> dict:
        since = args["since"]
        last = self.backend.events.last_seq
        client.subscribed = True
        client.period_s = 1.0 / args["rate_hz"]
        client.next_snapshot = time.monotonic()
        # Without "since", every event still kept is replayed: a new client sees the run's history.
        client.last_seq = 0 if since is None else min(since, last)
        _events, missed = self.backend.events.since(client.last_seq)
        return {"ok": True, "rate_hz": args["rate_hz"], "last_event_seq": last, "events_missed": missed}

    # ------------------------------------------------------------------ output
    def _queue(self, client: _Client, data: bytes) -> None:
        client.outbuf += data
        if len(client.outbuf) > self.max_pending_bytes:
            self._drop(client, f"not reading ({len(client.outbuf)} bytes unsent)")

    def _drop(self, client: _Client, why: str) -> None:
        self.dropped_clients += 1
        self._close(client, f"{why}: dropped")

    def _flush(self, client: _Client) -> None:
        if client.number not in self._clients:
            return
        while client.outbuf:
            try:
                sent = client.sock.send(client.outbuf)
            except (BlockingIOError, InterruptedError):
                now = time.monotonic()
                if client.stalled_since is None:
                    client.stalled_since = now
                elif now - client.stalled_since > self.stall_timeout_s:
                    self._drop(client, f"took no output for {now - client.stalled_since:.1f} s")
                    return
                break
            except (BrokenPipeError, ConnectionResetError):
                self._close(client, None)  # the client went away
                return
            except OSError as exc:
                self._close(client, f"send failed: {exc.strerror or exc}")
                return
            del client.outbuf[:sent]
            client.stalled_since = None
        want_write = bool(client.outbuf)
        if want_write != client.want_write or (client.closing and not client.outbuf):
            client.want_write = want_write
            self._update_interest(client)

    def _send_events(self, client: _Client) -> None:
        events, missed = self.backend.events.since(client.last_seq)
        if missed:
            self._queue(client, encode({"type": "event", "seq": client.last_seq + missed, "kind": EventKind.GAP,
                                        "text": f"{missed} older event(s) no longer kept", "data": {}}))
        for event in events:
            if client.number not in self._clients:
                return
            self._queue(client, self._encoded_event(event))
            client.last_seq = event.seq

    def _encoded_event(self, event) -> bytes:
        cache = self._event_cache
        if len(cache) > 512:
            cache.clear()
        data = cache.get(event.seq)
        if data is None:
            data = cache[event.seq] = encode({"type": "event", **event.to_wire()})
        return data

    def _encoded_snapshot(self) -> bytes:
        snapshot = self.backend.snapshot()
        cached, data = self._snapshot_cache
        if snapshot is not cached:
            data = encode({"type": "snapshot", **snapshot.to_wire()})
            self._snapshot_cache = (snapshot, data)
        return data

    def _publish(self) -> None:
        subscribers = [c for c in self._clients.values() if c.subscribed]
        if not subscribers:
            return
        last_seq = self.backend.events.last_seq
        now = time.monotonic()
        for client in subscribers:
            if client.last_seq < last_seq:
                self._send_events(client)
            if client.number in self._clients and now >= client.next_snapshot:
                if len(client.outbuf) < SNAPSHOT_SKIP_PENDING_BYTES:
                    self._queue(client, self._encoded_snapshot())
                client.next_snapshot = max(client.next_snapshot + client.period_s, now)
            self._flush(client)


# ---------------------------------------------------------------------- clients
def socket_is_live(path: Path) -> bool:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(0.5)
        try:
            sock.connect(str(path))
            return True
        except OSError:
            return False


def connect(path: Path, timeout_s: float) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout_s)
    try:
        sock.connect(str(path))
    except FileNotFoundError:
        sock.close()
        raise ControlError(f"no daemon socket at {path} (is `isr-teleop record --headless` running?)") from None
    except OSError as exc:
        sock.close()
        raise ControlError(f"cannot connect to {path}: {exc.strerror or exc}") from None
    return sock


def send_command(path: Path, cmd: str, timeout_s: float = 5.0, **args) -> dict:
    """One request, one reply: the client side of ``isr-teleop ctl``."""
    if cmd not in COMMANDS or cmd == "subscribe":
        allowed = ", ".join(name for name in COMMANDS if name != "subscribe")
        raise ControlError(f"unknown command {cmd!r}; allowed: {allowed}")
    with connect(path, timeout_s) as sock:
        sock.sendall(encode({"cmd": cmd, **args}))
        reader = sock.makefile("rb")
        for line in reader:
            message = json.loads(line)
            if message.get("type", "reply") == "reply":
                return message
    raise ControlError("the daemon closed the connection without a reply")
