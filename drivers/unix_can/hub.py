"""The medium of a `unix_can` bus: a Unix socket that relays every frame to every other node.

Each node (a `UnixCanBus`, one per process or device) connects to the hub's socket; a frame one
node sends reaches all the others, as on a CAN wire. The hub checks every record it relays, so
one node writing garbage is disconnected instead of corrupting the others' streams. A node that
stops reading loses frames once its backlog passes ``max_backlog_bytes`` (a CAN controller whose
receive buffer overflows), and the rest of the bus goes on. Nothing leaves the host: the socket is
a file, owner-only.
"""

from __future__ import annotations

import errno
import logging
import os
import selectors
import socket
import threading
from dataclasses import dataclass
from pathlib import Path

from drivers.unix_can import framing

log = logging.getLogger(__name__)

# sockaddr_un.sun_path holds 108 bytes on Linux, including the terminating NUL.
MAX_SOCKET_PATH_BYTES = 107


class UnixCanHubError(RuntimeError):
    """The hub cannot serve its socket (path too long, already served, not creatable)."""


@dataclass(frozen=True)
class HubStats:
    nodes: int
    frames_relayed: int  # frames received from one node (each then reaches every other node)
    frames_dropped: int  # deliveries skipped because a node's backlog was full
    nodes_dropped: int  # nodes disconnected for writing malformed records


def check_socket_path(path: Path) -> None:
    if len(os.fsencode(str(path))) > MAX_SOCKET_PATH_BYTES:
        raise UnixCanHubError(f"socket path {path} is longer than {MAX_SOCKET_PATH_BYTES} bytes; "
                              "choose a shorter directory")


def socket_is_served(path: Path, timeout_s: float = 0.5) -> bool:
    """True when something accepts connections at ``path``."""
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(timeout_s)
    try:
        probe.connect(str(path))
        return True
    except OSError:
        return False
    finally:
        probe.close()


class _Node:
    def __init__(self, sock: socket.socket, number: int) -> None:
        self.sock = sock
        self.number = number
        self.inbound = bytearray()
        self.outbound = bytearray()
        self.waiting_to_write = False  # registered for EVENT_WRITE (its backlog did not fit the socket)


class UnixCanHub:
    """Serves one bus at ``path`` from one thread, until `stop()`."""

    def __init__(self, path: str | Path, *, bitrate: int = 1_000_000, max_backlog_bytes: int = 1 << 20) -> None:
        self.path = Path(path)
        self.bitrate = int(bitrate)
        self.max_backlog_bytes = int(max_backlog_bytes)
        self._greeting = framing.encode_greeting(self.bitrate)
        self._listener: socket.socket | None = None
        self._selector: selectors.BaseSelector | None = None
        self._wake_r: int | None = None
        self._wake_w: int | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._nodes: dict[int, _Node] = {}
        self._next_number = 0
        self._relayed = 0
        self._dropped = 0
        self._nodes_dropped = 0

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "UnixCanHub":
        if self._thread is not None:
            return self
        check_socket_path(self.path)
        if self.path.exists() or self.path.is_symlink():
            if socket_is_served(self.path):
                raise UnixCanHubError(f"a CAN bus is already served at {self.path}")
            self.path.unlink()  # left by a process that was killed
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            old_umask = os.umask(0o177)  # owner-only from the first moment
            try:
                listener.bind(str(self.path))
            finally:
                os.umask(old_umask)
            listener.listen(16)
            listener.setblocking(False)
        except OSError as exc:
            listener.close()
            raise UnixCanHubError(f"cannot serve a CAN bus at {self.path}: {exc.strerror or exc}") from exc
        self._listener = listener
        self._selector = selectors.DefaultSelector()
        self._selector.register(listener, selectors.EVENT_READ, None)
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self._selector.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name=f"unix-can-hub {self.path.name}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Disconnects every node (they see the bus go away) and removes the socket."""
        thread = self._thread
        if thread is None:
            return
        self._stop.set()
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass
        thread.join(2.0)
        self._thread = None
        for node in list(self._nodes.values()):
            self._close_node(node)
        if self._selector is not None:
            self._selector.close()
            self._selector = None
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        for fd in (self._wake_r, self._wake_w):
            if fd is not None:
                os.close(fd)
        self._wake_r = self._wake_w = None
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass

    def __enter__(self) -> "UnixCanHub":
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def io_thread_ids(self) -> dict[str, int]:
        thread = self._thread
        return {"unix-can-hub": thread.native_id} if thread is not None and thread.native_id else {}

    def stats(self) -> HubStats:
        with self._lock:
            return HubStats(nodes=len(self._nodes), frames_relayed=self._relayed, frames_dropped=self._dropped,
                            nodes_dropped=self._nodes_dropped)

    # ------------------------------------------------------------------ the relay thread
    def _serve(self) -> None:
        selector = self._selector
        while not self._stop.is_set():
            try:
                events = selector.select(timeout=1.0)
            except OSError:
                if self._stop.is_set():
                    return
                raise
            for key, mask in events:
                if key.data == "wake":
                    try:
                        os.read(self._wake_r, 64)
                    except BlockingIOError:
                        pass
                elif key.data is None:
                    self._accept()
                else:
                    node = key.data
                    if mask & selectors.EVENT_READ and node.number in self._nodes:
                        self._read_from(node)
                    if mask & selectors.EVENT_WRITE and node.number in self._nodes:
                        self._flush(node)

    def _accept(self) -> None:
        while True:
            try:
                sock, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                log.warning("unix_can hub %s: accept failed: %s", self.path, exc)
                return
            sock.setblocking(False)
            node = _Node(sock, self._next_number)
            self._next_number += 1
            node.outbound += self._greeting
            with self._lock:
                self._nodes[node.number] = node
            self._selector.register(sock, selectors.EVENT_READ, node)
            self._flush(node)

    def _read_from(self, node: _Node) -> None:
        try:
            chunk = node.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            chunk = b""
        if not chunk:
            self._close_node(node)
            return
        node.inbound += chunk
        try:
            records, used = framing.split_records(node.inbound)
        except framing.CanFramingError as exc:
            log.warning("unix_can hub %s: node %d sent a malformed frame (%s); disconnected", self.path,
                        node.number, exc)
            with self._lock:
                self._nodes_dropped += 1
            self._close_node(node)
            return
        if not used:
            return
        payload = bytes(node.inbound[:used])
        del node.inbound[:used]
        dropped = 0
        for other in list(self._nodes.values()):
            if other is node:
                continue
            if len(other.outbound) + len(payload) > self.max_backlog_bytes:
                dropped += len(records)
                continue
            other.outbound += payload
            self._flush(other)
        with self._lock:
            self._relayed += len(records)
            self._dropped += dropped

    def _flush(self, node: _Node) -> None:
        if node.outbound:
            try:
                sent = node.sock.send(node.outbound)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError as exc:
                if exc.errno not in (errno.EPIPE, errno.ECONNRESET):
                    log.debug("unix_can hub %s: node %d: %s", self.path, node.number, exc)
                self._close_node(node)
                return
            del node.outbound[:sent]
        waiting = bool(node.outbound)
        if waiting != node.waiting_to_write:
            node.waiting_to_write = waiting
            events = selectors.EVENT_READ | (selectors.EVENT_WRITE if waiting else 0)
            try:
                self._selector.modify(node.sock, events, node)
            except (KeyError, ValueError):
                pass

    def _close_node(self, node: _Node) -> None:
        with self._lock:
            self._nodes.pop(node.number, None)
        try:
            if self._selector is not None:
                self._selector.unregister(node.sock)
        except (KeyError, ValueError):
            pass
        node.sock.close()
