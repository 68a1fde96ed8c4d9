"""The RealSense backend through librealsense itself.

No camera is needed: each test records a librealsense software device (sensors and streams whose
frames the test injects, with their own frame numbers and timestamps) to a .db3 file, and the
backend plays it back through `rs.pipeline` via its `file` option, so everything from the pipeline
to the frame handed to the session is the path a plugged-in D435 takes. Playback runs unpaced
(`pace_files=False`): librealsense then drops nothing, so every count below is exact.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np
import pyrealsense2 as rs
import pytest

from drivers.cameras import (
    Camera,
    CameraConfig,
    CameraError,
    FrameSourceWithMetadata,
    RealSenseSource,
    depth_to_mm,
    make_source,
)
from sim_drivers.camera import decode_frame_index, stamp_frame_index

W, H, FPS = 640, 480, 30
FRONT_SERIAL, WRIST_SERIAL = "213622070001", "213622070002"
#: Depth counts of 0.1 mm, so the delivered millimetres differ from the raw counts.
DEPTH_UNITS_M = 0.0001


@dataclass(frozen=True)
class Recording:
    path: str
    serial: str
    frame_numbers: tuple[int, ...]
    first_timestamp_ms: float
    shade: int  # background level: tells the two cameras' pictures apart

    def timestamp_ms(self, frame_number: int) -> float:
        return self.first_timestamp_ms + frame_number * 1000.0 / FPS


def _video_stream(kind, uid: int, fmt, bytes_per_pixel: int) -> rs.video_stream:
    intrinsics = rs.intrinsics()
    intrinsics.width, intrinsics.height = W, H
    intrinsics.fx = intrinsics.fy = 615.0
    intrinsics.ppx, intrinsics.ppy = W / 2, H / 2
    intrinsics.model = rs.distortion.none
    stream = rs.video_stream()
    stream.type, stream.index, stream.uid = kind, 0, uid
    stream.width, stream.height, stream.fps = W, H, FPS
    stream.bpp, stream.fmt, stream.intrinsics = bytes_per_pixel, fmt, intrinsics
    return stream


def colour_image(frame_number: int, shade: int) -> np.ndarray:
    image = np.full((H, W, 3), shade, np.uint8)
    stamp_frame_index(image, frame_number)
    return image


def depth_counts(frame_number: int) -> np.ndarray:
    """Depth in DEPTH_UNITS_M counts: (500 + frame number) mm everywhere, 1 m in a square."""
    counts = np.full((H, W), (500 + frame_number) * 10, np.uint16)
    counts[200:280, 280:360] = 10_000
    return counts


def record_software_camera(
    path,
    serial: str,
    frame_numbers,
    *,
    shade: int = 90,
    with_depth: bool = False,
    depth_frames=None,
    domain=rs.timestamp_domain.hardware_clock,
    first_timestamp_ms: float = 5_000.0,
) -> Recording:
    """Record a D435-like software device: 640x480 RGB8 colour at 30 fps (and z16 depth with
    identity extrinsics to colour), one frame per entry of `frame_numbers` (depth only for those in
    `depth_frames`, when given)."""
    device = rs.software_device()
    device.register_info(rs.camera_info.name, "Intel RealSense D435")
    device.register_info(rs.camera_info.serial_number, serial)
    device.register_info(rs.camera_info.firmware_version, "5.16.0.1")
    device.register_info(rs.camera_info.usb_type_descriptor, "3.2")
    colour_sensor = device.add_sensor("RGB Camera")
    colour_profile = colour_sensor.add_video_stream(_video_stream(rs.stream.color, 0, rs.format.rgb8, 3))
    colour_profile = colour_profile.as_video_stream_profile()
    sensors = [(colour_sensor, colour_profile)]
    if with_depth:
        depth_sensor = device.add_sensor("Stereo Module")
        depth_profile = depth_sensor.add_video_stream(_video_stream(rs.stream.depth, 1, rs.format.z16, 2))
        depth_profile = depth_profile.as_video_stream_profile()
        depth_sensor.add_read_only_option(rs.option.depth_units, DEPTH_UNITS_M)
        identity = rs.extrinsics()
        identity.rotation = [1, 0, 0, 0, 1, 0, 0, 0, 1]
        identity.translation = [0, 0, 0]
        depth_profile.register_extrinsics_to(colour_profile, identity)
        sensors.append((depth_sensor, depth_profile))
    recording = Recording(str(path), serial, tuple(frame_numbers), first_timestamp_ms, shade)
    recorder = rs.recorder(str(path), device)
    for sensor, profile in sensors:
        sensor.open(profile)
        sensor.start(lambda frame: None)
    pixels_in_flight = []  # the injected buffers must outlive the recording
    for number in frame_numbers:
        planes = [(sensors[0], colour_image(number, shade), 3)]
        if with_depth and (depth_frames is None or number in depth_frames):
            planes.append((sensors[1], depth_counts(number), 2))
        for (sensor, profile), pixels, bytes_per_pixel in planes:
            frame = rs.software_video_frame()
            frame.pixels, frame.bpp, frame.stride = pixels, bytes_per_pixel, W * bytes_per_pixel
            frame.timestamp, frame.domain = recording.timestamp_ms(number), domain
            frame.frame_number, frame.profile = number, profile
            if bytes_per_pixel == 2:
                frame.depth_units = DEPTH_UNITS_M
            sensor.on_video_frame(frame)
            pixels_in_flight.append(pixels)
    for sensor, _ in sensors:
        sensor.stop()
        sensor.close()
    del recorder  # closing the recorder writes the file
    return recording


@pytest.fixture
def thread_exceptions(monkeypatch):
    caught: list[BaseException] = []
    monkeypatch.setattr(threading, "excepthook", lambda args: caught.append(args.exc_value))
    return caught


def playback_config(recording: Recording, name: str = "front", **overrides) -> CameraConfig:
    settings = dict(name=name, backend="realsense", file=recording.path, serial=recording.serial,
                    width=W, height=H, fps=FPS, pace_files=False)
    settings.update(overrides)
    return CameraConfig(**settings)


def play_to_the_end(camera: Camera, timeout_s: float = 10.0) -> list:
    """Frames seen while the recording plays (the capture thread may replace some before we look);
    returns once the stream has ended."""
    seen = []
    frame = camera.wait_for_frame(timeout=timeout_s)
    while frame is not None:
        seen.append(frame)
        frame = camera.wait_for_frame(after_index=frame.index, timeout=timeout_s)
    return seen


# ---------------------------------------------------------------------------------- playback
def test_two_recorded_cameras_deliver_their_serials_pixels_frame_numbers_and_timestamps(tmp_path, thread_exceptions):
    front = record_software_camera(tmp_path / "front.db3", FRONT_SERIAL, range(30), shade=60,
                                   domain=rs.timestamp_domain.hardware_clock, first_timestamp_ms=5_000.0)
    wrist = record_software_camera(tmp_path / "wrist.db3", WRIST_SERIAL, range(30), shade=160,
                                   domain=rs.timestamp_domain.global_time, first_timestamp_ms=1.7e12)
    cameras = {rec.serial: (rec, Camera(playback_config(rec, name=f"cam{rec.shade}"))) for rec in (front, wrist)}
    for _, camera in cameras.values():
        camera.connect()
    try:
        for serial, (recording, camera) in cameras.items():
            assert camera.device_info["serial"] == serial
            assert camera.device_info["name"] == "Intel RealSense D435"
            assert camera.device_info["firmware"] == "5.16.0.1"
            assert camera.device_info["file"] == recording.path
            assert camera.fps_obtained == FPS
            seen = play_to_the_end(camera)
            assert seen, "no frame came through"
            for frame in seen:
                assert decode_frame_index(frame.image) == frame.device_frame_number  # the pixels of that frame
                assert frame.image[H // 2, W // 2, 0] == recording.shade  # and of this camera
                assert frame.device_timestamp_ms == pytest.approx(recording.timestamp_ms(frame.device_frame_number))
                assert frame.depth_mm is None  # depth is off unless configured
            assert seen[-1].device_frame_number == 29
            assert [f.index for f in seen] == sorted(f.index for f in seen)
            stats = camera.stats()
            assert stats.frames == 30 and stats.skipped_by_source == 0 and stats.repeated_by_source == 0
            assert stats.status == "unplugged" and not stats.connected
            assert "end of stream" in stats.last_error and recording.path in stats.last_error
        assert cameras[FRONT_SERIAL][1].latest().timestamp_domain == "hardware_clock"
        assert cameras[WRIST_SERIAL][1].latest().timestamp_domain == "global_time"
    finally:
        for _, camera in cameras.values():
            camera.disconnect()
    assert not thread_exceptions


def test_frame_number_gaps_are_counted_as_exact_drops_and_repeats_are_not_passed_on(tmp_path):
    numbers = [0, 1, 2, 5, 6, 6, 7, 10, 11, 12, 20, 21]  # 2 + 2 + 7 = 11 lost, one sent twice
    recording = record_software_camera(tmp_path / "gaps.db3", FRONT_SERIAL, numbers)
    with Camera(playback_config(recording)) as camera:
        seen = play_to_the_end(camera)
        stats = camera.stats()
    for frame in seen:
        assert decode_frame_index(frame.image) == frame.device_frame_number
    assert seen[-1].device_frame_number == 21
    assert stats.skipped_by_source == 11
    assert stats.repeated_by_source == 1
    assert stats.frames == len(set(numbers))
    assert stats.dropped == stats.skipped_by_source + stats.overwritten_unread


def test_the_end_of_a_recording_ends_the_stream_and_connect_plays_it_again(tmp_path, thread_exceptions):
    recording = record_software_camera(tmp_path / "short.db3", FRONT_SERIAL, range(8))
    camera = Camera(playback_config(recording))
    camera.connect()
    first_run = play_to_the_end(camera)
    assert first_run[-1].device_frame_number == 7
    ended = camera.stats()
    assert ended.status == "unplugged" and "played recording" in ended.last_error
    assert camera.latest() is first_run[-1]  # the last frame stays available
    camera.connect()  # closes the ended pipeline and opens the recording again
    second_run = play_to_the_end(camera)
    assert second_run[-1].device_frame_number == 7
    assert all(frame.index == frame.device_frame_number for frame in second_run)  # counted from 0 again
    stats = camera.stats()
    assert stats.frames == 8 and stats.skipped_by_source == 0  # counters start afresh
    camera.disconnect()
    assert not thread_exceptions


class StallingSource(RealSenseSource):
    """A recording whose playback is paused after `deliver` frames, as a camera that stops
    sending: the pipeline's waits then time out exactly as they would on a stalled device.
    Playback runs in real time here: unpaced playback blocks until its frames are read, so pausing
    it from the reading thread could wait on itself."""

    def __init__(self, *args, deliver: int, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.deliver = deliver

    def read_frame(self):
        if self.frames_delivered == self.deliver and self.playback is not None:
            self.playback.pause()
        return super().read_frame()


def test_a_camera_that_stops_delivering_times_out_and_reconnects_when_frames_return(tmp_path, thread_exceptions):
    recording = record_software_camera(tmp_path / "stall.db3", FRONT_SERIAL, range(40))
    config = playback_config(recording, frame_timeout_s=0.3)
    source = StallingSource(recording.serial, W, H, FPS, file=recording.path, timeout_s=config.frame_timeout_s,
                            realtime_playback=True, name=config.name, deliver=5)
    camera = Camera(config, source=source)
    camera.connect()
    seen = play_to_the_end(camera)
    stats = camera.stats()
    assert 5 <= stats.frames < 40  # frames already queued may still come out after the stall
    assert stats.status == "unplugged" and not stats.connected
    assert "no frame from RealSense recording" in stats.last_error and "0.30 s" in stats.last_error
    assert decode_frame_index(camera.latest().image) == seen[-1].device_frame_number
    source.deliver = None  # frames return: the device sends again
    source.realtime_playback = False  # and unpaced, so that every frame can be counted
    camera.connect()
    again = play_to_the_end(camera)
    assert again[-1].device_frame_number == 39 and camera.stats().frames == 40
    camera.disconnect()
    assert not thread_exceptions


def test_disconnect_while_the_stream_stalls_returns_promptly_and_is_no_fault(tmp_path, thread_exceptions):
    recording = record_software_camera(tmp_path / "stall.db3", FRONT_SERIAL, range(10))
    config = playback_config(recording, frame_timeout_s=30.0)
    source = StallingSource(recording.serial, W, H, FPS, file=recording.path, timeout_s=config.frame_timeout_s,
                            realtime_playback=True, name=config.name, deliver=1)
    camera = Camera(config, source=source)
    camera.connect()
    assert camera.wait_for_frame(timeout=10) is not None
    started = time.monotonic()
    camera.disconnect()  # the capture thread is inside a 30 s wait for a frame that will not come
    assert time.monotonic() - started < 5.0
    stats = camera.stats()
    assert stats.status == "disconnected" and stats.last_error is None
    assert not thread_exceptions


# ---------------------------------------------------------------------------------- depth
def test_depth_is_aligned_to_colour_and_delivered_in_millimetres(tmp_path):
    recording = record_software_camera(tmp_path / "depth.db3", WRIST_SERIAL, range(12), with_depth=True)
    with Camera(playback_config(recording, depth=True)) as camera:
        seen = play_to_the_end(camera)
        stats = camera.stats()
    assert stats.frames == 12 and stats.skipped_by_source == 0 and stats.repeated_by_source == 0
    for frame in seen:
        depth = frame.depth_mm
        assert depth.shape == (H, W) and depth.dtype == np.uint16 and not depth.flags.writeable
        # 0.1 mm counts arrive as millimetres; identity extrinsics keep the square where it was.
        assert depth[100, 100] == 500 + frame.device_frame_number
        assert depth[240, 320] == 1000
        assert decode_frame_index(frame.image) == frame.device_frame_number


def test_a_colour_frame_whose_depth_never_comes_is_handed_out_with_the_newest_depth(tmp_path):
    # Depth only for even frames: each odd colour frame waits for its depth, then goes out with the
    # neighbour's depth the syncer paired it with.
    recording = record_software_camera(tmp_path / "depth.db3", WRIST_SERIAL, range(10), with_depth=True,
                                       depth_frames=range(0, 10, 2))
    with Camera(playback_config(recording, depth=True)) as camera:
        seen = play_to_the_end(camera)
        stats = camera.stats()
    assert stats.frames == 10 and stats.skipped_by_source == 0 and stats.repeated_by_source == 0
    for frame in seen:
        number = frame.device_frame_number
        assert frame.depth_mm is not None
        neighbours = {number} if number % 2 == 0 else {number - 1, number + 1}
        assert int(frame.depth_mm[100, 100]) - 500 in neighbours


def test_depth_stays_off_unless_configured_even_when_the_recording_has_it(tmp_path):
    recording = record_software_camera(tmp_path / "depth.db3", WRIST_SERIAL, range(5), with_depth=True)
    with Camera(playback_config(recording)) as camera:
        seen = play_to_the_end(camera)
    assert seen and all(frame.depth_mm is None for frame in seen)


def test_depth_to_mm_converts_device_units():
    counts = np.array([[0, 10, 65535]], np.uint16)
    assert depth_to_mm(counts, np.float32(0.001)).tolist() == [[0, 10, 65535]]
    assert depth_to_mm(counts, 0.0001).tolist() == [[0, 1, 6554]]
    assert depth_to_mm(counts, 0.01).tolist() == [[0, 100, 65535]]  # clipped, never wrapped
    with pytest.raises(CameraError, match="depth units"):
        depth_to_mm(counts, 0.0)


# ---------------------------------------------------------------------------------- config errors
def test_a_recording_of_another_serial_is_refused_naming_both(tmp_path):
    recording = record_software_camera(tmp_path / "front.db3", FRONT_SERIAL, range(3))
    camera = Camera(playback_config(recording, serial=WRIST_SERIAL))
    with pytest.raises(CameraError, match=f"{FRONT_SERIAL}.*{WRIST_SERIAL}"):
        camera.connect()
    assert not camera.is_connected
    # Without a serial, the recording's own is reported.
    with Camera(playback_config(recording, serial=None)) as camera:
        assert camera.device_info["serial"] == FRONT_SERIAL


def test_missing_recording_and_wrong_size_say_what_is_wrong(tmp_path):
    with pytest.raises(CameraError, match="does not exist"):
        Camera(CameraConfig(name="front", backend="realsense", file=str(tmp_path / "none.db3"))).connect()
    recording = record_software_camera(tmp_path / "front.db3", FRONT_SERIAL, range(3))
    with pytest.raises(CameraError, match="front.*1280x720"):
        Camera(playback_config(recording, width=1280, height=720)).connect()


def test_file_and_depth_belong_to_the_realsense_backend():
    with pytest.raises(ValueError, match="file"):
        CameraConfig(name="front", backend="opencv", file="/tmp/x.db3")
    with pytest.raises(ValueError, match="depth"):
        CameraConfig(name="front", backend="sim", depth=True)
    with pytest.raises(ValueError, match="frame_timeout_s"):
        CameraConfig(name="front", backend="realsense", frame_timeout_s=0)


def test_make_source_passes_file_depth_timeout_and_pacing_to_the_backend(tmp_path):
    config = CameraConfig(name="front", backend="realsense", serial=FRONT_SERIAL, file=str(tmp_path / "a.db3"),
                          depth=True, frame_timeout_s=0.7, pace_files=False)
    source = make_source(config)
    assert isinstance(source, RealSenseSource) and isinstance(source, FrameSourceWithMetadata)
    assert (source.file, source.serial, source.depth, source.timeout_s, source.realtime_playback) == (
        str(tmp_path / "a.db3"), FRONT_SERIAL, True, 0.7, False)
