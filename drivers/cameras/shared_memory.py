"""Camera frames through shared memory between processes: a frame ring (layout in `shm_layout`)
that one process writes and a `FrameSource` in another reads, as a camera driver would.

`SharedMemoryFrameWriter` creates the ring (`multiprocessing.shared_memory`) and publishes frames;
`SharedMemoryFrameSource` is a `FrameSourceWithMetadata` behind `Camera`, like the OpenCV and
RealSense sources: `read_frame()` blocks until the next frame and returns it with its frame number
and capture time. It maps the ring read-only, so no reader can damage the writer's frames, and
never registers it with a resource tracker (Python 3.12's would remove the writer's ring when the
reader exits).

How a stream ends, as with a camera on a cable: the writer closes the ring (an unplug) and
`read_frame()` returns None; the writer's process is gone (killed) and it raises `CameraError`
saying so; `open()` of a ring that does not exist, is closed or has other dimensions raises
`CameraError` naming the ring. A writer that is alive but late (a loaded machine) only delays
frames, which `Camera` reports as staleness; with `frame_timeout_s` set, a silence that long ends
the stream as well.
"""

from __future__ import annotations

import collections
import mmap
import os
import sys
import threading
import time
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np

from drivers.cameras import shm_layout as layout_codec
from drivers.cameras.base import CameraError, SourceFrame
from drivers.cameras.shm_layout import RingLayout, ShmLayoutError, SlotMeta

_SHM_DIR = Path("/dev/shm")
# Waiting for the next frame: sleep until it can first be there (its capture time plus the shortest
# recent delay to publication), then look again this often.
_POLL_S = 0.0005
_DELAY_WINDOW = 30  # frames over which the shortest capture -> publication delay is taken
# Periods without a frame after which the reader checks that the writer's process still exists.
_LIVENESS_PERIODS = 3.0
TIMESTAMP_DOMAIN = "system_monotonic"


