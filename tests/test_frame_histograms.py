"""The frame histograms the recorder logs: a remuxed copy takes its image stats from them, exactly those
of lerobot's sample of the kept frames as recorded, without decoding; a log that is missing, unfinished
or of another recording is ignored (the copy decodes); logs of episodes never committed do not stay."""

from __future__ import annotations

import json
import os
import queue

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from app.datasets import lerobot_api  # noqa: E402
from app.datasets.editing import stats_of_episodes
from app.datasets.features import build_features
from app.datasets.frame_histograms import (
    HISTOGRAMS_DIR,
    FrameHistogramLog,
    episode_log_dir,
    logged_episodes,
    recorded_histograms,
    remove_logs,
)
from app.datasets.layout import committed_episodes
from app.datasets.reader import read_episode
from app.datasets.repair import repair_dataset
from app.recording.recorder import OutcomeKind, RecorderThread
from app.standardize import copy as standardize_copy
from app.standardize.copy import complete_pending
from app.standardize.selectors import every_nth_selector

pytestmark = pytest.mark.batch  # CPU-bound, no clock to keep: it yields the CPU to the real-time tests

FPS = 30
H, W = 240, 320  # big enough for lerobot's stats to downsample (every 2nd pixel)
CAMERAS = ("observation.images.front", "observation.images.wrist")
T0_NS = 1_700_000_000_000_000_000


_Y, _X = np.mgrid[0:H, 0:W]


def image(i: int, camera: int) -> np.ndarray:
    """Gradients that move and change their range with the frame: each frame's stats differ."""
    channels = [(_X * (1 + (i + c) % 3) + _Y * (c + 1) + 5 * i + 90 * camera) % (128 + 32 * ((i + c) % 4))
                for c in range(3)]
    return np.stack(channels, axis=2).astype(np.uint8)


def frame(i: int, episode: int) -> dict:
    return {
        "observation.state": np.array([episode, i, 0, 0, 0, 0, 0.05], dtype=np.float32),
        "action": np.array([episode, -i, 0, 0, 0, 0, 0.05], dtype=np.float32),
        "observation.images.front": image(i + 1000 * episode, 0),
        "observation.images.wrist": image(i + 1000 * episode, 1),
        "observation.ee_pos": np.array([0.3, 0.01 * i, 0.2], dtype=np.float32),
        "capture_time_ns": np.full(4, T0_NS + (1000 * episode + i) * 33_333_333, dtype=np.int64),
    }


def record(raw, episodes: list[tuple[int, bool]], *, log: bool = True) -> list:
    """Record (length, save) episodes through the recorder thread; returns the frames of each."""
    outcomes: queue.Queue = queue.Queue()
    recorder = RecorderThread(raw, fps=FPS, features=build_features(("front", "wrist"), H, W), robot_type="piper",
                              vcodec="h264", encoder_threads=1, crf=23, preset="ultrafast", gop=1,
                              on_outcome=outcomes.put, log_frame_histograms=log, max_queued_frames=1000)
    recorder.start()
    frames = []
    try:
        for n, (length, save) in enumerate(episodes):
            recorder.begin("a task")
            episode = [frame(i, n) for i in range(length)]
            for f in episode:
                assert recorder.add(dict(f))
            recorder.end(save=save)
            outcome = outcomes.get(timeout=60)
            assert outcome.kind == (OutcomeKind.SAVED if save else OutcomeKind.DISCARDED), outcome.message
            frames.append(episode)
    finally:
        recorder.stop()
    return frames


