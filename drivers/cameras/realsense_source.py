"""Intel RealSense (D435) through pyrealsense2: a camera selected by serial number, or a recording.

Both go through `rs.pipeline`: a plugged-in camera, or a librealsense recording (.bag / .db3,
`file=`) played back with its recorded serial number, frame numbers and timestamps. Each frame's own
frame number counts what the device lost (`frames_skipped`) or sent twice (`frames_repeated`);
its timestamp and timestamp domain are passed on beside the host's capture time. Depth is off
unless asked for; then it is aligned to colour and delivered in millimetres.

pyrealsense2 is imported only when a camera config asks for this backend.
"""

from __future__ import annotations

import collections
import threading
import time
from pathlib import Path

import numpy as np

from drivers.cameras.base import CameraError, SourceFrame

INSTALL_HINT = "pip install 'isr-teleop[realsense]'  (or: pip install pyrealsense2)"

#: Pipeline waits are cut into slices this long, so that `close()` from another thread and the end
#: of a recording are noticed within one slice instead of after a whole frame timeout.
WAIT_SLICE_S = 0.05

#: After a recording's playback reports that it stopped, frames it already dispatched can still be
#: on their way through librealsense's threads (more so on a loaded machine): the recording counts
#: as ended once nothing has arrived for this long after the stop.
END_OF_RECORDING_QUIET_S = 0.3

#: The first frame after start may take longer than the steady-state timeout: the sensor powers up
#: and auto-exposure settles. How long a D435 takes varies with USB link and firmware, so this is a
#: parameter, not a fact the code relies on.
DEFAULT_FIRST_FRAME_TIMEOUT_S = 5.0

#: `camera_info` fields reported by `read_camera_info`, under these keys.
CAMERA_INFO_KEYS = {
    "serial": "serial_number",
    "name": "name",
    "firmware": "firmware_version",
    "usb_type": "usb_type_descriptor",
    "product_line": "product_line",
    "product_id": "product_id",
    "physical_port": "physical_port",
}


class RealSenseUnavailableError(CameraError):
    """The realsense backend was requested but pyrealsense2 is not installed."""


def import_pyrealsense2(camera_name: str = "camera"):
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise RealSenseUnavailableError(
            f"camera {camera_name!r} uses backend 'realsense', which needs the pyrealsense2 package: "
            f"{INSTALL_HINT}. Or use backend 'opencv' with the camera's colour /dev/video node."
        ) from exc
    return rs


def read_camera_info(rs, device) -> dict[str, str]:
    """The `camera_info` fields a device (live or a recording's) supports, by the keys of
    `CAMERA_INFO_KEYS`. A field the device does not report is left out."""
    info: dict[str, str] = {}
    for key, attribute in CAMERA_INFO_KEYS.items():
        field = getattr(rs.camera_info, attribute, None)
        if field is None:
            continue  # an older pyrealsense2 without this field
        try:
            if device.supports(field):
                info[key] = str(device.get_info(field))
        except RuntimeError:
            continue  # a device unplugged while being asked
    return info


def list_realsense_serials() -> list[str]:
    """Serial numbers of the RealSense devices plugged in (for picking `serial` in the rig config)."""
    rs = import_pyrealsense2()
    return [device.get_info(rs.camera_info.serial_number) for device in rs.context().query_devices()]


def timestamp_domain_name(domain) -> str:
    """'hardware_clock', 'system_time' or 'global_time' for an `rs.timestamp_domain`."""
    name = getattr(domain, "name", None)
    return str(name) if name else str(domain).rsplit(".", 1)[-1]


def depth_to_mm(depth: np.ndarray, units_m: float) -> np.ndarray:
    """A z16 depth image in the device's depth units (`units_m` metres per count) as uint16
    millimetres, rounded and clipped to 65535. The D435's default unit is 1 mm: then the image is
    only copied."""
    raw = np.asarray(depth, dtype=np.uint16)
    scale = float(units_m) * 1000.0
    if not np.isfinite(scale) or scale <= 0:
        raise CameraError(f"depth units of {units_m!r} m per count make no sense")
    if abs(scale - 1.0) < 1e-6:  # float32 units: 0.001 arrives as 0.0010000000475
        return np.array(raw, dtype=np.uint16, copy=True)
    return np.clip(np.rint(raw * scale), 0, 65535).astype(np.uint16)


