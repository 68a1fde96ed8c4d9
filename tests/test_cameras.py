"""drivers.cameras: the capture thread, its statistics, and the OpenCV and RealSense backends."""

from __future__ import annotations

import sys
import threading

import cv2
import numpy as np
import pytest

from drivers.cameras import (
    Camera,
    CameraConfig,
    CameraError,
    FrameSource,
    FrameSourceWithMetadata,
    OpenCVSource,
    RealSenseSource,
    RealSenseUnavailableError,
    SourceFrame,
    make_source,
)
from sim_drivers.camera import decode_frame_index, stamp_frame_index

W, H = 640, 480


@pytest.fixture
def thread_exceptions(monkeypatch):
    """Exceptions that escaped any thread during the test (there must be none)."""
    caught: list[BaseException] = []
    monkeypatch.setattr(threading, "excepthook", lambda args: caught.append(args.exc_value))
    return caught


class ScriptedSource:
    """A FrameSource that plays a list of frames as fast as it is read, then ends (None) or raises."""

    def __init__(self, count: int, *, fail_with: BaseException | None = None, skipped: int = 0,
                 gate: threading.Event | None = None) -> None:
        self.count = count
        self.fail_with = fail_with
        self.frames_skipped = skipped
        self.gate = gate
        self.produced = 0
        self.opened = self.closed = False

    def open(self) -> float:
        self.opened = True
        return 30.0

    def read(self):
        if self.gate is not None:
            self.gate.wait()
        if self.produced >= self.count:
            if self.fail_with is not None:
                raise self.fail_with
            return None
        image = np.zeros((H, W, 3), np.uint8)
        stamp_frame_index(image, self.produced)
        self.produced += 1
        return image

    def close(self) -> None:
        self.closed = True


class BlockingSource:
    """Never delivers a frame until closed (a camera that opened but streams nothing)."""

    def __init__(self) -> None:
        self.released = threading.Event()

    def open(self) -> float:
        return 30.0

    def read(self):
        self.released.wait()
        return None

    def close(self) -> None:
        self.released.set()


# ---------------------------------------------------------------------------------- config
def test_config_rejects_bad_values_naming_the_key():
    with pytest.raises(ValueError, match="backend"):
        CameraConfig(name="front", backend="usb")
    with pytest.raises(ValueError, match="width"):
        CameraConfig(name="front", backend="sim", width=0)
    with pytest.raises(ValueError, match="fps"):
        CameraConfig(name="front", backend="sim", fps=-1)
    with pytest.raises(ValueError, match="name"):
        CameraConfig(name="", backend="sim")


def test_sources_satisfy_the_frame_source_protocol():
    assert isinstance(ScriptedSource(1), FrameSource)
    assert isinstance(OpenCVSource("/nonexistent.mp4"), FrameSource)


# ---------------------------------------------------------------------------------- capture thread
def test_end_of_stream_is_an_unplug_the_last_frame_stays_available(thread_exceptions):
    source = ScriptedSource(5)
    camera = Camera(CameraConfig(name="cam", backend="sim"), source=source)
    camera.connect()
    frame = camera.wait_for_frame(after_index=3, timeout=5)
    assert frame is not None and frame.index == 4
    assert camera.wait_for_frame(after_index=4, timeout=5) is None  # returns at once: nothing more will come
    stats = camera.stats()
    assert stats.status == "unplugged" and not stats.connected
    assert "end of stream" in stats.last_error
    assert stats.frames == 5
    latest = camera.latest()
    assert latest is frame and decode_frame_index(latest.image) == 4
    assert latest.age_s() >= 0
    camera.disconnect()
    assert source.closed and camera.latest() is frame
    assert not thread_exceptions


def test_a_source_that_raises_is_recorded_not_propagated(thread_exceptions):
    camera = Camera(CameraConfig(name="cam", backend="sim"), source=ScriptedSource(3, fail_with=OSError("USB gone")))
    camera.connect()
    assert camera.wait_for_frame(after_index=2, timeout=5) is None
    stats = camera.stats()
    assert stats.status == "unplugged"
    assert stats.last_error == "OSError: USB gone"
    assert camera.latest().index == 2
    camera.disconnect()
    assert not thread_exceptions


def test_frames_nobody_read_count_as_dropped_with_what_the_source_lost():
    gate = threading.Event()
    source = ScriptedSource(6, skipped=2, gate=gate)
    camera = Camera(CameraConfig(name="cam", backend="sim"), source=source)
    camera.connect()
    gate.set()  # six frames arrive with no consumer looking
    assert camera.wait_for_frame(after_index=5, timeout=5) is None  # returns when the stream ends
    stats = camera.stats()
    # Frames 0..3 left the camera's two-frame history before anyone looked; 4 can still be taken
    # (latest_by) and 5 is the unread latest.
    assert stats.overwritten_unread == 4
    assert stats.skipped_by_source == 2
    assert stats.dropped == 6
    # Taking the newest passes over frame 4 for good.
    assert camera.latest().index == 5
    assert camera.stats().overwritten_unread == 5
    camera.disconnect()