def process_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # exists, owned by someone else
    try:  # a killed child its parent has not reaped yet is gone for our purpose
        with open(f"/proc/{pid}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()[0] not in (b"Z", b"X")
    except (OSError, IndexError):
        return True


def _writer_pid(name: str) -> int:
    """The writer pid in an existing ring's header (0 when it cannot be read)."""
    try:
        existing = _ReadOnlyRing(name)
    except (OSError, ValueError):
        return 0
    try:
        return layout_codec.read_header(existing.buffer).writer_pid
    except ShmLayoutError:
        return 0
    finally:
        existing.close()


def _unlink_untracked(name: str) -> None:
    """Removes a ring this process did not create, without telling a resource tracker about it."""
    try:
        if _SHM_DIR.is_dir():
            os.unlink(_SHM_DIR / name)
        else:  # pragma: no cover - platforms without /dev/shm
            import _posixshmem

            _posixshmem.shm_unlink("/" + name)
    except FileNotFoundError:
        pass


def _forget(shm: shared_memory.SharedMemory) -> None:
    """Drops this process's resource-tracker entry of a ring someone else removed already."""
    from multiprocessing import resource_tracker

    try:
        resource_tracker.unregister(shm._name, "shared_memory")  # noqa: SLF001 - the tracker's key
    except Exception:  # noqa: BLE001 - bookkeeping only
        pass


class _ReadOnlyRing:
    """A ring mapped read-only: /dev/shm where it exists (Linux), else through shared_memory."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._shm: shared_memory.SharedMemory | None = None
        path = _SHM_DIR / name
        if _SHM_DIR.is_dir():
            fd = os.open(path, os.O_RDONLY)
            try:
                size = os.fstat(fd).st_size
                if size == 0:
                    raise ShmLayoutError("empty segment")
                self._mmap = mmap.mmap(fd, size, prot=mmap.PROT_READ)
            finally:
                os.close(fd)
            self.buffer = memoryview(self._mmap)
        else:  # pragma: no cover - platforms without /dev/shm
            from multiprocessing import resource_tracker

            kwargs = {"track": False} if sys.version_info >= (3, 13) else {}
            self._shm = shared_memory.SharedMemory(name=name, **kwargs)
            if not kwargs:
                resource_tracker.unregister(self._shm._name, "shared_memory")  # noqa: SLF001
            self._mmap = None
            self.buffer = self._shm.buf

    def close(self) -> None:
        self.buffer.release()
        if self._mmap is not None:
            self._mmap.close()
        if self._shm is not None:
            self._shm.close()


class SharedMemoryFrameSource:
    """Frames of the ring ``name``; ``width`` x ``height`` RGB is what the camera expects."""

    def __init__(self, name: str, width: int, height: int, *, frame_timeout_s: float | None = None,
                 camera_name: str | None = None) -> None:
        if frame_timeout_s is not None and not frame_timeout_s > 0:
            raise ValueError(f"frame_timeout_s must be > 0 or None, got {frame_timeout_s!r}")
        self.name = name
        self.width, self.height = int(width), int(height)
        self.frame_timeout_s = None if frame_timeout_s is None else float(frame_timeout_s)
        self.camera_name = camera_name or name
        self.frames_skipped = 0
        self.frames_repeated = 0  # a ring never hands out the same frame twice
        self.device_info: dict[str, str] = {}
        self._lock = threading.Lock()
        self._ring: _ReadOnlyRing | None = None
        self._slots: list[np.ndarray] = []
        self._layout: RingLayout | None = None
        self._open = False
        self._reading = False
        self._generation = 0
        self._writer_pid = 0
        self._period_s = 0.0
        self._last_sequence = 0
        self._last_frame_number: int | None = None
        self._last_capture_ns: int | None = None
        self._delays_ns: collections.deque[int] = collections.deque(maxlen=_DELAY_WINDOW)
        self._last_frame_at = 0.0

    # ------------------------------------------------------------------ FrameSource
    def open(self) -> float:
        self.close()
        try:
            ring = _ReadOnlyRing(self.name)
        except FileNotFoundError:
            raise CameraError(f"camera {self.camera_name!r}: shared memory {self.name!r} does not exist — is the "
                              "process that writes its frames (e.g. `isr-teleop sim-rig`) running?") from None
        except (OSError, ValueError) as exc:
            raise CameraError(f"camera {self.camera_name!r}: cannot map shared memory {self.name!r}: {exc}") from None
        try:
            header = layout_codec.read_header(ring.buffer)
            problem = self._problem_with(header)
            if problem:
                raise CameraError(f"camera {self.camera_name!r}: shared memory {self.name!r} {problem}")
        except ShmLayoutError as exc:
            ring.close()
            raise CameraError(f"camera {self.camera_name!r}: shared memory {self.name!r}: {exc}") from None
        except BaseException:
            ring.close()
            raise
        layout = header.layout
        self._ring = ring
        self._layout = layout
        self._slots = [np.ndarray(layout.frame_shape, dtype=np.uint8, buffer=ring.buffer,
                                  offset=layout.pixel_offset(i)) for i in range(layout.slots)]
        self._generation = header.generation
        self._writer_pid = header.writer_pid
        self._period_s = 1.0 / header.fps
        self._last_sequence = header.latest  # the next frame published is the first one read
        self._last_frame_number = None
        self._last_capture_ns = None
        self._delays_ns.clear()
        self._last_frame_at = time.monotonic()
        self.frames_skipped = 0
        self.frames_repeated = 0
        self.device_info = {"shared_memory": self.name, "writer_pid": str(header.writer_pid),
                            "ring_slots": str(layout.slots)}
        self._open = True
        return header.fps

    def _problem_with(self, header: layout_codec.RingHeader) -> str | None:
        layout = header.layout
        if (layout.width, layout.height, layout.channels) != (self.width, self.height, 3):
            return (f"holds {layout.width}x{layout.height}x{layout.channels} frames; this camera expects "
                    f"{self.width}x{self.height} RGB")
        if header.state == layout_codec.STATE_CLOSED:
            return "is closed: the camera is unplugged"
        if not process_alive(header.writer_pid):
            return f"is left over: the process that wrote it (pid {header.writer_pid}) is gone"
        return None

    def read(self) -> np.ndarray | None:
        frame = self.read_frame()
        return None if frame is None else frame.image

    def read_frame(self) -> SourceFrame | None:
        with self._lock:
            if not self._open:
                return None
            self._reading = True
        try:
            return self._next_frame()
        finally:
            with self._lock:
                self._reading = False
                if not self._open:
                    self._unmap()  # close() came while this read was under way

    def close(self) -> None:
        with self._lock:
            self._open = False
            if not self._reading:
                self._unmap()

    # ------------------------------------------------------------------ reading
    def _unmap(self) -> None:
        self._slots = []
        if self._ring is not None:
            self._ring.close()
            self._ring = None

    def _next_frame(self) -> SourceFrame | None:
        buffer, layout = self._ring.buffer, self._layout
        checked_writer_at = time.monotonic()
        while self._open:
            state, generation = layout_codec.read_state(buffer)
            if generation != self._generation or state == layout_codec.STATE_CLOSED:
                return None  # unplugged (perhaps plugged in again already: a new stream, a new open())
            latest = layout_codec.read_latest(buffer)
            if latest > self._last_sequence:
                frame = self._copy(buffer, layout, latest)
                if frame is not None:
                    return frame
                continue  # the writer came round during the copy: take the newer frame
            now = time.monotonic()
            silent_for = now - self._last_frame_at
            if self.frame_timeout_s is not None and silent_for > self.frame_timeout_s:
                raise CameraError(f"camera {self.camera_name!r}: no frame in shared memory {self.name!r} for "
                                  f"{silent_for:.1f} s (the writer stalled)")
            if silent_for > _LIVENESS_PERIODS * self._period_s and now - checked_writer_at > self._period_s:
                checked_writer_at = now
                if not process_alive(self._writer_pid):
                    raise CameraError(f"camera {self.camera_name!r}: the process writing its frames "
                                      f"(pid {self._writer_pid}) is gone")
            time.sleep(min(max(self._next_frame_due_s(), _POLL_S), self._period_s))
        return None

    def _next_frame_due_s(self) -> float:
        """Seconds until the next frame can first be published (0 when that cannot be told)."""
        if self._last_capture_ns is None or not self._delays_ns:
            return 0.0
        due_ns = self._last_capture_ns + self._period_s * 1e9 + min(self._delays_ns) - _POLL_S * 1e9
        return (due_ns - time.monotonic_ns()) / 1e9

    def _copy(self, buffer, layout: RingLayout, sequence: int) -> SourceFrame | None:
        index = layout.slot_of(sequence)
        if layout_codec.read_slot_sequence(buffer, layout, index) != sequence:
            return None
        image = self._slots[index].copy()
        meta: SlotMeta = layout_codec.read_slot(buffer, layout, index)
        if meta.sequence != sequence:
            return None
        if self._last_frame_number is not None and meta.frame_number > self._last_frame_number + 1:
            self.frames_skipped += meta.frame_number - self._last_frame_number - 1
        self._last_frame_number = meta.frame_number
        self._last_sequence = sequence
        self._last_capture_ns = meta.capture_ns
        self._delays_ns.append(max(0, meta.publish_ns - meta.capture_ns))
        self._last_frame_at = time.monotonic()
        return SourceFrame(image=image, frame_number=meta.frame_number, device_timestamp_ms=meta.capture_ns / 1e6,
                           timestamp_domain=TIMESTAMP_DOMAIN)


class SharedMemoryFrameWriter:
    """Creates the ring ``name`` and publishes frames into it (one writing thread)."""

    def __init__(self, name: str, width: int, height: int, fps: float, *, channels: int = 3, slots: int = 4) -> None:
        self.name = name
        self.layout = RingLayout(width=int(width), height=int(height), channels=channels, slots=slots)
        self.fps = float(fps)
        self._shm = self._create()
        self._buffer = self._shm.buf
        self._slots = [np.ndarray(self.layout.frame_shape, dtype=np.uint8, buffer=self._buffer,
                                  offset=self.layout.pixel_offset(i)) for i in range(self.layout.slots)]
        self._generation = 1
        layout_codec.write_header(self._buffer, self.layout, fps=self.fps, writer_pid=os.getpid(),
                                  generation=self._generation)
        self._sequence = 0
        self.closed = False
        self.frames_published = 0

    def _create(self) -> shared_memory.SharedMemory:
        for _ in range(2):
            try:
                return shared_memory.SharedMemory(name=self.name, create=True, size=self.layout.size)
            except FileExistsError:
                pass
            # A ring of that name exists: left over from a killed writer (take its place), or live.
            pid = _writer_pid(self.name)
            if pid != os.getpid() and process_alive(pid):
                raise CameraError(f"shared memory {self.name!r} is being written by process {pid}")
            _unlink_untracked(self.name)
        raise CameraError(f"shared memory {self.name!r} keeps reappearing: another writer is starting")

    def publish(self, image: np.ndarray, frame_number: int, capture_ns: int) -> None:
        """Puts one frame in the next slot; readers see it once this returns."""
        if image.shape != self.layout.frame_shape or image.dtype != np.uint8:
            raise ValueError(f"frame of shape {image.shape} {image.dtype}, the ring holds {self.layout.frame_shape} "
                             "uint8")
        sequence = self._sequence + 1
        index = self.layout.slot_of(sequence)
        layout_codec.begin_slot(self._buffer, self.layout, index)
        np.copyto(self._slots[index], image)
        meta = SlotMeta(sequence=sequence, frame_number=int(frame_number), capture_ns=int(capture_ns),
                        publish_ns=time.monotonic_ns())
        layout_codec.finish_slot(self._buffer, self.layout, index, meta)
        layout_codec.write_latest(self._buffer, sequence)
        self._sequence = sequence
        self.frames_published += 1

    def set_closed(self, closed: bool) -> None:
        """Closed: readers' streams end (an unplug). Open again: a new stream readers open anew."""
        if closed == self.closed:
            return
        if not closed:
            self._generation += 1
        layout_codec.write_state(self._buffer, layout_codec.STATE_CLOSED if closed else layout_codec.STATE_STREAMING,
                                 self._generation)
        self.closed = closed

    def close(self) -> None:
        """Ends every reader's stream and removes the ring."""
        if self._shm is None:
            return
        try:
            self.set_closed(True)
        finally:
            self._slots = []
            self._buffer = None
            shm, self._shm = self._shm, None
            shm.close()
            try:
                shm.unlink()
            except FileNotFoundError:  # removed by a writer that took its place
                _forget(shm)
