"""The daemon's local control socket and its client.

A Unix stream socket readable and writable by its owner only (0600, created under a 0077
umask so there is no window with wider permissions). One JSON object per line in each
direction: ``{"cmd": "start"}`` -> ``{"ok": true, ...}``.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import socketserver
import threading
from pathlib import Path
from typing import Callable

log = logging.getLogger(__name__)

CONTROL_COMMANDS = ("start", "save", "discard", "estop", "status", "reset", "engage", "disengage")


class ControlError(RuntimeError):
    """The daemon could not be reached or refused a command."""


class _Handler(socketserver.StreamRequestHandler):
    def handle(self) -> None:
        for raw in self.rfile:
            try:
                request = json.loads(raw)
                if not isinstance(request, dict) or not isinstance(request.get("cmd"), str):
                    raise ValueError('expected {"cmd": "<command>"}')
                reply = self.server.dispatch(request["cmd"], request)
            except Exception as exc:  # noqa: BLE001 - a bad request never kills the daemon
                reply = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
            self.wfile.write((json.dumps(reply, default=_jsonable) + "\n").encode())
            self.wfile.flush()


def _jsonable(value):
    if hasattr(value, "tolist"):
        return value.tolist()
    if hasattr(value, "__dict__"):
        return vars(value)
    return str(value)


class _Server(socketserver.ThreadingMixIn, socketserver.UnixStreamServer):
    daemon_threads = True
    allow_reuse_address = True


class ControlServer:
    """Serves commands to ``dispatch(cmd, request) -> dict`` on a background thread."""

    def __init__(self, path: Path, dispatch: Callable[[str, dict], dict]):
        self.path = Path(path)
        self.dispatch = dispatch
        self._server: _Server | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        if self.path.exists() or self.path.is_symlink():
            if _socket_is_live(self.path):
                raise ControlError(f"{self.path}: another daemon is already listening there")
            self.path.unlink()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        old_umask = os.umask(0o077)
        try:
            server = _Server(str(self.path), _Handler)
        finally:
            os.umask(old_umask)
        os.chmod(self.path, 0o600)
        server.dispatch = self.dispatch
        self._server = server
        self._thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="control-socket", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass


def _socket_is_live(path: Path) -> bool:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(0.5)
        try:
            sock.connect(str(path))
            return True
        except OSError:
            return False


def send_command(path: Path, cmd: str, timeout_s: float = 5.0) -> dict:
    """The client side of ``isr-teleop ctl``."""
    if cmd not in CONTROL_COMMANDS:
        raise ControlError(f"unknown command {cmd!r}; allowed: {', '.join(CONTROL_COMMANDS)}")
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(timeout_s)
        try:
            sock.connect(str(path))
        except FileNotFoundError:
            raise ControlError(f"no daemon socket at {path} (is `isr-teleop record --headless` running?)") from None
        except OSError as exc:
            raise ControlError(f"cannot connect to {path}: {exc.strerror or exc}") from None
        sock.sendall((json.dumps({"cmd": cmd}) + "\n").encode())
        data = b""
        while not data.endswith(b"\n"):
            chunk = sock.recv(65536)
            if not chunk:
                break
            data += chunk
    if not data:
        raise ControlError("the daemon closed the connection without a reply")
    return json.loads(data)