def test_latest_by_takes_the_frame_that_had_arrived_by_then_and_leaves_the_newer_one():
    gate = threading.Event()
    camera = Camera(CameraConfig(name="cam", backend="sim"), source=ScriptedSource(2, gate=gate))
    camera.connect()
    gate.set()
    assert camera.wait_for_frame(after_index=1, timeout=5) is None  # both frames in, stream ended
    # A tick that began between the two arrivals gets the first frame; the second stays unread for
    # the next tick, and nothing counts as lost.
    assert camera.newest_arrival() is None  # the stream has ended: no phase to follow
    with camera._cond:  # noqa: SLF001 - arrival times of the two frames
        between = (camera._previous.t_monotonic + camera._latest.t_monotonic) / 2
    taken = camera.latest_by(between)
    assert taken.index == 0
    assert camera.stats().overwritten_unread == 0
    assert camera.latest().index == 1
    assert camera.stats().overwritten_unread == 0
    # Before any frame had arrived: the oldest one kept (no older exists).
    assert camera.latest_by(0.0).index == 0
    camera.disconnect()


def test_wait_for_frame_times_out_and_stale_is_reported_without_frames():
    source = BlockingSource()
    camera = Camera(CameraConfig(name="cam", backend="sim", stale_after_s=0.01), source=source)
    assert camera.stats().status == "disconnected"
    camera.connect()
    assert camera.wait_for_frame(timeout=0.05) is None
    stats = camera.stats()
    assert stats.connected and stats.stale and stats.status == "stale" and stats.frames == 0
    camera.disconnect()
    stats = camera.stats()
    assert not stats.connected and stats.status == "disconnected" and stats.last_error is None


def test_connect_twice_is_an_error_and_context_manager_disconnects():
    source = BlockingSource()
    with Camera(CameraConfig(name="cam", backend="sim"), source=source) as camera:
        with pytest.raises(CameraError, match="already connected"):
            camera.connect()
    assert source.released.is_set()
    assert not camera.is_connected


def test_connect_again_after_an_unplug_reopens_the_source():
    source = ScriptedSource(2)
    camera = Camera(CameraConfig(name="cam", backend="sim"), source=source)
    camera.connect()
    assert camera.wait_for_frame(after_index=1, timeout=5) is None
    assert camera.stats().status == "unplugged" and source.closed is False
    source.count = 4  # plugged back in, with more to give
    camera.connect()
    assert source.closed  # the dead stream was closed before re-opening
    assert camera.wait_for_frame(after_index=1, timeout=5) is None
    stats = camera.stats()
    assert stats.frames == 2 and stats.status == "unplugged"
    assert decode_frame_index(camera.latest().image) == 3
    camera.disconnect()


def test_frames_of_the_wrong_shape_end_the_stream_with_a_reason():
    camera = Camera(CameraConfig(name="cam", backend="sim", width=320, height=240), source=ScriptedSource(3))
    camera.connect()
    assert camera.wait_for_frame(timeout=5) is None
    stats = camera.stats()
    assert stats.status == "unplugged" and "(240, 320, 3)" in stats.last_error and stats.frames == 0
    camera.disconnect()


def test_frames_are_read_only_so_consumers_cannot_corrupt_each_other():
    camera = Camera(CameraConfig(name="cam", backend="sim"), source=ScriptedSource(1))
    camera.connect()
    frame = camera.wait_for_frame(timeout=5)
    camera.disconnect()
    with pytest.raises(ValueError):
        frame.image[0, 0, 0] = 1


class MetadataSource(ScriptedSource):
    """Frames with device metadata: frame numbers from `numbers`, a timestamp, optional depth."""

    def __init__(self, numbers, *, depth_shape=None, end_with: BaseException | None = None) -> None:
        super().__init__(len(numbers), fail_with=end_with)
        self.numbers = list(numbers)
        self.depth_shape = depth_shape
        self.device_info = {"serial": "S1"}

    def read_frame(self):
        if self.produced >= self.count:
            if self.fail_with is not None:
                raise self.fail_with
            return None
        number = self.numbers[self.produced]
        image = self.read()
        depth = None if self.depth_shape is None else np.full(self.depth_shape, number, np.uint16)
        return SourceFrame(image=image, frame_number=number, device_timestamp_ms=10.0 * number,
                           timestamp_domain="hardware_clock", depth_mm=depth)


def test_a_source_with_metadata_passes_frame_number_timestamp_and_depth_through():
    source = MetadataSource([7, 8, 9], depth_shape=(H, W))
    assert isinstance(source, FrameSourceWithMetadata) and not isinstance(ScriptedSource(1), FrameSourceWithMetadata)
    with Camera(CameraConfig(name="cam", backend="sim"), source=source) as camera:
        assert camera.wait_for_frame(after_index=2, timeout=5) is None
        frame = camera.latest()
        assert camera.device_info == {"serial": "S1"}
    assert (frame.index, frame.device_frame_number, frame.device_timestamp_ms, frame.timestamp_domain) == (
        2, 9, 90.0, "hardware_clock")
    assert frame.depth_mm[0, 0] == 9 and not frame.depth_mm.flags.writeable
    assert decode_frame_index(frame.image) == 2


