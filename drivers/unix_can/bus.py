"""`unix_can`: a python-can interface whose bus is a `UnixCanHub` socket on this host.

It lets processes share a CAN bus without hardware, root (vcan needs CAP_NET_ADMIN) or network
traffic: `can.Bus(interface="unix_can", channel="/path/to/can.sock")`. python-can finds it through
the `can.interface` entry point of the installed package; `ensure_registered()` adds it to
python-can's interface table for a source tree run without installing.

It behaves like a node on a physical bus: frames from every other node arrive in order; `send()`
with nobody reachable fails (no ACK) and a full transmit path times out; when the hub goes away
(its process stopped or was killed) the next `recv()` raises `CanOperationError` once, the bus is
silent after that and reconnects by itself when a hub serves the path again, as a cable
plugged back in.
"""

from __future__ import annotations

import collections
import errno
import logging
import select
import socket
import threading
import time
from pathlib import Path

import can
from can import BusABC, CanInitializationError, CanOperationError
from can.bus import BusState, CanProtocol

from drivers.unix_can import framing

log = logging.getLogger(__name__)

INTERFACE_NAME = "unix_can"
_RECV_CHUNK = 65536
_READABLE = select.POLLIN | select.POLLPRI | select.POLLHUP | select.POLLERR
_WRITABLE = select.POLLOUT | select.POLLHUP | select.POLLERR


def ensure_registered() -> None:
    """Makes ``interface="unix_can"`` known to python-can when the entry point is not installed
    (python-can reads entry points once, at import): the same table entry the entry point makes."""
    import can.interfaces
    import can.util

    if INTERFACE_NAME in can.interfaces.BACKENDS:
        return
    can.interfaces.BACKENDS[INTERFACE_NAME] = (__name__, UnixCanBus.__name__)
    valid = frozenset(sorted(can.interfaces.BACKENDS))
    can.interfaces.VALID_INTERFACES = valid
    can.util.VALID_INTERFACES = valid  # load_config() checks the name against its own import
    can.VALID_INTERFACES = valid


def _poll_ms(seconds: float | None) -> int | None:
    if seconds is None:
        return None
    return max(0, int(seconds * 1000.0 + 0.999))


