"""A simulated camera serving another process: renders on its own thread, on absolute deadlines,
into a shared-memory frame ring (`drivers.cameras.shared_memory`) that the recording process reads
through `SharedMemoryFrameSource`, as it would read a camera driver.

Faults, as a cable or a USB stall would cause them: `unplug()` closes the ring (the reader's stream
ends; frames stop), `replug()` opens a new stream (the reader opens it again, as after plugging a
camera back in), `stall(seconds)` delivers nothing for a while without closing.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable

import numpy as np

from drivers.cameras.shared_memory import SharedMemoryFrameWriter
from sim_drivers.camera import SimCameraSource, SimScene

_RENDER_WINDOW = 600  # renders whose durations the stats keep (20 s at 30 fps)


class _TimedSource(SimCameraSource):
    """Times each render (wall and thread CPU): what a frame costs, without the wait for its deadline.
    With a `render_lock` shared by several feeds, one renders at a time."""

    def __init__(self, *args, render_lock: threading.Lock | None = None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.renders: collections.deque[tuple[float, float]] = collections.deque(maxlen=_RENDER_WINDOW)
        self._render_lock = render_lock if render_lock is not None else threading.Lock()

    def render(self, *args, **kwargs) -> np.ndarray:
        with self._render_lock:
            wall0, cpu0 = time.perf_counter(), time.thread_time()
            image = super().render(*args, **kwargs)
            self.renders.append((time.perf_counter() - wall0, time.thread_time() - cpu0))
        return image


class CameraFeed:
    def __init__(self, name: str, view: str, pose_source: Callable[[], tuple[np.ndarray, float]], scene: SimScene,
                 *, shared_memory_name: str, width: int = 640, height: int = 480, fps: float = 30.0,
                 render_lock: threading.Lock | None = None) -> None:
        """Feeds rendering one scene share a `render_lock`: the scene (boxes the gripper moves) is
        updated by every render, and one render at a time leaves the host a core whatever the
        feeds' scheduling (they expose together, so they would otherwise render together)."""
        self.name = name
        self.source = _TimedSource(view=view, pose_source=pose_source, scene=scene, width=width, height=height,
                                   fps=fps, render_lock=render_lock)
        self.writer = SharedMemoryFrameWriter(shared_memory_name, width, height, fps)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._plugged = threading.Event()
        self._plugged.set()
        self._stalled_until = 0.0
        self._thread: threading.Thread | None = None
        self._epoch = 0.0
        self.frames_dropped_stalled = 0

    @property
    def shared_memory_name(self) -> str:
        return self.writer.name

    def start(self, epoch: float) -> "CameraFeed":
        """Frames captured at ``epoch + k / fps`` (feeds started with one epoch expose together)."""
        self._epoch = epoch
        self.source.open()
        self.source.align_to(epoch)
        self._thread = threading.Thread(target=self._run, name=f"camera feed {self.name}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._plugged.set()  # wakes a feed waiting to be plugged in
        self.source.close()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        self.writer.close()

    # ------------------------------------------------------------------ faults
    def unplug(self) -> None:
        with self._lock:
            self._plugged.clear()
            self.writer.set_closed(True)

    def replug(self) -> None:
        with self._lock:
            if self._plugged.is_set():
                return
            self.source.open()  # a camera plugged back in counts its frames from 0 again
            self.source.align_to(self._epoch)
            self.writer.set_closed(False)
            self._plugged.set()

    def stall(self, seconds: float) -> None:
        if not seconds > 0:
            raise ValueError(f"stall: seconds must be > 0, got {seconds!r}")
        with self._lock:
            self._stalled_until = max(self._stalled_until, time.monotonic() + float(seconds))

    # ------------------------------------------------------------------ the feed thread
    def _run(self) -> None:
        while not self._stop.is_set():
            if not self._plugged.is_set():
                self._plugged.wait()
                continue
            frame = self.source.read_frame()
            if frame is None:
                continue  # closed by stop() or by an unplug
            with self._lock:
                if not self._plugged.is_set():
                    continue
                if time.monotonic() < self._stalled_until:
                    self.frames_dropped_stalled += 1
                    continue
                self.writer.publish(frame.image, frame.frame_number, int(frame.device_timestamp_ms * 1e6))

    def io_thread_ids(self) -> dict[str, int]:
        thread = self._thread
        return {f"camera-feed-{self.name}": thread.native_id} if thread is not None and thread.native_id else {}

    def stats(self) -> dict:
        renders = list(self.source.renders)
        walls = sorted(r[0] for r in renders)
        out = {
            "shared_memory": self.writer.name,
            "plugged": self._plugged.is_set(),
            "frames_published": self.writer.frames_published,
            "frames_skipped": self.source.frames_skipped,
            "frames_dropped_stalled": self.frames_dropped_stalled,
            "render_p50_ms": None,
            "render_p99_ms": None,
            "render_cpu_ms": None,
        }
        if walls:
            out["render_p50_ms"] = walls[len(walls) // 2] * 1e3
            out["render_p99_ms"] = walls[min(len(walls) - 1, int(len(walls) * 0.99))] * 1e3
            out["render_cpu_ms"] = sum(r[1] for r in renders) / len(renders) * 1e3
        return out