def test_a_remuxed_copy_takes_the_stats_of_lerobots_sample_of_the_kept_frames_from_the_log(tmp_path, monkeypatch):
    raw, isr = tmp_path / "raw", tmp_path / "isr"
    [frames] = record(raw, [(240, True)])
    assert logged_episodes(raw) == [0]
    decoded = []
    real_copy = standardize_copy.copy_frame_packets

    def copy_spy(*args, decode=(), **kwargs):
        decoded.append(len(decode))
        return real_copy(*args, decode=decode, **kwargs)

    monkeypatch.setattr(standardize_copy, "copy_frame_packets", copy_spy)
    [result] = complete_pending(raw, isr, every_nth_selector(2))
    assert result.info["video"] == "remux" and result.info["image_stats"] == "recorded frames"
    assert decoded == [0, 0]  # neither camera decoded a frame
    sample = lerobot_api.stats_sample_positions(result.kept)
    assert 100 <= len(sample) < result.kept
    stored = stats_of_episodes(isr, committed_episodes(isr))[0]
    for key in CAMERAS:
        expected = lerobot_api.image_stats([frames[int(result.indices[j])][key] for j in sample], result.kept)
        for name in ("mean", "std", "min", "max", "q01", "q50", "q99"):
            np.testing.assert_allclose(stored[key][name].reshape(-1), expected[name] / 255, rtol=1e-6, err_msg=name)
        assert stored[key]["count"].tolist() == expected["count"].tolist() == [result.kept * (H // 2) * (W // 2)]
    # complete_pending leaves the log alone: removing it is the copy worker's, once its copy is done.
    assert logged_episodes(raw) == [0]


def test_without_a_matching_finished_log_the_copy_decodes_its_sample(tmp_path):
    raw = tmp_path / "raw"
    record(raw, [(40, True), (40, True), (40, True), (40, True)])
    assert logged_episodes(raw) == [0, 1, 2, 3]
    # 1: another recording's (its first capture time differs); 2: unfinished (no meta.json); 3: cut short.
    meta_path = episode_log_dir(raw, 1) / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta["first_capture_time_ns"][0] += 1
    meta_path.write_text(json.dumps(meta))
    (episode_log_dir(raw, 2) / "meta.json").unlink()
    with open(episode_log_dir(raw, 3) / f"{CAMERAS[0]}.bin", "r+b") as f:
        f.truncate(1000)
    times = {k: read_episode(raw, k).columns["capture_time_ns"] for k in range(4)}
    assert recorded_histograms(raw, 0, CAMERAS[0], times[0]) is not None
    assert recorded_histograms(raw, 0, CAMERAS[0], times[0][:-1]) is None  # another length
    for k in (1, 2, 3):
        assert recorded_histograms(raw, k, CAMERAS[0], times[k]) is None, k
    results = complete_pending(raw, tmp_path / "isr", every_nth_selector(3))
    assert [r.info["image_stats"] for r in results] == ["recorded frames"] + ["decoded frames"] * 3
    assert all(r.info["video"] == "remux" for r in results)


def test_no_log_stays_of_an_episode_that_is_not_committed(tmp_path):
    raw = tmp_path / "raw"
    record(raw, [(30, True), (30, False)])  # the discarded one's index is the next episode's
    assert logged_episodes(raw) == [0]
    record(raw, [(30, True)], log=False)
    assert logged_episodes(raw) == [0]
    # What a crash mid-episode leaves (an unfinished log at the next index) and a stray folder.
    FrameHistogramLog(raw, 2, list(CAMERAS)).add(frame(0, 2))
    FrameHistogramLog(raw, 7, list(CAMERAS)).discard()
    assert logged_episodes(raw) == [0, 2]
    repair_dataset(raw)
    assert logged_episodes(raw) == [0]
    assert remove_logs(raw, below=1) == [0]
    repair_dataset(raw)
    assert not (raw / HISTOGRAMS_DIR).exists()


def test_a_dataset_with_no_committed_episode_loses_its_logs_and_its_empty_skeleton(tmp_path):
    raw = tmp_path / "raw"
    (raw / "meta").mkdir(parents=True)
    FrameHistogramLog(raw, 0, list(CAMERAS)).add(frame(0, 0))
    repair_dataset(raw)
    assert not raw.exists()


@pytest.mark.parametrize("size", [(480, 640), (200, 280)])
def test_a_frame_histogram_is_lerobots_downsampled_pixels_counted(size):
    rng = np.random.default_rng(3)
    image = rng.integers(0, 256, (*size, 3), dtype=np.uint8)
    histogram, pixels = lerobot_api.frame_histogram(image)
    factor = 4 if size == (480, 640) else 1  # lerobot leaves frames under 300 pixels as they are
    small = image[::factor, ::factor]
    assert pixels == small.shape[0] * small.shape[1]
    for channel in range(3):
        assert histogram[channel].tolist() == np.bincount(small[..., channel].ravel(), minlength=256).tolist()

