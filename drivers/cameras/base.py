"""Camera interface: config, the FrameSource protocol, and a Camera owning one capture thread.

A `FrameSource` is the device-specific part (OpenCV/V4L2, RealSense, the simulator): it opens,
blocks in `read()` until the next frame and closes. A source that knows more about each frame (the
device's own frame number and clock, a depth image) also offers `read_frame()`, which returns a
`SourceFrame`; `Camera` prefers it and carries those fields on the `CameraFrame` it hands out.
`Camera` runs that source on its own thread, keeps only the newest frame with its capture time, and
reports how the stream is doing. Consumers (the 30 Hz control tick) never block on a device: they
take `latest()` or wait on `wait_for_frame()`.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

import numpy as np

Backend = Literal["opencv", "realsense", "sim"]
BACKENDS: tuple[str, ...] = ("opencv", "realsense", "sim")

#: Camera states reported by `CameraStats.status`.
STATUS_DISCONNECTED = "disconnected"  # never connected, or disconnect() was called
STATUS_STARTING = "starting"  # connected, no frame yet
STATUS_STREAMING = "streaming"
STATUS_STALE = "stale"  # connected, but the newest frame is older than stale_after_s
STATUS_UNPLUGGED = "unplugged"  # the source ended (read() returned None) or failed (read() raised)


class CameraError(RuntimeError):
    """A camera could not be set up or opened (bad config, missing backend, device not found)."""


@dataclass(frozen=True)
class CameraConfig:
    """One camera. `device` is a V4L2 path, an index or a video file (opencv); `serial` selects a
    RealSense by serial number (realsense; None = the only one plugged in).

    RealSense only: `file` plays a librealsense recording (.bag / .db3) through the same pipeline a
    plugged-in camera uses (with `serial` set, the recording's serial number must match it);
    `depth` adds the depth stream, aligned to colour and delivered as `CameraFrame.depth_mm`;
    `frame_timeout_s` is how long a started stream may deliver nothing before it counts as ended.
    `pace_files`: a recording or video file plays at its recorded rate, as a camera would deliver
    it; False plays it as fast as it is read, with no frame dropped (checks and tests).
    """

    name: str
    backend: Backend
    width: int = 640
    height: int = 480
    fps: float = 30.0
    device: str | int | None = None
    serial: str | None = None
    #: A frame older than this makes the camera "stale" (seconds).
    stale_after_s: float = 0.5
    #: Sliding window over which `achieved_fps` is measured (seconds).
    fps_window_s: float = 2.0
    file: str | None = None
    depth: bool = False
    #: No frame within this long ends the stream (seconds; the first frame after connect gets
    #: longer, see RealSenseSource.first_frame_timeout_s).
    frame_timeout_s: float = 1.0
    pace_files: bool = True

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("camera name must be a non-empty string")
        if self.backend not in BACKENDS:
            raise ValueError(f"camera {self.name!r}: backend must be one of {BACKENDS}, got {self.backend!r}")
        for key in ("width", "height"):
            value = getattr(self, key)
            if not isinstance(value, int) or not 16 <= value <= 8192:
                raise ValueError(f"camera {self.name!r}: {key} must be an integer in 16..8192 px, got {value!r}")
        if not 0 < float(self.fps) <= 1000:
            raise ValueError(f"camera {self.name!r}: fps must be in (0, 1000], got {self.fps!r}")
        if not self.stale_after_s > 0:
            raise ValueError(f"camera {self.name!r}: stale_after_s must be > 0 s, got {self.stale_after_s!r}")
        if not self.fps_window_s > 0:
            raise ValueError(f"camera {self.name!r}: fps_window_s must be > 0 s, got {self.fps_window_s!r}")
        if not self.frame_timeout_s > 0:
            raise ValueError(f"camera {self.name!r}: frame_timeout_s must be > 0 s, got {self.frame_timeout_s!r}")
        if self.file is not None and (not isinstance(self.file, str) or not self.file):
            raise ValueError(f"camera {self.name!r}: file must be a path to a .bag/.db3 recording, got {self.file!r}")
        if self.file is not None and self.backend != "realsense":
            raise ValueError(
                f"camera {self.name!r}: file is a RealSense recording and needs backend 'realsense' "
                f"(backend {self.backend!r}; an opencv video file goes in `device`)"
            )
        if self.depth and self.backend != "realsense":
            raise ValueError(f"camera {self.name!r}: depth = true needs backend 'realsense', got {self.backend!r}")


@dataclass(frozen=True, eq=False)
class SourceFrame:
    """A frame with what its device says about it. `frame_number` is the device's own counter;
    `device_timestamp_ms` its timestamp in `timestamp_domain` (for RealSense: "hardware_clock",
    "system_time" or "global_time"); `depth_mm` an HxW uint16 depth image aligned to `image`, in
    millimetres (0 = no depth). None wherever the source cannot tell."""

    image: np.ndarray
    frame_number: int | None = None
    device_timestamp_ms: float | None = None
    timestamp_domain: str | None = None
    depth_mm: np.ndarray | None = None


@runtime_checkable
class FrameSource(Protocol):
    """What a camera backend implements. `read()` blocks until the next frame and returns it as an
    HxWx3 uint8 RGB array; None means end of stream / unplugged. A `CameraError` raised by `read()`
    ends the stream with its message as the reason. Sources that can tell may expose
    `frames_skipped: int` (frames the device produced but this reader never received) and
    `frames_repeated: int` (frames the device delivered twice, not passed on) — RealSenseSource
    counts both from `open()` — and `device_info: dict[str, str]` (serial number, model...)."""

    def open(self) -> float:
        """Start streaming; return the frame rate actually obtained (frames/s)."""
        ...

    def read(self) -> np.ndarray | None: ...

    def close(self) -> None: ...


@runtime_checkable
class FrameSourceWithMetadata(FrameSource, Protocol):
    """A `FrameSource` that can also return each frame with its device metadata. `Camera` calls
    `read_frame()` instead of `read()` when a source has it; `read()` stays for other callers."""

    def read_frame(self) -> SourceFrame | None: ...


@dataclass(frozen=True, eq=False)
class CameraFrame:
    """One captured frame. `image` is read-only RGB; `t_monotonic` is time.monotonic() right after the
    source's read returned; `index` counts frames received by this Camera since connect(), from 0.
    The rest comes from the device when its source can tell (see `SourceFrame`), else None:
    `device_frame_number`, `device_timestamp_ms` in `timestamp_domain`, and `depth_mm` (read-only
    HxW uint16 millimetres aligned to `image`, only with `CameraConfig.depth`)."""

    image: np.ndarray
    t_monotonic: float
    index: int
    device_frame_number: int | None = None
    device_timestamp_ms: float | None = None
    timestamp_domain: str | None = None
    depth_mm: np.ndarray | None = None

    def age_s(self, now: float | None = None) -> float:
        return (time.monotonic() if now is None else now) - self.t_monotonic


@dataclass(frozen=True)
class CameraStats:
    """Health of one camera stream.

    - `frames`: frames received since connect().
    - `achieved_fps`: receive rate over the last `fps_window_s` (0 when fewer than 2 frames there).
    - `dropped` = `skipped_by_source` + `overwritten_unread`: frames that never reached a consumer.
      `skipped_by_source` is what the device says it lost (RealSense frame-number gaps, the
      simulator's missed deadlines; 0 when the source cannot tell); `overwritten_unread` counts
      frames replaced by a newer one before any `latest()`/`wait_for_frame()` returned them.
    - `repeated_by_source`: frames the device delivered again under a frame number already seen;
      they are not passed on, so they are neither in `frames` nor in `dropped`.
    - `stale`: no frame newer than `stale_after_s` (also true before the first frame arrives).
    - `connected`: the capture thread is running and the source has not ended.
    - `last_error`: why the stream ended or failed, else None.
    """

    frames: int
    achieved_fps: float
    dropped: int
    stale: bool
    connected: bool
    last_error: str | None
    status: str = STATUS_DISCONNECTED
    skipped_by_source: int = 0
    overwritten_unread: int = 0
    latest_age_s: float | None = None
    fps_requested: float = 0.0
    fps_obtained: float = 0.0
    repeated_by_source: int = 0


class Camera:
    """One camera with its capture thread (LeRobot-style: config dataclass, connect/disconnect)."""

    def __init__(self, config: CameraConfig, source: FrameSource | None = None) -> None:
        self.config = config
        if source is None:
            from drivers.cameras import make_source  # late: the backends import this module

            source = make_source(config)
        self._source = source
        self._cond = threading.Condition()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._reset_counters()
        self._ever_connected = False

    def _reset_counters(self) -> None:
        self._latest: CameraFrame | None = None
        self._latest_was_read = True
        # The frame before the newest one, kept so that a consumer can take the frame that had arrived
        # by a given moment (see `latest_by`) even when a newer one came in since.
        self._previous: CameraFrame | None = None
        self._previous_was_read = True
        self._frames = 0
        self._overwritten_unread = 0
        self._capture_times: collections.deque[float] = collections.deque()
        self._streaming = False
        self._ended = False
        self._last_error: str | None = None
        self._fps_obtained = 0.0
        self._connected_at = 0.0

    # ------------------------------------------------------------------ lifecycle
    @property
    def name(self) -> str:
        return self.config.name

    @property
    def is_connected(self) -> bool:
        with self._cond:
            return self._streaming

    @property
    def fps_obtained(self) -> float:
        return self._fps_obtained

    @property
    def device_info(self) -> dict[str, str]:
        """What the source says about its device (e.g. RealSense serial number, model, firmware,
        USB type; the recording's path when playing a file); empty when it cannot tell."""
        return dict(getattr(self._source, "device_info", None) or {})

    def connect(self) -> None:
        """Open the source and start the capture thread. Errors opening the device are raised here.
        After an unplug, connect() again re-opens the source (counters start afresh)."""
        if self._thread is not None:
            if self._thread.is_alive():
                raise CameraError(f"camera {self.name!r} is already connected")
            self.disconnect()  # the stream ended (unplugged): close it before opening again
        with self._cond:
            self._reset_counters()
        try:
            fps = float(self._source.open())
        except CameraError:
            raise
        except Exception as exc:  # device libraries raise all kinds of things; name the camera
            raise CameraError(f"camera {self.name!r}: could not open source: {exc}") from exc
        with self._cond:
            self._fps_obtained = fps
            self._streaming = True
            self._connected_at = time.monotonic()
        self._ever_connected = True
        self._stop.clear()
        self._thread = threading.Thread(target=self._capture_loop, name=f"camera-{self.name}", daemon=True)
        self._thread.start()

    def disconnect(self, timeout_s: float = 2.0) -> None:
        """Stop the capture thread and close the source. The last frame stays available."""
        thread = self._thread
        if thread is None:
            return
        self._stop.set()
        # The loop notices the stop flag after the current read (a frame period at most on a live
        # device); closing first would pull the device out from under that read. A source that
        # delivers nothing is closed anyway after a few periods, which unblocks its read.
        thread.join(min(timeout_s, max(3.0 / float(self.config.fps), 0.25)))
        try:
            self._source.close()
        finally:
            if thread.is_alive():
                thread.join(timeout_s)
            self._thread = None
            with self._cond:
                self._streaming = False
                self._cond.notify_all()

    def io_thread_ids(self) -> dict[str, int]:
        """Native id of the capture thread, for the application's scheduling."""
        thread = self._thread
        return {f"camera-{self.name}": thread.native_id} if thread is not None and thread.native_id else {}

    def __enter__(self) -> Camera:
        self.connect()
        return self

    def __exit__(self, *exc_info) -> None:
        self.disconnect()

    # ------------------------------------------------------------------ capture thread
    def _capture_loop(self) -> None:
        source = self._source
        read_frame = getattr(source, "read_frame", None)
        while not self._stop.is_set():
            try:
                frame = read_frame() if read_frame is not None else _plain_frame(source.read())
            except Exception as exc:  # an unplugged device must not take the process down
                if not self._stop.is_set():  # a read cut short by disconnect() is no fault
                    # A CameraError's own words say what happened; anything else is named by type.
                    self._end_stream(str(exc) if isinstance(exc, CameraError) else f"{type(exc).__name__}: {exc}")
                return
            t_capture = time.monotonic()
            if frame is None:
                if not self._stop.is_set():
                    self._end_stream("end of stream: the source returned no frame (unplugged?)")
                return
            problem = self._check_shapes(frame)
            if problem:
                # Recording a stream whose frames change shape would corrupt the dataset's video.
                self._end_stream(problem)
                return
            image = np.asarray(frame.image)
            image.flags.writeable = False  # shared with every consumer: nobody may draw on it
            depth = None if frame.depth_mm is None else np.asarray(frame.depth_mm)
            if depth is not None:
                depth.flags.writeable = False
            with self._cond:
                self._pass_previous()  # it leaves the history: unread, no consumer can get it now
                self._previous, self._previous_was_read = self._latest, self._latest_was_read
                self._latest = CameraFrame(
                    image=image,
                    t_monotonic=t_capture,
                    index=self._frames,
                    device_frame_number=frame.frame_number,
                    device_timestamp_ms=frame.device_timestamp_ms,
                    timestamp_domain=frame.timestamp_domain,
                    depth_mm=depth,
                )
                self._latest_was_read = False
                self._frames += 1
                self._capture_times.append(t_capture)
                horizon = t_capture - self.config.fps_window_s
                while self._capture_times and self._capture_times[0] < horizon:
                    self._capture_times.popleft()
                self._cond.notify_all()

    def _check_shapes(self, frame: SourceFrame) -> str | None:
        image = np.asarray(frame.image)
        expected = (self.config.height, self.config.width, 3)
        if image.shape != expected or image.dtype != np.uint8:
            return f"source returned a {image.dtype} array of shape {image.shape}, expected {expected} uint8"
        if frame.depth_mm is not None:
            depth = np.asarray(frame.depth_mm)
            if depth.shape != expected[:2] or depth.dtype != np.uint16:
                return (f"source returned a {depth.dtype} depth image of shape {depth.shape}, "
                        f"expected {expected[:2]} uint16")
        return None

    def _end_stream(self, reason: str) -> None:
        with self._cond:
            self._ended = True
            self._streaming = False
            self._last_error = reason
            self._cond.notify_all()

    # ------------------------------------------------------------------ consumers
    def latest(self) -> CameraFrame | None:
        """The newest frame (None before the first one). After an unplug it keeps returning the last
        frame; its `t_monotonic` tells how old it is."""
        with self._cond:
            self._latest_was_read = True
            self._pass_previous()
            return self._latest

    def _pass_previous(self) -> None:
        """The newest frame was handed out: the one before it, if nobody took it, is lost to consumers."""
        if not self._previous_was_read:
            self._overwritten_unread += 1
            self._previous_was_read = True

    def latest_by(self, t_monotonic: float) -> CameraFrame | None:
        """The newest frame that had arrived by `t_monotonic`: a consumer that reads a moment after its
        own tick started takes the frame of that tick, not one that came in meanwhile (which is left
        for the next tick). Falls back to the newest frame when none is that old."""
        with self._cond:
            latest, previous = self._latest, self._previous
            if latest is not None and latest.t_monotonic > t_monotonic and previous is not None:
                self._previous_was_read = True
                return previous
            self._latest_was_read = True
            self._pass_previous()
            return latest

    def newest_arrival(self) -> float | None:
        """When the newest frame arrived (time.monotonic), without counting it as read; None before
        the first frame or when the stream is not running."""
        with self._cond:
            if not self._streaming or self._latest is None:
                return None
            return self._latest.t_monotonic

    def wait_for_frame(self, after_index: int = -1, timeout: float | None = None) -> CameraFrame | None:
        """Block until a frame with `index > after_index` exists and return the newest one. Returns None
        on timeout, or at once when the stream has ended and no such frame will come."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while self._latest is None or self._latest.index <= after_index:
                if not self._streaming:
                    return None
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self._cond.wait(remaining)
            self._latest_was_read = True
            self._pass_previous()
            return self._latest

    def stats(self) -> CameraStats:
        now = time.monotonic()
        with self._cond:
            times = [t for t in self._capture_times if t >= now - self.config.fps_window_s]
            achieved = (len(times) - 1) / (times[-1] - times[0]) if len(times) >= 2 and times[-1] > times[0] else 0.0
            age = None if self._latest is None else now - self._latest.t_monotonic
            stale = age is None or age > self.config.stale_after_s
            skipped = int(getattr(self._source, "frames_skipped", 0) or 0)
            repeated = int(getattr(self._source, "frames_repeated", 0) or 0)
            if self._ended:
                status = STATUS_UNPLUGGED
            elif not self._streaming:
                status = STATUS_DISCONNECTED
            elif self._latest is None:
                status = STATUS_STALE if now - self._connected_at > self.config.stale_after_s else STATUS_STARTING
            else:
                status = STATUS_STALE if stale else STATUS_STREAMING
            return CameraStats(
                frames=self._frames,
                achieved_fps=float(achieved),
                dropped=skipped + self._overwritten_unread,
                stale=stale,
                connected=self._streaming,
                last_error=self._last_error,
                status=status,
                skipped_by_source=skipped,
                overwritten_unread=self._overwritten_unread,
                latest_age_s=age,
                fps_requested=float(self.config.fps),
                fps_obtained=self._fps_obtained,
                repeated_by_source=repeated,
            )


def _plain_frame(image: np.ndarray | None) -> SourceFrame | None:
    """A frame from a source that only returns pixels."""
    return None if image is None else SourceFrame(image=image)
