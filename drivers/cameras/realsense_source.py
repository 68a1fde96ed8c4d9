"""Intel RealSense (D435) colour stream through pyrealsense2, selected by serial number.

pyrealsense2 is an optional extra; it is imported only when a camera config asks for this backend.
"""

from __future__ import annotations

import numpy as np

from drivers.cameras.base import CameraError

INSTALL_HINT = "pip install 'isr-teleop[realsense]'  (or: pip install pyrealsense2)"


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


def list_realsense_serials() -> list[str]:
    """Serial numbers of the RealSense devices plugged in (for picking `serial` in the rig config)."""
    rs = import_pyrealsense2()
    return [device.get_info(rs.camera_info.serial_number) for device in rs.context().query_devices()]


class RealSenseSource:
    """RGB8 colour frames from one RealSense, with lost frames counted from frame-number gaps."""

    def __init__(
        self,
        serial: str | None,
        width: int = 640,
        height: int = 480,
        fps: float = 30.0,
        *,
        timeout_s: float = 1.0,
        name: str = "camera",
    ) -> None:
        self._rs = import_pyrealsense2(name)  # fail at build time, when the config is checked
        self.serial = serial
        self.width = int(width)
        self.height = int(height)
        self.fps = float(fps)
        self.timeout_ms = int(timeout_s * 1000)
        self.name = name
        self.fps_obtained = 0.0
        self.frames_skipped = 0
        self._pipeline = None
        self._last_frame_number: int | None = None

    def open(self) -> float:
        rs = self._rs
        pipeline = rs.pipeline()
        config = rs.config()
        if self.serial:
            config.enable_device(str(self.serial))
        # The D435 colour sensor offers 6/15/30/60 fps at 640x480; the SDK wants an int.
        config.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, int(round(self.fps)))
        try:
            profile = pipeline.start(config)
        except RuntimeError as exc:
            which = f"serial {self.serial}" if self.serial else "the first device"
            raise CameraError(
                f"camera {self.name!r}: could not start RealSense {which} at "
                f"{self.width}x{self.height}@{self.fps:g}: {exc}"
            ) from exc
        stream = profile.get_stream(rs.stream.color).as_video_stream_profile()
        self.fps_obtained = float(stream.fps())
        self._pipeline = pipeline
        self._last_frame_number = None
        return self.fps_obtained

    def read(self) -> np.ndarray | None:
        pipeline = self._pipeline
        if pipeline is None:
            return None
        # A timeout or an unplug raises RuntimeError; the Camera records it as the stream's end.
        frames = pipeline.wait_for_frames(self.timeout_ms)
        color = frames.get_color_frame()
        if not color:
            return None
        number = int(color.get_frame_number())
        if self._last_frame_number is not None and number > self._last_frame_number + 1:
            self.frames_skipped += number - self._last_frame_number - 1
        self._last_frame_number = number
        # Copy: the SDK recycles the frame buffer once the frame object is released.
        return np.array(np.asanyarray(color.get_data()), dtype=np.uint8, copy=True)

    def close(self) -> None:
        pipeline, self._pipeline = self._pipeline, None
        if pipeline is not None:
            try:
                pipeline.stop()
            except RuntimeError:
                pass  # already stopped by an unplug
