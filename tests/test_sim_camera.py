"""The simulated camera: rendering, pacing, the scene, and the frame stamp through real video codecs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.cameras import Camera, CameraConfig
from sim_drivers.camera import (
    STAMP_MODULUS,
    SimCameraSource,
    SimScene,
    decode_frame_index,
    stamp_band_px,
    stamp_frame_index,
)
from sim_drivers.operator import SyntheticOperator

av = pytest.importorskip("av")

GRIPPER_MAX_M = 0.07
READY_Q = np.array([0.0, 1.2, -1.0, 0.0, 0.9, 0.0])
OTHER_Q = np.array([0.6, 1.6, -1.4, 0.2, 1.0, 0.4])


@pytest.fixture(scope="module")
def operator_frames() -> list[tuple[np.ndarray, float]]:
    """Poses along the first (steady) episode, so stamp tests run on real scene content."""
    operator = SyntheticOperator(seed=3)
    window = operator.episode_schedule(0)
    times = np.linspace(window.start_s, window.stop_s, 24)
    return [(s.joints_rad, s.gripper * GRIPPER_MAX_M) for s in map(operator.sample, times)]


@pytest.mark.parametrize("view", ["front", "wrist"])
def test_both_views_render_rgb_frames_of_the_configured_size(view):
    source = SimCameraSource(view, lambda: (READY_Q, 0.05))
    image = source.render(READY_Q, 0.05, frame_index=7)
    assert image.shape == (480, 640, 3) and image.dtype == np.uint8
    assert decode_frame_index(image) == 7
    assert image[stamp_band_px(640):].std() > 10  # a scene, not a flat fill


@pytest.mark.parametrize("view", ["front", "wrist"])
def test_the_arm_is_visible_images_differ_between_poses(view):
    source = SimCameraSource(view, lambda: (READY_Q, 0.05))
    band = stamp_band_px(640)
    first = source.render(READY_Q, 0.05, frame_index=None)[band:].astype(int)
    second = source.render(OTHER_Q, 0.05, frame_index=None)[band:].astype(int)
    changed = np.any(np.abs(first - second) > 30, axis=2).mean()
    assert changed > 0.02, f"only {changed:.1%} of the pixels changed between two arm poses"


def test_gripper_opening_is_visible_in_the_wrist_view():
    source = SimCameraSource("wrist", lambda: (READY_Q, 0.05))
    opened = source.render(READY_Q, 0.07, frame_index=None).astype(int)
    closed = source.render(READY_Q, 0.01, frame_index=None).astype(int)
    assert np.any(np.abs(opened - closed) > 30, axis=2).mean() > 0.01


# ---------------------------------------------------------------------------------- the stamp
def test_stamp_round_trips_over_the_whole_index_range():
    image = np.full((480, 640, 3), 128, np.uint8)
    for index in [0, 1, 2, 3, 255, 256, 1000, 123_456, STAMP_MODULUS - 1]:
        stamp_frame_index(image, index)
        assert decode_frame_index(image) == index
    stamp_frame_index(image, STAMP_MODULUS + 5)
    assert decode_frame_index(image) == 5  # indices wrap at 2**24


def test_decode_rejects_images_without_a_stamp():
    rng = np.random.default_rng(0)
    unstamped = SimCameraSource("front", lambda: (READY_Q, 0.05)).render(READY_Q, 0.05, frame_index=None)
    for image in (
        np.zeros((480, 640, 3), np.uint8),
        np.full((480, 640, 3), 255, np.uint8),
        rng.integers(0, 256, (480, 640, 3), dtype=np.uint8),
        unstamped,
    ):
        with pytest.raises(ValueError):
            decode_frame_index(image)
    with pytest.raises(ValueError):
        decode_frame_index(np.zeros((48, 64, 3), np.uint8))


def test_decode_rejects_a_stamp_with_a_flipped_block():
    image = np.full((480, 640, 3), 128, np.uint8)
    stamp_frame_index(image, 4242)
    block = 640 // 32
    column = 10 * block  # a data block
    image[:block, column : column + block] = 255 - image[:block, column : column + block]
    with pytest.raises(ValueError, match="check"):
        decode_frame_index(image)


def _encode(frames: list[np.ndarray], path: Path, codec: str, crf: int) -> None:
    options = {"crf": str(crf), "preset": "ultrafast" if codec == "libx264" else "12"}
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=30, options=options)
        stream.width, stream.height, stream.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
        for pts, image in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(image, format="rgb24")
            frame.pts = pts
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))


def _decode(path: Path) -> list[np.ndarray]:
    with av.open(str(path)) as container:
        return [frame.to_ndarray(format="rgb24") for frame in container.decode(video=0)]


CODEC_CHAINS = [
    ("libx264", 32, "libx264", 32),
    ("libsvtav1", 38, "libsvtav1", 38),
    ("libx264", 32, "libsvtav1", 38),  # a camera-side h264 file re-encoded into a LeRobot AV1 dataset
]


@pytest.mark.parametrize("first_codec,first_crf,second_codec,second_crf", CODEC_CHAINS)
def test_stamp_survives_two_generations_of_lossy_video(tmp_path, operator_frames, first_codec, first_crf,
                                                       second_codec, second_crf):
    for codec in {first_codec, second_codec}:
        if codec not in av.codecs_available:
            pytest.skip(f"this PyAV build has no {codec}")
    indices = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15,
               31, 32, 1023, 1024, 99_999, 100_000, 2**23 - 1, 2**23]
    views = {v: SimCameraSource(v, lambda: (READY_Q, 0.05)) for v in ("front", "wrist")}
    for view, source in views.items():
        frames = [source.render(q, g, frame_index=i) for (q, g), i in zip(operator_frames, indices)]
        first = tmp_path / f"{view}_1.mkv"
        _encode(frames, first, first_codec, first_crf)
        generation_1 = _decode(first)
        assert [decode_frame_index(f) for f in generation_1] == indices
        # The codec really was lossy: otherwise this test would prove nothing.
        assert np.abs(generation_1[5].astype(int) - frames[5].astype(int)).mean() > 0.3
        second = tmp_path / f"{view}_2.mkv"
        _encode(generation_1, second, second_codec, second_crf)
        assert [decode_frame_index(f) for f in _decode(second)] == indices


# ---------------------------------------------------------------------------------- pacing
def test_capture_thread_gets_the_configured_rate_with_consecutive_stamps():
    source = SimCameraSource("front", lambda: (READY_Q, 0.05), fps=30)
    camera = Camera(CameraConfig(name="front", backend="sim", fps=30, fps_window_s=1.0), source=source)
    camera.connect()
    try:
        frame = camera.wait_for_frame(timeout=2.0)
        stamps = [decode_frame_index(frame.image)]
        times = [frame.t_monotonic]
        while len(stamps) < 20:
            frame = camera.wait_for_frame(frame.index, timeout=2.0)
            assert frame is not None
            stamps.append(decode_frame_index(frame.image))
            times.append(frame.t_monotonic)
        stats = camera.stats()
    finally:
        camera.disconnect()
    assert stats.connected and stats.status == "streaming"
    assert 24 <= stats.achieved_fps <= 36
    rate = (len(times) - 1) / (times[-1] - times[0])
    assert 24 <= rate <= 36
    assert np.all(np.diff(stamps) >= 1)  # every frame is a new one, in order
    assert source.frames_skipped <= 2


class _FakeClock:
    """Stands in for the time module inside sim_drivers.camera: sleeping advances it."""

    def __init__(self) -> None:
        self.now = 100.0

    def monotonic(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += seconds


def test_a_slow_reader_makes_the_source_skip_frames_like_a_real_sensor(monkeypatch):
    import sim_drivers.camera as sim_camera

    clock = _FakeClock()
    monkeypatch.setattr(sim_camera, "time", clock)
    source = SimCameraSource("front", lambda: (READY_Q, 0.05), fps=30)
    assert source.open() == 30
    assert decode_frame_index(source.read()) == 0
    assert decode_frame_index(source.read()) == 1
    assert clock.now == pytest.approx(100.0 + 1 / 30)  # absolute deadlines: one period per frame
    clock.now += 0.25  # the reader went away for a quarter second
    image = source.read()
    assert source.frames_skipped == 6
    assert decode_frame_index(image) == 8
    source.close()
    assert source.read() is None


# ---------------------------------------------------------------------------------- the scene
def test_scene_attaches_the_box_to_a_closed_gripper_and_puts_it_down_on_release():
    scene = SimScene()
    box = scene.boxes[0]
    start = box.position_m.copy()
    scene.update(start + (0.2, 0, 0), 0.01)  # closed, but far away: nothing
    assert scene.held is None
    scene.update(start + (0, 0, 0.01), 0.06)  # near, but open
    assert scene.held is None
    scene.update(start + (0, 0, 0.01), 0.03)
    assert scene.held == box.name
    scene.update(np.array([0.25, 0.12, 0.15]), 0.03)  # carried
    assert scene.boxes[0].position_m[2] == pytest.approx(0.15)
    scene.update(np.array([0.25, 0.12, 0.04]), 0.07)  # released: lands on the table
    assert scene.held is None
    assert np.allclose(scene.boxes[0].position_m, [0.25, 0.12, scene.table_z_m + box.size_m / 2])


def test_the_operator_moves_the_box_between_the_zones():
    operator = SyntheticOperator(seed=5, duration_scale=0.5, idle_s=0.5)
    scene = SimScene()
    source = SimCameraSource("front", lambda: (READY_Q, 0.05), scene=scene)
    for k in range(3):
        window = operator.episode_schedule(k)
        for t in np.arange(window.start_s, window.stop_s, 1 / 30):
            sample = operator.sample(t)
            tcp = source.kinematics.ee_positions(sample.joints_rad)
            scene.update(tcp, sample.gripper * GRIPPER_MAX_M)
        assert scene.held is None
        assert np.allclose(scene.boxes[0].position_m[:2], window.place_xy, atol=0.01), k


def test_a_point_projected_in_floats_lands_on_the_pixel_the_array_projection_gives():
    from sim_drivers.camera import _Painter

    painter = _Painter(320, 240)
    rng = np.random.default_rng(3)
    # At z = focal a point's pixel is (x + cx, y + cy): these land exactly halfway between two
    # sixteenths of a pixel, where the rounding rule decides.
    ties = [[(k + 0.5) / 16 - painter.cx, (k + 0.5) / 16 - painter.cy, painter.focal] for k in range(-40, 40)]
    points = np.concatenate([rng.uniform([-2, -2, 0.02], [2, 2, 3], (2000, 3)),
                             rng.uniform([-50, -50, 0.02], [50, 50, 0.03], (200, 3)),  # far off screen: clipped
                             ties])
    for point in points:
        assert painter._pixel(*point.tolist()) == tuple(painter._pixels(point).tolist())