class RealSenseSource:
    """RGB8 colour frames (and optionally aligned depth) from one RealSense or one recording.

    `serial` selects the camera (None = the only one plugged in); with `file`, the recording is
    played instead and `serial`, if given, must be the recording's. `realtime_playback=False` plays
    a recording as fast as it is read, dropping nothing. `timeout_s` without a frame ends the stream
    (`first_frame_timeout_s` for the first frame after `open()`).

    With `depth`, a colour frame is handed out together with the depth frame taken with it: the
    SDK's syncer may first pair it with the previous depth frame and send the matching one a moment
    later, so a colour frame waits for its depth up to `depth_wait_s` (or until the next colour
    frame); one whose depth never comes goes out with the nearest depth frame the syncer offered.
    """

    def __init__(
        self,
        serial: str | None,
        width: int = 640,
        height: int = 480,
        fps: float = 30.0,
        *,
        file: str | Path | None = None,
        depth: bool = False,
        timeout_s: float = 1.0,
        first_frame_timeout_s: float = DEFAULT_FIRST_FRAME_TIMEOUT_S,
        realtime_playback: bool = True,
        depth_wait_s: float | None = None,
        name: str = "camera",
    ) -> None:
        self._rs = import_pyrealsense2(name)  # fail at build time, when the config is checked
        self.serial = None if serial in (None, "") else str(serial)
        self.width = int(width)
        self.height = int(height)
        self.fps = float(fps)
        self.file = None if file is None else str(Path(file).expanduser())
        self.depth = bool(depth)
        self.timeout_s = float(timeout_s)
        self.first_frame_timeout_s = max(float(first_frame_timeout_s), self.timeout_s)
        self.realtime_playback = bool(realtime_playback)
        #: How long a colour frame may wait for its depth frame before it is handed out with the
        #: newest depth there is (default: one colour frame period).
        self.depth_wait_s = 1.0 / self.fps if depth_wait_s is None else float(depth_wait_s)
        self.name = name
        self.fps_obtained = 0.0
        self.frames_skipped = 0
        self.frames_repeated = 0
        self.frames_delivered = 0
        self.device_info: dict[str, str] = {}
        #: The recording's `rs.playback` while one is open (pause()/resume() it to stall the stream).
        self.playback = None
        self._pipeline = None
        self._align = None
        self._last_frame_number: int | None = None
        self._reset_frame_queue()
        # Held while the pipeline is used; close() takes it so it never stops a pipeline mid-wait.
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ FrameSource
    def open(self) -> float:
        rs = self._rs
        if self._pipeline is not None:
            self.close()
        self.frames_skipped = self.frames_repeated = self.frames_delivered = 0
        self._last_frame_number = None
        self.device_info = {}
        self.playback = None
        pipeline = rs.pipeline()
        config = rs.config()
        if self.file is not None:
            if not Path(self.file).is_file():
                raise CameraError(f"camera {self.name!r}: RealSense recording {self.file!r} does not exist")
            config.enable_device_from_file(self.file, repeat_playback=False)
        elif self.serial:
            config.enable_device(self.serial)
        fps = int(round(self.fps))  # the SDK wants an int; the D435 colour sensor offers 6/15/30/60
        config.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, fps)
        if self.depth:
            # Depth at the colour size: the D435's depth modes include 640x480, 848x480 and
            # 1280x720; a colour size without a depth mode fails here, naming both.
            config.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, fps)
        try:
            if self.file is not None and not self.realtime_playback:
                # Set on the resolved device before start, so not even the first frames are
                # played against the clock (start uses the device the config resolved).
                resolved = config.resolve(rs.pipeline_wrapper(pipeline))
                resolved.get_device().as_playback().set_real_time(False)
            profile = pipeline.start(config)
        except RuntimeError as exc:
            raise CameraError(f"camera {self.name!r}: could not start {self._what()} with "
                              f"{self._streams_text()}: {exc}") from exc
        try:
            device = profile.get_device()
            info = read_camera_info(rs, device)
            if self.file is not None:
                info["file"] = self.file
                if self.serial and info.get("serial") != self.serial:
                    raise CameraError(
                        f"camera {self.name!r}: recording {self.file!r} is of the RealSense with serial "
                        f"{info.get('serial')!r}, but the config asks for serial {self.serial!r}"
                    )
                self.playback = device.as_playback()
            stream = profile.get_stream(rs.stream.color).as_video_stream_profile()
            self.fps_obtained = float(stream.fps())
        except BaseException:
            pipeline.stop()
            self.playback = None
            raise
        self.device_info = info
        self._align = rs.align(rs.stream.color) if self.depth else None
        with self._lock:
            self._reset_frame_queue()
            self._pipeline = pipeline
        return self.fps_obtained

    def read(self) -> np.ndarray | None:
        frame = self.read_frame()
        return None if frame is None else frame.image

    def read_frame(self) -> SourceFrame | None:
        """The next colour frame with its device metadata. Raises CameraError when nothing arrives
        within the timeout or a recording has played to its end; returns None once closed."""
        first = self._last_frame_number is None
        timeout = self.first_frame_timeout_s if first else self.timeout_s
        deadline = time.monotonic() + timeout
        playback_stopped_at: float | None = None
        while True:
            with self._lock:
                pipeline = self._pipeline
                if pipeline is None:
                    return None  # closed
                if self._ready:
                    return self._to_source_frame(self._ready.popleft())
                now = time.monotonic()
                if self._held is not None and now >= self._held_until:
                    self._release_held()  # its depth did not come in time: out with the nearest one
                    continue
                wait_s = min(WAIT_SLICE_S, max(deadline - now, 0.0))
                if self._held is not None:
                    wait_s = min(wait_s, self._held_until - now)
                got, frames = pipeline.try_wait_for_frames(int(wait_s * 1000))
                if got:
                    self._sort(frames)
                    continue
                stalled = self._held is None and time.monotonic() >= deadline
            if self._pipeline is None:
                return None  # closed while waiting: that is no fault of the stream
            if self.playback is not None and self._playback_stopped():
                with self._lock:
                    if self._held is not None:
                        self._release_held()  # the last frame of the recording
                        continue
                if playback_stopped_at is None:
                    playback_stopped_at = time.monotonic()
                elif time.monotonic() - playback_stopped_at >= END_OF_RECORDING_QUIET_S:
                    raise CameraError(
                        f"end of stream: camera {self.name!r} played recording {self.file!r} to its end "
                        f"({self.frames_delivered} frames)"
                    )
                continue
            if stalled:
                which = "first frame" if first else "frame"
                raise CameraError(
                    f"camera {self.name!r}: no {which} from {self._what()} within {timeout:.2f} s "
                    "(unplugged, USB link stalled, or the stream stopped)"
                )

    def close(self) -> None:
        with self._lock:  # waits for a read's current slice at most
            pipeline, self._pipeline = self._pipeline, None
            self._reset_frame_queue()
        self._align = None
        self.playback = None
        if pipeline is not None:
            try:
                pipeline.stop()
            except RuntimeError:
                pass  # already stopped by an unplug

    # ------------------------------------------------------------------ frame bookkeeping
    def _reset_frame_queue(self) -> None:
        self._ready: collections.deque = collections.deque()  # framesets to hand out, oldest first
        self._held = None  # a frameset whose colour frame waits for its depth frame
        self._held_until = 0.0

    def _sort(self, frames) -> None:
        """File a frameset from the pipeline: ready to hand out, held for its depth, or skipped.
        Gaps and repeats in the colour frame number are counted here."""
        color = frames.get_color_frame()
        if not color:
            return  # depth alone
        number = int(color.get_frame_number())
        if self._held is not None and number == int(self._held.get_color_frame().get_frame_number()):
            # The syncer emits a frameset each time any stream has a new frame: the same colour
            # frame comes again beside another depth frame. Keep the one nearest in time.
            if self._depth_offset_ms(frames) < self._depth_offset_ms(self._held):
                self._held = frames
            if self._depth_matches(self._held):
                self._release_held()
            return
        if number == self._last_frame_number:
            self.frames_repeated += 1  # already handed out
            return
        self._release_held()  # a newer colour frame: the held one gets no better depth now
        last = self._last_frame_number
        if last is not None and number > last + 1:
            self.frames_skipped += number - last - 1
        # number < last: the device restarted its counter; nothing was lost or repeated.
        self._last_frame_number = number
        if self._align is None or self._depth_matches(frames):
            self._ready.append(frames)
        else:
            self._held = frames
            self._held_until = time.monotonic() + self.depth_wait_s

    def _release_held(self) -> None:
        if self._held is not None:
            self._ready.append(self._held)
            self._held = None

    def _depth_offset_ms(self, frames) -> float:
        """How far apart the frameset's depth and colour frames were taken (inf: no depth)."""
        depth = frames.get_depth_frame()
        if not depth:
            return float("inf")
        return abs(float(depth.get_timestamp()) - float(frames.get_color_frame().get_timestamp()))

    def _depth_matches(self, frames) -> bool:
        """The frameset's depth frame was taken with its colour frame: within half a colour frame
        period. Both timestamps are the device's; if a device stamped the two streams in different
        domains, no depth would match and each frame would wait `depth_wait_s`, never longer."""
        return self._depth_offset_ms(frames) <= 500.0 / (self.fps_obtained or self.fps)

    def _to_source_frame(self, frames) -> SourceFrame:
        color = frames.get_color_frame()
        depth_mm = None
        if self._align is not None:
            frames = self._align.process(frames)
            color = frames.get_color_frame()
            depth = frames.get_depth_frame()
            if depth:  # None when the syncer had no depth frame for this colour frame at all
                depth_mm = depth_to_mm(np.asanyarray(depth.get_data()), depth.get_units())
        # Copy: the SDK recycles the frame buffer once the frame object is released.
        image = np.array(np.asanyarray(color.get_data()), dtype=np.uint8, copy=True)
        self.frames_delivered += 1
        return SourceFrame(
            image=image,
            frame_number=int(color.get_frame_number()),
            device_timestamp_ms=float(color.get_timestamp()),
            timestamp_domain=timestamp_domain_name(color.get_frame_timestamp_domain()),
            depth_mm=depth_mm,
        )

    def _playback_stopped(self) -> bool:
        playback = self.playback
        try:
            return playback is not None and playback.current_status() == self._rs.playback_status.stopped
        except RuntimeError:
            return True  # the playback device is gone

    def _what(self) -> str:
        if self.file is not None:
            return f"RealSense recording {self.file!r}"
        return f"RealSense serial {self.serial}" if self.serial else "the only RealSense plugged in"

    def _streams_text(self) -> str:
        streams = f"colour {self.width}x{self.height} rgb8 @ {self.fps:g} fps"
        if self.depth:
            streams += f" and depth {self.width}x{self.height} z16"
        return streams
