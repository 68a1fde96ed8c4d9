"""The standardized copy: read from the raw dataset on disk, keep the selected frames."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from app.datasets.features import build_features  # noqa: E402
from app.datasets.layout import read_info  # noqa: E402
from app.datasets.reader import read_episode
from app.datasets.writer import EpisodeDatasetWriter
from app.standardize.copy import (
    ISR_META_PATH,
    StandardizeOrderError,
    complete_pending,
    pending_episodes,
    read_isr_meta,
    standardize_episode,
)
from app.standardize.selectors import Selection, default_isr_selector, every_nth_selector

pytestmark = pytest.mark.batch  # CPU-bound, no clock to keep: it yields the CPU to the real-time tests

FPS = 30
H, W = 48, 64
LENGTHS = (30, 24)
T0_NS = 1_700_000_000_000_000_000


def grey_level(i: int) -> int:
    return 8 * i  # < 256 for the 30-frame episodes; 8 apart so lossy video still tells frames apart


def ee_path(i: int) -> np.ndarray:
    """A pause, a move along y, a pause: ISR should thin out the pauses."""
    s = np.clip((i - 8) / 12, 0.0, 1.0)
    return np.array([0.30, 0.20 * s, 0.15], dtype=np.float32)


def make_frame(i: int, episode: int) -> dict:
    image = np.full((H, W, 3), grey_level(i), dtype=np.uint8)
    gripper_m = 0.07 if i < 22 else 0.02  # closes near the end
    return {
        "observation.state": np.array([episode, i, 0.1, 0.2, 0.3, 0.4, gripper_m], dtype=np.float32),
        "action": np.array([episode, -i, 0, 0, 0, 0, gripper_m], dtype=np.float32),
        "observation.images.front": image,
        "observation.images.wrist": 255 - image,
        "observation.ee_pos": ee_path(i),
        # Ticks 1/30 s apart with a 5 ms jitter on every 4th one; sources stamped slightly later.
        "capture_time_ns": np.array(
            [T0_NS + i * 33_333_333 + (5_000_000 if i % 4 == 0 else 0) + k * 1000 for k in range(4)], dtype=np.int64
        ),
        "task": f"task {episode}",
    }


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    root = tmp_path_factory.mktemp("std") / "raw"
    writer = EpisodeDatasetWriter(root, fps=FPS, features=build_features(("front", "wrist"), H, W))
    for length in LENGTHS:
        index = writer.open()
        for i in range(length):
            writer.add_frame(make_frame(i, index))
        writer.save()
    return root


def test_read_episode_gives_columns_and_lazy_frames(raw):
    episode = read_episode(raw, 1)
    assert episode.length == 24 and episode.fps == FPS and episode.task == "task 1"
    assert episode.columns["observation.state"].shape == (24, 7)
    assert episode.columns["capture_time_ns"].dtype == np.int64 and episode.columns["capture_time_ns"].shape == (24, 4)
    np.testing.assert_array_equal(episode.columns["frame_index"], np.arange(24))
    np.testing.assert_array_equal(episode.columns["observation.state"][:, 1], np.arange(24))
    assert episode.video_keys == ["observation.images.front", "observation.images.wrist"]
    frames = list(episode.frames("observation.images.front"))
    assert len(frames) == 24 and frames[0].shape == (H, W, 3) and frames[0].dtype == np.uint8
    assert [round(f.mean() / 8) for f in frames] == list(range(24))
    with pytest.raises(IndexError):
        read_episode(raw, 2)


def test_copy_keeps_the_selected_rows_and_frames(raw):
    isr = raw.parent / "isr"  # the product's layout: {name}/raw and {name}/isr
    result = standardize_episode(raw, isr, 0, every_nth_selector(3))
    expected = np.array([0, 3, 6, 9, 12, 15, 18, 21, 24, 27, 29])
    np.testing.assert_array_equal(result.indices, expected)
    assert (result.kept, result.total) == (11, 30)
    assert result.saved.video_frames == {"observation.images.front": 11, "observation.images.wrist": 11}

    source, copy = read_episode(raw, 0), read_episode(isr, 0)
    assert copy.length == 11 and copy.task == "task 0"
    np.testing.assert_array_equal(copy.columns["source_frame_index"], expected)
    for key in ("observation.state", "action", "observation.ee_pos", "capture_time_ns"):
        np.testing.assert_array_equal(copy.columns[key], source.columns[key][expected])
    # Re-timed to the fixed grid; the real times stay in capture_time_ns.
    np.testing.assert_allclose(copy.columns["timestamp"], np.arange(11) / FPS, atol=1e-6)
    np.testing.assert_array_equal(copy.columns["frame_index"], np.arange(11))
    front = [f.mean() for f in copy.frames("observation.images.front")]
    wrist = [f.mean() for f in copy.frames("observation.images.wrist")]
    # Twice lossy (raw, then copy), still nearest to the right source frame.
    assert [int(round(g / 8)) for g in front] == expected.tolist()
    assert [int(round((255 - g) / 8)) for g in wrist] == expected.tolist()

    info = read_info(isr)
    assert "source_frame_index" in info["features"] and info["fps"] == FPS and info["robot_type"] == "piper"
    meta = read_isr_meta(isr)
    assert meta["version"] == 1 and meta["source"] == "../raw"
    entry = meta["episodes"]["0"]
    # The raw videos have lerobot's keyframe every 2 frames, so the copy's frames were re-encoded.
    assert "frame 1 of the episode in file-000.mp4" in entry.pop("video_reason")
    assert entry == {
        "kept": 11,
        "total": 30,
        "kept_ratio": pytest.approx(11 / 30),
        "selector": "every_nth",
        "n": 3,
        "video": "reencode",
    }

    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset("local/isr", root=isr, video_backend="pyav")
    assert len(ds) == 11
    item = ds[4]
    assert int(item["source_frame_index"]) == 12
    assert abs(item["observation.images.front"].mean().item() * 255 - grey_level(12)) < 4


def test_copies_are_written_in_order(raw, tmp_path):
    isr = tmp_path / "isr"
    with pytest.raises(StandardizeOrderError, match="can only be copied as episode 0"):
        standardize_episode(raw, isr, 1, every_nth_selector(2))
    assert pending_episodes(raw, isr) == [0, 1]


def test_bad_selections_are_refused_before_writing(raw, tmp_path):
    isr = tmp_path / "isr"
    for indices in ([3, 1], [0, 0, 5], [0, 30], [], [0.0, 2.0]):
        with pytest.raises(ValueError):
            standardize_episode(raw, isr, 0, lambda ep, ix=indices: Selection(np.array(ix)))
    assert not isr.exists()


def test_complete_pending_fills_the_copy_and_recomputes_missing_figures(raw, tmp_path):
    isr = tmp_path / "isr"
    selector = every_nth_selector(4)
    assert pending_episodes(raw, isr) == [0, 1]
    standardize_episode(raw, isr, 0, selector)
    assert pending_episodes(raw, isr) == [1]

    meta = read_isr_meta(isr)
    del meta["episodes"]["0"]
    meta["episodes"]["5"] = {"kept": 1, "total": 1}  # figures of a copy that no longer exists
    (isr / ISR_META_PATH).write_text(__import__("json").dumps(meta))

    done = complete_pending(raw, isr, selector)
    assert [d.episode_index for d in done] == [1]
    assert pending_episodes(raw, isr) == []
    meta = read_isr_meta(isr)
    assert sorted(meta["episodes"]) == ["0", "1"]
    assert meta["episodes"]["0"]["recomputed"] is True and meta["episodes"]["0"]["kept"] == 9
    assert meta["episodes"]["1"]["kept"] == 7 and "recomputed" not in meta["episodes"]["1"]
    assert complete_pending(raw, isr, selector) == []


def test_default_isr_selector_on_a_recorded_episode(raw, tmp_path):
    import isr as isr_lib

    params = isr_lib.ISRParams(d_target=0.02)
    selector = default_isr_selector(params)
    episode = read_episode(raw, 0)
    selection = selector(episode)
    indices = selection.indices
    assert indices.dtype == np.int64 and indices[0] == 0 and indices[-1] == 29
    assert np.all(np.diff(indices) > 0)
    assert selection.info["selector"] == "isr" and selection.info["keyframes"] == "constrained"
    assert selection.info["timestamps"] == "capture_time_ns[:, 0]"
    assert selection.info["params"]["d_target"] == 0.02
    # The gripper closes between frames 21 and 22: both frames are kept.
    assert {21, 22} <= set(indices.tolist())
    # Same call as the selector makes, so the figures match.
    ticks = episode.columns["capture_time_ns"][:, 0]
    expected = isr_lib.resample(
        episode.columns["observation.ee_pos"].astype(np.float64),
        (ticks - ticks[0]) / 1e9,
        params=params,
        gripper=np.clip(episode.columns["observation.state"][:, 6] / 0.07, 0, 1),
        keyframes="constrained",
    )
    np.testing.assert_array_equal(indices, expected.indices)
    assert selection.info["cost"] == pytest.approx(float(expected.cost))

    isr_dir = tmp_path / "isr"
    result = standardize_episode(raw, isr_dir, 0, selector)
    entry = read_isr_meta(isr_dir)["episodes"]["0"]
    assert entry["kept"] == result.kept == len(indices) and entry["total"] == 30
    assert entry["cost"] == pytest.approx(selection.info["cost"])
    assert entry["kept_ratio"] == pytest.approx(len(indices) / 30)


def test_default_isr_selector_falls_back_to_the_frame_grid_when_clock_steps(raw):
    episode = read_episode(raw, 1)
    episode.columns["capture_time_ns"][5, 0] = episode.columns["capture_time_ns"][4, 0]  # wall clock stepped
    selection = default_isr_selector()(episode)
    assert selection.info["timestamps"].startswith("frame_index/fps")



def test_the_copy_worker_loads_the_configured_isr_kernels_before_the_first_copy():
    # A fresh interpreter, as the worker is: no kernel is loaded before the warm-up, the DP ones after,
    # for every keyframes mode the config takes.
    import subprocess
    import sys
    from pathlib import Path

    script = """
