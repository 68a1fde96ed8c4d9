"""Durable files: fsync'd writes and atomic replacement, so a power cut leaves the old or the new."""

from __future__ import annotations

import ctypes
import json
import os
import sys
import tempfile
import threading
from collections.abc import Callable, Iterable
from pathlib import Path


def _sync_quietly(path: Path, sync: Callable[[int], None]) -> None:
    """`sync` (os.fsync, os.fdatasync) on `path` opened read-only; one that is gone or cannot be
    synced is left alone."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        sync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def fsync_dir(path: Path) -> None:
    _sync_quietly(path, os.fsync)


def fsync_file(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` so that `path` holds either the old or the new content, never a mix."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        with suppress_oserror():
            os.unlink(tmp_name)
        raise
    fsync_dir(path.parent)


def atomic_write_json(path: Path, data) -> None:
    atomic_write_bytes(path, (json.dumps(data, indent=4, ensure_ascii=False) + "\n").encode("utf-8"))


class suppress_oserror:
    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        return exc_type is not None and issubclass(exc_type, OSError)


def _libc_sync_file_range():
    """Linux's sync_file_range from the C library, or None where there is none."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        function = ctypes.CDLL(None, use_errno=True).sync_file_range
    except (OSError, AttributeError):
        return None
    function.argtypes = [ctypes.c_int, ctypes.c_int64, ctypes.c_int64, ctypes.c_uint]
    function.restype = ctypes.c_int
    return function


_sync_file_range = _libc_sync_file_range()
_SYNC_FILE_RANGE_WRITE = 2  # <fcntl.h>: start writing the dirty pages out; wait for nothing


def writeback_supported() -> bool:
    return _sync_file_range is not None


def start_writeback(fd: int) -> None:
    """Has the kernel start writing `fd`'s dirty pages to disk, without waiting for them or for a
    journal commit (``sync_file_range(fd, 0, 0, SYNC_FILE_RANGE_WRITE)``); nothing where the call is
    missing. Durability still comes from an fsync; this only leaves that fsync less to write."""
    if _sync_file_range is None:
        return
    if _sync_file_range(fd, 0, 0, _SYNC_FILE_RANGE_WRITE) != 0:
        errno = ctypes.get_errno()
        raise OSError(errno, os.strerror(errno))


class PeriodicWriteback:
    """Starts the writeback of growing files every `interval_s`, from a thread of its own, so the
    fsync that makes them durable later (an episode's save) finds little left to write.

    Linux may hold dirty pages for minutes (``vm.dirty_expire_centisecs``; 10 minutes on some
    machines), so a 5-minute episode's two videos, about 190 MB, would all be written at the save:
    0.25 s of it. The writeback is only started (`start_writeback`), never waited on: an fdatasync
    here, while the encoders append to the same files, made their writes wait for the disk, and on
    a machine whose disk stalled they fell seconds behind and 5-minute episodes were aborted (the
    writer's queue full). ``paths()`` names the files at each round; one that is gone or unreadable
    is skipped (an encoder that has not opened its file yet, a file moved by the save)."""

    def __init__(self, paths: Callable[[], Iterable[Path]], *, interval_s: float = 2.0,
                 name: str = "video writeback"):
        self._paths = paths
        self._interval_s = interval_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> PeriodicWriteback:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join()

    def write_back_now(self) -> None:
        try:
            paths = list(self._paths())
        except Exception:  # noqa: BLE001 - the owner is mid-change; the next round asks again
            return
        for path in paths:
            _sync_quietly(path, start_writeback)

    def _run(self) -> None:
        while not self._stop.wait(self._interval_s):
            self.write_back_now()
