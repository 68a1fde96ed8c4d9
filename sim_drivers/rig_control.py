"""The sim-rig's control channel: a Unix socket carrying one JSON object per line each way.

Requests are ``{"cmd": NAME, ...arguments}``; every reply has ``"ok"`` and, when false, an
``"error"`` that names what was wrong. What the commands do is the rig's business
(`sim_drivers.rig.SimulatedRig.execute`); this module only carries them. Tests and tools inject
faults through it (`SimRigClient.inject("follower", "silence", seconds=1)`).
"""

from __future__ import annotations

import json
import os
import socket
import socketserver
import threading
from pathlib import Path
from typing import Callable

from sim_drivers.rig_publication import SimRigError, SimRigNotRunning

MAX_LINE_BYTES = 64 * 1024


class SimRigCommandError(SimRigError):
    """The simulated rig refused a command; the message is its reason."""


def encode(message: dict) -> bytes:
    return (json.dumps(message, separators=(",", ":"), default=str) + "\n").encode()


def decode_request(line: bytes) -> dict:
    """A request, or ValueError saying what is wrong with the line."""
    if len(line) > MAX_LINE_BYTES:
        raise ValueError(f"request line over {MAX_LINE_BYTES} bytes")
    try:
        request = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"not JSON: {exc}") from None
    if not isinstance(request, dict):
        raise ValueError(f"a request is a JSON object, got {type(request).__name__}")
    if not isinstance(request.get("cmd"), str):
        raise ValueError('a request needs "cmd": the command name as a string')
    return request


class _Handler(socketserver.StreamRequestHandler):
    def handle(self) -> None:
        execute: Callable[[dict], dict] = self.server.execute  # type: ignore[attr-defined]
        while True:
            line = self.rfile.readline(MAX_LINE_BYTES + 1)
            if not line:
                return
            try:
                request = decode_request(line)
            except ValueError as exc:
                self.wfile.write(encode({"ok": False, "error": str(exc)}))
                if len(line) > MAX_LINE_BYTES:
                    return
                continue
            try:
                reply = execute(request)
            except Exception as exc:  # noqa: BLE001 - a command's failure is the client's answer
                reply = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
            self.wfile.write(encode(reply))


class _Server(socketserver.ThreadingMixIn, socketserver.UnixStreamServer):
    daemon_threads = True


class SimRigControlServer:
    """Serves ``execute(request) -> reply`` at ``path`` (owner-only) on its own threads."""

    def __init__(self, path: str | Path, execute: Callable[[dict], dict]) -> None:
        self.path = Path(path)
        self._execute = execute
        self._server: _Server | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> "SimRigControlServer":
        if self.path.exists() or self.path.is_symlink():
            self.path.unlink()  # the runtime directory's lock says no live sim-rig serves it
        old_umask = os.umask(0o177)
        try:
            self._server = _Server(str(self.path), _Handler)
        finally:
            os.umask(old_umask)
        self._server.execute = self._execute  # type: ignore[attr-defined]
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="sim-rig control", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        if self._server is None:
            return
        self._server.shutdown()
        self._server.server_close()
        self._server = None
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass


class SimRigClient:
    """Sends commands to the sim-rig whose control socket is ``path`` (one connection per request)."""

    def __init__(self, path: str | Path, timeout_s: float = 5.0) -> None:
        self.path = Path(path)
        self.timeout_s = timeout_s

    def request(self, cmd: str, **args: object) -> dict:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.settimeout(self.timeout_s)
        try:
            try:
                sock.connect(str(self.path))
            except OSError as exc:
                raise SimRigNotRunning(f"no simulated rig answers at {self.path} ({exc.strerror or exc}): start it "
                                       "with `isr-teleop sim-rig`") from None
            sock.sendall(encode({"cmd": cmd, **args}))
            reply = b""
            while not reply.endswith(b"\n"):
                chunk = sock.recv(65536)
                if not chunk:
                    raise SimRigError(f"the simulated rig at {self.path} closed the connection before replying "
                                      f"to {cmd!r}")
                reply += chunk
        except socket.timeout:
            raise SimRigError(f"the simulated rig at {self.path} did not answer {cmd!r} within "
                              f"{self.timeout_s} s") from None
        finally:
            sock.close()
        return json.loads(reply)

    def inject(self, device: str, fault: str, /, **args: object) -> dict:
        """One of the device's faults with its arguments, e.g. ``inject("follower", "motor_fault",
        motor=3, fault="collision protection")``."""
        return self.call("inject", device=device, fault=fault, args=args)

    def call(self, cmd: str, **args: object) -> dict:
        """`request`, raising `SimRigCommandError` with the rig's reason when it refuses."""
        reply = self.request(cmd, **args)
        if not reply.get("ok"):
            raise SimRigCommandError(f"{cmd}: {reply.get('error', 'refused')}")
        return reply
