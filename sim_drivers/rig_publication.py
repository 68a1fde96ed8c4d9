"""Where a running simulated rig can be reached, and how to tell whether it still runs.

A sim-rig process owns one runtime directory. It holds ``sim-rig.lock`` (an flock, released by the
kernel however the process ends, even by SIGKILL) for its whole life, and once every device is up
it writes ``sim-rig.json``: its pid, the leader's serial port, the CAN bus's python-can interface
and channel, each camera's shared-memory ring and its control socket. A publication whose lock is
free was left by a process that is gone.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

PUBLICATION_VERSION = 1
PUBLICATION_FILE = "sim-rig.json"
LOCK_FILE = "sim-rig.lock"
CONTROL_SOCKET = "control.sock"
CAN_SOCKET = "can.sock"
LEADER_LINK = "leader-tty"
SPEC_FILE = "spec.json"
LOG_FILE = "sim-rig.log"


class SimRigError(RuntimeError):
    """The simulated rig cannot be reached or used; the message says why and what to do."""


class SimRigNotRunning(SimRigError):
    """No simulated rig runs in the runtime directory."""


class StalePublication(SimRigNotRunning):
    """A publication file whose process is gone (it was killed, or the machine restarted)."""


class PublicationError(SimRigError):
    """The publication file cannot be read or is not one."""


class SimRigBusy(SimRigError):
    """Another simulated rig holds the runtime directory."""


@dataclass(frozen=True)
class CameraEndpoint:
    name: str
    shared_memory: str
    width: int
    height: int
    fps: float
    view: str


@dataclass(frozen=True)
class SimRigPublication:
    pid: int
    owner_pid: int | None  # the process that started it and whose end it follows; None: started by hand
    started_at: float  # time.time()
    runtime_dir: str
    control_socket: str
    leader_port: str  # a link that exists while this process runs (like /dev/serial/by-id/...)
    leader_tty: str  # the pseudo-terminal it points to
    leader_protocol: str
    can_interface: str
    can_channel: str
    can_bitrate: int
    cameras: tuple[CameraEndpoint, ...]
    spec: dict
    version: int = PUBLICATION_VERSION

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict) -> "SimRigPublication":
        data = dict(data)
        data["cameras"] = tuple(CameraEndpoint(**c) for c in data.get("cameras", ()))
        return cls(**data)

    def camera(self, name: str) -> CameraEndpoint | None:
        return next((c for c in self.cameras if c.name == name), None)


def shared_memory_name(runtime_dir: str | Path, camera: str) -> str:
    """A ring name that is the same for every sim-rig of one runtime directory (a camera plugged
    back in is found where it was) and short enough for every platform (31 bytes on macOS)."""
    digest = hashlib.sha1(os.fsencode(str(Path(runtime_dir).resolve()))).hexdigest()[:8]
    return f"isr-{digest}-{camera[:16]}"


def _lock_path(runtime_dir: Path) -> Path:
    return Path(runtime_dir) / LOCK_FILE


def lock_holder(runtime_dir: str | Path) -> int | None:
    """Pid of the live sim-rig holding the runtime directory (0 when it cannot tell), else None."""
    path = _lock_path(Path(runtime_dir))
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                return int(os.pread(fd, 32, 0).decode().strip() or 0)
            except (OSError, ValueError):
                return 0
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


class RuntimeDirLock:
    """The flock a sim-rig holds on its runtime directory for as long as it runs."""

    def __init__(self, runtime_dir: str | Path) -> None:
        self.runtime_dir = Path(runtime_dir)
        self._fd: int | None = None

    def acquire(self) -> None:
        self.runtime_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
        fd = os.open(_lock_path(self.runtime_dir), os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = lock_holder(self.runtime_dir)
            os.close(fd)
            raise SimRigBusy(f"another simulated rig (pid {holder or '?'}) runs in {self.runtime_dir}; stop it or "
                             "choose another [sim_rig].runtime_dir") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing releases the flock
            self._fd = None


def write_publication(publication: SimRigPublication) -> Path:
    """Written whole or not at all: readers never see half a file."""
    path = Path(publication.runtime_dir) / PUBLICATION_FILE
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(publication.to_json())
    os.replace(tmp, path)
    return path


def remove_publication(runtime_dir: str | Path) -> None:
    for name in (PUBLICATION_FILE, PUBLICATION_FILE + ".tmp"):
        try:
            (Path(runtime_dir) / name).unlink()
        except FileNotFoundError:
            pass


def read_publication(runtime_dir: str | Path) -> SimRigPublication:
    """The publication of the sim-rig running in ``runtime_dir``.

    Raises `SimRigNotRunning` (nothing there), `StalePublication` (left by a process that is gone)
    or `PublicationError` (not readable as one)."""
    runtime_dir = Path(runtime_dir)
    path = runtime_dir / PUBLICATION_FILE
    holder = lock_holder(runtime_dir)
    try:
        text = path.read_text()
    except FileNotFoundError:
        if holder is not None:
            raise SimRigNotRunning(f"the simulated rig in {runtime_dir} (pid {holder}) is still starting") from None
        raise SimRigNotRunning(f"no simulated rig runs in {runtime_dir}: start one with `isr-teleop sim-rig` "
                               "(record, tui and demo start one themselves)") from None
    except OSError as exc:
        raise PublicationError(f"cannot read {path}: {exc.strerror or exc}") from None
    try:
        data = json.loads(text)
        if not isinstance(data, dict):
            raise ValueError("not a JSON object")
        if data.get("version") != PUBLICATION_VERSION:
            raise ValueError(f"version {data.get('version')!r}, expected {PUBLICATION_VERSION}")
        publication = SimRigPublication.from_dict(data)
    except (ValueError, TypeError) as exc:
        raise PublicationError(f"{path} is not a sim-rig publication: {exc}") from None
    if holder is None:
        raise StalePublication(f"{path} is stale: the simulated rig that wrote it (pid {publication.pid}) is no "
                               "longer running")
    if holder not in (0, publication.pid):
        raise StalePublication(f"{path} was written by pid {publication.pid}, but pid {holder} holds {runtime_dir} "
                               "now (it is starting)")
    return publication