from dataclasses import replace
import isr._kernel as kernel
from app.config import KEYFRAME_MODES, load_config
from app.standardize.worker import warm_up_isr
used = ("isr_dp", "backtrack", "path_cost")
assert all(not getattr(kernel, name).signatures for name in used)
for mode in KEYFRAME_MODES:
    warm_up_isr(replace(load_config().isr, keyframes=mode))
    assert all(getattr(kernel, name).signatures for name in used), mode
"""
    subprocess.run([sys.executable, "-c", script], cwd=Path(__file__).resolve().parents[1], check=True, timeout=120)


def test_dataset_workers_start_with_the_dataset_stack_already_imported():
    import importlib.util

    from process_probes import put_loaded_modules

    from app.startup import DATASET_WORKER_MODULES, dataset_worker_context

    # The fork server skips a preload that fails to import, silently.
    assert importlib.util.find_spec("app.fork_server_preload") is not None
    names = [*DATASET_WORKER_MODULES, "torch"]
    context = dataset_worker_context()
    loaded = context.Queue()
    child = context.Process(target=put_loaded_modules, args=(loaded, names))
    child.start()
    try:
        assert loaded.get(timeout=120) == names
    finally:
        child.join(30)
    assert child.exitcode == 0


def test_a_copy_worker_asked_to_fork_from_a_process_with_threads_comes_from_the_fork_server(tmp_path):
    import threading

    from recording_helpers import wait_until

    from app.config import load_config
    from app.standardize.worker import StandardizedCopyWorker

    release = threading.Event()
    other = threading.Thread(target=release.wait, name="another thread")
    other.start()
    try:
        worker = StandardizedCopyWorker(tmp_path / "raw", tmp_path / "isr", load_config().isr, vcodec="h264",
                                        encoder_threads=1, crf=23, gripper_max_m=0.07, fork_from_here=True)
        worker.start()
    finally:
        release.set()
        other.join()
    try:
        wait_until(lambda: worker.pid is not None, 120, what="the worker to start")
        with open(f"/proc/{worker.pid}/stat") as f:
            parent = int(f.read().rsplit(")", 1)[1].split()[1])
        assert parent != os.getpid()  # forked by the fork server, not from this multi-threaded process
    finally:
        worker.stop()
    assert not worker.alive


def test_a_copy_worker_that_cannot_start_says_so_and_stops_cleanly(tmp_path, monkeypatch):
    from app.config import load_config
    from app.standardize.worker import StandardizedCopyWorker

    worker = StandardizedCopyWorker(tmp_path / "raw", tmp_path / "isr", load_config().isr, vcodec="h264",
                                    encoder_threads=1, crf=23, gripper_max_m=0.07)

    def fork_server_gone():
        raise EOFError("unexpected EOF")

    monkeypatch.setattr(worker._process, "start", fork_server_gone)
    worker.start()
    worker._starter.join(10)
    assert not worker.alive
    assert len(worker.errors) == 1 and "the copy worker did not start (EOFError" in worker.errors[0]
    worker.request_sync()
    worker.stop()  # returns at once: there is no process to wait for