class UnixCanBus(BusABC):
    """One node of the bus served at ``channel`` (the hub's socket path).

    ``bitrate``, when given, must be the bus's (a node at the wrong rate sees nothing but errors on
    a real bus; here it is refused with a message). ``receive_own_messages`` delivers this node's
    own frames to its `recv()` too.
    """

    def __init__(self, channel: str | Path, *, bitrate: int | None = None, receive_own_messages: bool = False,
                 connect_timeout_s: float = 1.0, reconnect_interval_s: float = 0.2, fd: bool = False,
                 can_filters=None, **kwargs: object) -> None:
        if channel is None or not str(channel):
            raise CanInitializationError("unix_can needs a channel: the path of the bus's socket")
        self.path = Path(str(channel))
        self.channel = str(channel)
        self.channel_info = f"unix_can {self.path}"
        self._bitrate = None if bitrate is None else int(bitrate)
        self._receive_own = bool(receive_own_messages)
        self._connect_timeout = float(connect_timeout_s)
        self._reconnect_interval = float(reconnect_interval_s)
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self._conn_lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._closed = threading.Event()
        self._rx: collections.deque[can.Message] = collections.deque()
        self._sock: socket.socket | None = None
        self._poller: select.poll | None = None
        self._decoder = framing.FrameDecoder(self.channel)
        self._dead: list[socket.socket] = []  # shut down, closed by the receiving side (see _drop)
        self._receiver_seen = False
        self._next_attempt = 0.0
        self.last_error: str | None = None
        self.reconnects = 0
        try:
            self._sock, self._poller = self._connect()
        except (OSError, framing.CanFramingError, CanOperationError) as exc:
            raise CanInitializationError(
                f"no CAN bus is served at {self.path} ({self._describe(exc)}): start the simulated rig "
                "(`isr-teleop sim-rig`) or name the right socket") from exc
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    # ------------------------------------------------------------------ connection
    @staticmethod
    def _describe(exc: BaseException) -> str:
        if isinstance(exc, FileNotFoundError):
            return "no such socket"
        if isinstance(exc, ConnectionRefusedError):
            return "nothing listens there; its process has stopped"
        if isinstance(exc, OSError):
            return exc.strerror or str(exc)
        return str(exc)

    def _connect(self) -> tuple[socket.socket, select.poll]:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.settimeout(self._connect_timeout)
            sock.connect(str(self.path))
            greeting = b""
            while len(greeting) < framing.GREETING_SIZE:
                chunk = sock.recv(framing.GREETING_SIZE - len(greeting))
                if not chunk:
                    raise CanOperationError("the bus closed the connection before its greeting")
                greeting += chunk
            bitrate = framing.decode_greeting(greeting)
            if self._bitrate is not None and bitrate != self._bitrate:
                raise CanOperationError(f"the bus runs at {bitrate} bit/s, this node at {self._bitrate} bit/s")
            sock.setblocking(False)
        except BaseException:
            sock.close()
            raise
        poller = select.poll()
        poller.register(sock, _READABLE)
        return sock, poller

    def _drop(self, sock: socket.socket, reason: str) -> None:
        """Ends a connection after a failure, from any thread. The socket is shut down at once (a
        thread polling it wakes up) but closed only by the receiving side, so its descriptor is
        never reused under a poll still watching it."""
        with self._conn_lock:
            if self._sock is not sock:
                return
            self._sock = None
            self._poller = None
            self._dead.append(sock)
            self.last_error = reason
            self._next_attempt = time.monotonic()
        self._decoder = framing.FrameDecoder(self.channel)  # a partial record of the old stream is void
        try:
            sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        log.warning("CAN bus at %s lost: %s", self.path, reason)

    def _close_dead(self) -> None:
        with self._conn_lock:
            dead, self._dead = self._dead, []
        for sock in dead:
            sock.close()

    def _reconnect_if_due(self) -> bool:
        """One connection attempt when the last one is old enough; True when connected."""
        now = time.monotonic()
        with self._conn_lock:
            if self._sock is not None:
                return True
            if now < self._next_attempt or self._closed.is_set():
                return False
            self._next_attempt = now + self._reconnect_interval
        try:
            sock, poller = self._connect()
        except (OSError, framing.CanFramingError, CanOperationError) as exc:
            self.last_error = f"reconnect failed: {self._describe(exc)}"
            return False
        with self._conn_lock:
            if self._closed.is_set():
                sock.close()
                return False
            self._sock, self._poller = sock, poller
            self.reconnects += 1
        log.info("CAN bus at %s: connected again", self.path)
        return True

    @property
    def connected(self) -> bool:
        return self._sock is not None

    @property
    def state(self) -> BusState:
        return BusState.ACTIVE if self._sock is not None else BusState.ERROR

    # ------------------------------------------------------------------ receive
    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._rx:
            return self._rx.popleft(), False
        self._receiver_seen = True
        if self._dead:
            self._close_dead()
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._closed.is_set():
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining < 0:
                return None, False
            sock, poller = self._sock, self._poller
            if sock is None:
                if self._reconnect_if_due():
                    continue
                wait = self._reconnect_interval if remaining is None else min(remaining, self._reconnect_interval)
                self._closed.wait(max(wait, 0.0))
                if self._rx:
                    return self._rx.popleft(), False
                continue
            if not poller.poll(_poll_ms(remaining)):
                return (self._rx.popleft(), False) if self._rx else (None, False)
            try:
                chunk = sock.recv(_RECV_CHUNK)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError as exc:
                if self._closed.is_set():
                    break
                reason = f"receive failed: {exc.strerror or exc}"
                self._drop(sock, reason)
                raise CanOperationError(f"CAN bus at {self.path}: {reason}") from exc
            if not chunk:
                if self._closed.is_set():
                    break
                if sock is not self._sock:  # dropped by a failed send meanwhile: already reported there
                    continue
                reason = "the bus closed the connection (its process stopped?)"
                self._drop(sock, reason)
                raise CanOperationError(f"CAN bus at {self.path}: {reason}")
            try:
                messages = self._decoder.feed(chunk)
            except framing.CanFramingError as exc:
                reason = f"malformed data from the bus: {exc}"
                self._drop(sock, reason)
                raise CanOperationError(f"CAN bus at {self.path}: {reason}") from exc
            if messages:
                self._rx.extend(messages)
                return self._rx.popleft(), False
        return None, False

    # ------------------------------------------------------------------ send
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        record = framing.encode_frame(msg, timestamp=time.time())
        with self._send_lock:
            sock = self._sock
            if sock is None and not self._receiver_seen and self._reconnect_if_due():
                sock = self._sock
            if sock is None:
                raise CanOperationError(f"not connected to the CAN bus at {self.path}: no node acknowledges the "
                                        f"frame ({self.last_error or 'connection lost'})")
            deadline = None if timeout is None else time.monotonic() + timeout
            view = memoryview(record)
            sent = 0
            while sent < len(record):
                try:
                    sent += sock.send(view[sent:])
                    continue
                except (BlockingIOError, InterruptedError):
                    pass
                except OSError as exc:
                    reason = ("the bus closed the connection" if exc.errno in (errno.EPIPE, errno.ECONNRESET)
                              else f"send failed: {exc.strerror or exc}")
                    self._drop(sock, reason)
                    raise CanOperationError(f"CAN bus at {self.path}: {reason}") from exc
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    if sent:
                        # Half a record on the stream would garble every later frame: the connection
                        # ends here, and comes back with the next reconnect.
                        self._drop(sock, "transmit timed out in the middle of a frame")
                    raise CanOperationError(f"CAN bus at {self.path}: transmit buffer full for {timeout} s")
                writable = select.poll()
                writable.register(sock, _WRITABLE)
                writable.poll(_poll_ms(remaining))
        if self._receive_own:
            own = framing.decode_record(record, self.channel)
            own.is_rx = False
            self._rx.append(own)

    # ------------------------------------------------------------------ shutdown
    def shutdown(self) -> None:
        self._closed.set()
        with self._conn_lock:
            sock, self._sock, self._poller = self._sock, None, None
            dead, self._dead = self._dead, []
        for s in ([sock] if sock is not None else []) + dead:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            s.close()
        super().shutdown()

    @staticmethod
    def _detect_available_configs() -> list:
        return []  # sockets live wherever their process put them; there is no registry to scan