def test_frames_from_a_plain_source_carry_no_device_metadata():
    with Camera(CameraConfig(name="cam", backend="sim"), source=ScriptedSource(1)) as camera:
        frame = camera.wait_for_frame(timeout=5)
        assert camera.device_info == {}
    assert frame.device_frame_number is None and frame.device_timestamp_ms is None
    assert frame.timestamp_domain is None and frame.depth_mm is None


def test_a_depth_image_of_the_wrong_shape_ends_the_stream_with_a_reason():
    with Camera(CameraConfig(name="cam", backend="sim"), source=MetadataSource([0], depth_shape=(H, W, 3))) as camera:
        assert camera.wait_for_frame(timeout=5) is None
        stats = camera.stats()
    assert stats.status == "unplugged" and "depth" in stats.last_error and f"({H}, {W})" in stats.last_error


def test_a_camera_error_from_the_source_is_the_reason_word_for_word():
    source = MetadataSource([0, 1], end_with=CameraError("end of stream: recording x.db3 played to its end"))
    with Camera(CameraConfig(name="cam", backend="sim"), source=source) as camera:
        assert camera.wait_for_frame(after_index=1, timeout=5) is None
        assert camera.stats().last_error == "end of stream: recording x.db3 played to its end"


# ---------------------------------------------------------------------------------- make_source
def test_make_source_builds_each_backend_or_says_what_is_missing():
    assert isinstance(make_source(CameraConfig(name="f", backend="opencv", device="/dev/video4")), OpenCVSource)
    with pytest.raises(CameraError, match="device"):
        make_source(CameraConfig(name="f", backend="opencv"))
    with pytest.raises(CameraError, match="sim"):
        make_source(CameraConfig(name="f", backend="sim"))
    with pytest.raises(CameraError, match="sim"):
        Camera(CameraConfig(name="f", backend="sim"))
    sentinel = ScriptedSource(1)
    assert make_source(CameraConfig(name="f", backend="sim"), sim_factory=lambda cfg: sentinel) is sentinel


# ---------------------------------------------------------------------------------- OpenCV
@pytest.fixture
def stamped_video(tmp_path):
    """A 20-frame MJPG file at 60 fps: stamped indices and a pure red patch (to catch BGR/RGB mix-ups)."""
    path = tmp_path / "camera.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 60.0, (W, H))
    assert writer.isOpened()
    for index in range(20):
        rgb = np.full((H, W, 3), 90, np.uint8)
        rgb[200:300, 200:400] = (255, 0, 0)
        stamp_frame_index(rgb, index)
        writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    writer.release()
    return path


def test_opencv_backend_plays_a_video_file_then_reports_it_unplugged(stamped_video, thread_exceptions):
    config = CameraConfig(name="file", backend="opencv", device=str(stamped_video), fps=60, stale_after_s=0.005)
    camera = Camera(config)
    camera.connect()
    assert camera.fps_obtained == pytest.approx(60.0)
    stamps = []
    frame = camera.wait_for_frame(timeout=5)
    while frame is not None:
        stamps.append(decode_frame_index(frame.image))
        frame = camera.wait_for_frame(frame.index, timeout=5)
    stats = camera.stats()
    assert stamps == sorted(stamps) and stamps[-1] == 19  # in order, through to the last frame
    assert stats.frames == 20 and stats.status == "unplugged" and not stats.connected
    assert stats.stale and "end of stream" in stats.last_error
    last = camera.latest()
    assert decode_frame_index(last.image) == 19
    r, g, b = last.image[250, 300]
    assert r > 200 and g < 60 and b < 60, "frames must be RGB"
    camera.disconnect()
    assert not thread_exceptions


def test_opencv_backend_names_the_device_it_cannot_open():
    camera = Camera(CameraConfig(name="front", backend="opencv", device="/dev/video97"))
    with pytest.raises(CameraError, match="front.*video97"):
        camera.connect()
    assert not camera.is_connected


def test_opencv_backend_refuses_a_file_of_the_wrong_size(stamped_video):
    source = OpenCVSource(str(stamped_video), width=1280, height=720)
    with pytest.raises(CameraError, match="640x480"):
        source.open()


# ---------------------------------------------------------------------------------- RealSense
# The backend itself is tested through librealsense in test_realsense.py.
def test_realsense_without_pyrealsense2_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # makes `import pyrealsense2` fail
    config = CameraConfig(name="wrist", backend="realsense", serial="123456789012")
    for build in (lambda: make_source(config), lambda: Camera(config), lambda: RealSenseSource("1")):
        with pytest.raises(RealSenseUnavailableError) as info:
            build()
        assert "pip install 'isr-teleop[realsense]'" in str(info.value)
    assert "wrist" in str(pytest.raises(RealSenseUnavailableError, make_source, config).value)


def test_other_backends_do_not_need_pyrealsense2(monkeypatch, stamped_video):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    source = make_source(CameraConfig(name="f", backend="opencv", device=str(stamped_video)))
    assert isinstance(source, OpenCVSource)
    assert source.open() > 0 and source.read() is not None
    source.close()
