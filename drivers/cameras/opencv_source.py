"""OpenCV / V4L2 frame source: a camera device (path or index) or a video file.

A RealSense D435 also shows up as several /dev/video* nodes (depth, infrared, colour); point
`device` at the colour node (`v4l2-ctl --list-devices`) to use it without pyrealsense2.
"""

from __future__ import annotations

import os
import time

import cv2
import numpy as np

from drivers.cameras.base import CameraError


def _parse_device(device: str | int) -> str | int:
    """'2' means index 2, as on a command line; anything else is a path or URL."""
    if isinstance(device, str) and device.strip().isdigit():
        return int(device.strip())
    return device


def _is_video_file(device: str | int) -> bool:
    return isinstance(device, str) and not device.startswith("/dev/") and os.path.isfile(device)


class OpenCVSource:
    """Frames from `cv2.VideoCapture`, converted BGR → RGB.

    Devices get width and height before fps (V4L2 picks the frame interval for the current size,
    so the other order can silently fall back to a lower rate). A video file plays back paced at
    its own frame rate, like a camera would deliver it, unless `pace_files=False`.
    """

    def __init__(
        self,
        device: str | int,
        width: int = 640,
        height: int = 480,
        fps: float = 30.0,
        *,
        pace_files: bool = True,
        name: str = "camera",
    ) -> None:
        self.device = _parse_device(device)
        self.width = int(width)
        self.height = int(height)
        self.fps = float(fps)
        self.pace_files = pace_files
        self.name = name
        self.is_file = _is_video_file(self.device)
        self.fps_obtained = 0.0
        self.frames_skipped = 0  # V4L2 through OpenCV does not report lost frames
        self._capture: cv2.VideoCapture | None = None
        self._next_deadline = 0.0

    def open(self) -> float:
        if self.is_file:
            capture = cv2.VideoCapture(self.device)
        elif isinstance(self.device, int) or str(self.device).startswith("/dev/video"):
            capture = cv2.VideoCapture(self.device, cv2.CAP_V4L2)
        else:
            capture = cv2.VideoCapture(self.device)
        if not capture.isOpened():
            capture.release()
            raise CameraError(f"camera {self.name!r}: OpenCV could not open {self.device!r}")
        if not self.is_file:
            capture.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
            capture.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
            capture.set(cv2.CAP_PROP_FPS, self.fps)
            capture.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # the newest frame, not a queue of old ones
        got_w = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH))
        got_h = int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if (got_w, got_h) != (self.width, self.height):
            capture.release()
            raise CameraError(
                f"camera {self.name!r}: {self.device!r} delivers {got_w}x{got_h}, "
                f"config asks for {self.width}x{self.height}"
            )
        reported = float(capture.get(cv2.CAP_PROP_FPS) or 0.0)
        # Some drivers cannot tell (0); then the requested rate is the best statement we have.
        self.fps_obtained = reported if np.isfinite(reported) and reported > 0 else self.fps
        self._capture = capture
        self._next_deadline = time.monotonic()
        return self.fps_obtained

    def read(self) -> np.ndarray | None:
        capture = self._capture
        if capture is None:
            return None
        if self.is_file and self.pace_files:
            self._next_deadline += 1.0 / self.fps_obtained
            delay = self._next_deadline - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                self._next_deadline = time.monotonic()  # fell behind: do not try to catch up in a burst
        ok, frame_bgr = capture.read()
        if not ok or frame_bgr is None:
            return None
        if frame_bgr.ndim == 2:
            return cv2.cvtColor(frame_bgr, cv2.COLOR_GRAY2RGB)
        return cv2.cvtColor(frame_bgr, cv2.COLOR_BGR2RGB)

    def close(self) -> None:
        capture, self._capture = self._capture, None
        if capture is not None:
            capture.release()
