"""Cameras: the capture-thread `Camera`, its config and stats, and the frame-source backends."""

from __future__ import annotations

from collections.abc import Callable

from drivers.cameras.base import (
    BACKENDS,
    STATUS_DISCONNECTED,
    STATUS_STALE,
    STATUS_STARTING,
    STATUS_STREAMING,
    STATUS_UNPLUGGED,
    Camera,
    CameraConfig,
    CameraError,
    CameraFrame,
    CameraStats,
    FrameSource,
    FrameSourceWithMetadata,
    SourceFrame,
)
from drivers.cameras.opencv_source import OpenCVSource
from drivers.cameras.realsense_source import (
    RealSenseSource,
    RealSenseUnavailableError,
    depth_to_mm,
    list_realsense_serials,
    read_camera_info,
)


def make_source(config: CameraConfig, sim_factory: Callable[[CameraConfig], FrameSource] | None = None) -> FrameSource:
    """Build the frame source a config asks for. Backend "sim" needs `sim_factory` (the simulator
    lives outside the drivers, so the caller wires it)."""
    if config.backend == "opencv":
        if config.device is None:
            raise CameraError(
                f"camera {config.name!r}: backend 'opencv' needs `device` (a /dev/video path, an index or a video file)"
            )
        return OpenCVSource(config.device, config.width, config.height, config.fps,
                            pace_files=config.pace_files, name=config.name)
    if config.backend == "realsense":
        return RealSenseSource(
            config.serial, config.width, config.height, config.fps,
            file=config.file, depth=config.depth, timeout_s=config.frame_timeout_s,
            realtime_playback=config.pace_files, name=config.name,
        )
    if config.backend == "sim":
        if sim_factory is None:
            raise CameraError(
                f"camera {config.name!r}: backend 'sim' has no device; pass a source (e.g. "
                "sim_drivers.camera.SimCameraSource) or a sim_factory"
            )
        return sim_factory(config)
    raise CameraError(f"camera {config.name!r}: unknown backend {config.backend!r}")


__all__ = [
    "BACKENDS",
    "STATUS_DISCONNECTED",
    "STATUS_STALE",
    "STATUS_STARTING",
    "STATUS_STREAMING",
    "STATUS_UNPLUGGED",
    "Camera",
    "CameraConfig",
    "CameraError",
    "CameraFrame",
    "CameraStats",
    "FrameSource",
    "FrameSourceWithMetadata",
    "OpenCVSource",
    "RealSenseSource",
    "RealSenseUnavailableError",
    "SourceFrame",
    "depth_to_mm",
    "list_realsense_serials",
    "make_source",
    "read_camera_info",
]
