"""SIGKILL at every stage of writing an episode (raw and standardized), then start-up repair.

Each child process records into a copy of a dataset and kills itself with SIGKILL at a
precise point (hooks patched into lerobot or into our code, in the child only). The parent
then runs repair and checks: every finished episode loads offline, info/stats/tasks agree
with meta/episodes, no file is left that no episode references, and the next session
resumes and saves.

Children are forked from the dataset workers' fork server (lerobot preloaded), as the copy
worker is, so each one costs milliseconds instead of a fresh torch import.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from recording_helpers import wait_until

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from app.datasets.features import build_features, video_keys  # noqa: E402
from app.datasets.layout import committed_episodes, data_file_path, read_info, video_file_path
from app.datasets.reader import read_episode
from app.datasets.repair import repair_dataset
from app.datasets.writer import EpisodeDatasetWriter
from app.standardize.copy import (
    ISR_META_PATH,
    complete_pending,
    pending_episodes,
    read_isr_meta,
    standardize_episode,
)
from app.standardize.selectors import every_nth_selector
from app.startup import dataset_worker_context

pytestmark = pytest.mark.batch  # CPU-bound, no clock to keep: it yields the CPU to the real-time tests

FPS = 30
H, W = 48, 64
FRAMES = 20
OLD_TASK = "pick the cube"
NEW_TASK = "task of the killed episode"


def make_frame(i: int, episode: int, task: str) -> dict:
    image = np.full((H, W, 3), (8 * i) % 256, dtype=np.uint8)
    return {
        "observation.state": np.array([episode, i, 0, 0, 0, 0, 0.001 * i], dtype=np.float32),
        "action": np.zeros(7, dtype=np.float32),
        "observation.images.front": image,
        "observation.images.wrist": image,
        "observation.ee_pos": np.array([0.3, 0.01 * i, 0.2], dtype=np.float32),
        "capture_time_ns": np.full(4, 1_700_000_000_000_000_000 + i * 33_333_333, dtype=np.int64),
        "task": task,
    }


def new_writer(root, gop: int = 2) -> EpisodeDatasetWriter:
    return EpisodeDatasetWriter(root, fps=FPS, features=build_features(("front", "wrist"), H, W), gop=gop)


def record(writer: EpisodeDatasetWriter, task: str = OLD_TASK, frames: int = FRAMES):
    index = writer.open()
    for i in range(frames):
        writer.add_frame(make_frame(i, index, task))
    return writer.save()


# ── the child side: hooks that SIGKILL the process at one precise point ─────────────────


def _die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def _after(owner, name: str, *, nth: int = 1) -> None:
    """Let `owner.name` run, then die after its nth call."""
    original = getattr(owner, name)
    calls = {"n": 0}

    def hooked(*args, **kwargs):
        result = original(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] >= nth:
            _die()
        return result

    setattr(owner, name, hooked)


def _instead(owner, name: str, action) -> None:
    def hooked(*args, **kwargs):
        action(*args, **kwargs)
        _die()

    setattr(owner, name, hooked)


def _install_hook(stage: str) -> None:
    import lerobot.datasets.dataset_metadata as dataset_metadata
    import lerobot.datasets.dataset_writer as dataset_writer

    import app.datasets.writer
    import app.standardize.copy

    Writer, Meta = dataset_writer.DatasetWriter, dataset_metadata.LeRobotDatasetMetadata
    if stage in ("mid_add_frame", "first_episode_mid_add_frame"):
        _after(app.datasets.writer.EpisodeDatasetWriter, "add_frame", nth=FRAMES // 2)
    elif stage == "save_after_data_row_group":
        _after(Writer, "_save_episode_data")
    elif stage == "save_after_first_camera_video_moved":
        _after(Writer, "_save_episode_video")
    elif stage in ("save_after_info_bumped", "first_episode_after_info_bumped"):
        _after(dataset_metadata, "write_info")
    elif stage == "save_info_half_written":
        _instead(dataset_metadata, "write_info", lambda info, root: (root / "meta/info.json").write_text('{"codebase_ver'))
    elif stage == "save_after_stats_written":
        _after(dataset_metadata, "write_stats")
    elif stage == "save_tasks_half_written":
        _instead(dataset_metadata, "write_tasks", lambda tasks, root: (root / "meta/tasks.parquet").write_bytes(b"PAR1\x15"))
    elif stage == "finalize_after_data_footer":
        _instead(Meta, "_close_writer", lambda self: None)
    elif stage == "finalize_episode_metadata_without_footer":
        _after(Meta, "_flush_metadata_buffer")
    elif stage == "standardize_mid_copy":
        _after(app.datasets.writer.EpisodeDatasetWriter, "add_frame", nth=4)
    elif stage == "standardize_inside_isr_save":
        _after(dataset_metadata, "write_info")
    elif stage == "standardize_before_isr_json":
        _instead(app.standardize.copy, "_record_isr_meta", lambda *a, **k: None)
    elif stage == "remux_after_first_camera_copied":
        _after(app.standardize.copy, "copy_frame_packets")
    elif stage == "remux_after_first_video_moved":
        _after(Writer, "_save_episode_video")
    elif stage == "remux_before_isr_json":
        _instead(app.standardize.copy, "_record_isr_meta", lambda *a, **k: None)
    else:
        raise ValueError(stage)


def child_record_one_episode(root: str, stage: str) -> None:
    _install_hook(stage)
    record(new_writer(Path(root)), NEW_TASK)


def child_standardize(raw: str, isr: str, episode_index: int, stage: str) -> None:
    _install_hook(stage)
    standardize_episode(raw, isr, episode_index, every_nth_selector(3))


def child_record_forever(root: str) -> None:
    writer = new_writer(Path(root))
    while True:
        record(writer, frames=15)


# ── the parent side ─────────────────────────────────────────────────────────────────────


@pytest.fixture(scope="module")
def forkserver():
    return dataset_worker_context()


def run_child(ctx, target, *args, timeout_s: float = 60.0, kill_when=None, then_s: float = 0.0) -> int:
    """Runs ``target`` in a child; with ``kill_when``, SIGKILLs it ``then_s`` after that predicate holds."""
    process = ctx.Process(target=target, args=args)
    process.start()
    if kill_when is not None:
        wait_until(lambda: kill_when() or not process.is_alive(), timeout_s, what=f"{target.__name__} to get going")
        time.sleep(then_s)  # the arbitrary moment, after the condition
        os.kill(process.pid, signal.SIGKILL)
    process.join(timeout_s)
    if process.is_alive():
        process.kill()
        process.join()
        pytest.fail(f"child {target.__name__}{args} hung")
    return process.exitcode


@pytest.fixture(scope="module")
def two_episodes(tmp_path_factory):
    root = tmp_path_factory.mktemp("template") / "raw"
    writer = new_writer(root)
    record(writer)
    record(writer)
    return root


def assert_consistent(root: Path, episodes: int, frames_per_episode: int = FRAMES) -> None:
    """What start-up must guarantee after repair."""
    info = read_info(root)
    rows = committed_episodes(root)
    assert len(rows) == episodes == info["total_episodes"]
    total = sum(r["length"] for r in rows)
    assert info["total_frames"] == total
    leftovers = [p.name for p in root.iterdir() if p.name.startswith("tmp") or p.name == "images"]
    assert leftovers == []
    referenced = {r["_meta_file"] for r in rows}
    for r in rows:
        referenced.add(data_file_path(root, info, r))
        referenced |= {video_file_path(root, info, r, k) for k in video_keys(info["features"])}
    on_disk = {p for top in ("data", "meta/episodes", "videos") for p in (root / top).rglob("*") if p.is_file()}
    assert on_disk == referenced
    if episodes == 0:
        return
    stats = json.loads((root / "meta/stats.json").read_text())
    assert stats["observation.state"]["count"] == [total]
    import pandas as pd

    tasks = pd.read_parquet(root / "meta/tasks.parquet")
    assert len(tasks) == info["total_tasks"]
    assert set(tasks.index) == {t for r in rows for t in r["tasks"]}

    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset("local/crash", root=root, video_backend="pyav")
    assert ds.num_episodes == episodes and len(ds) == total
    last = ds[len(ds) - 1]
    assert int(last["episode_index"]) == episodes - 1
    assert abs(last["observation.images.front"].mean().item() * 255 - (8 * (frames_per_episode - 1)) % 256) < 3


RAW_STAGES = [
    "mid_add_frame",
    "save_after_data_row_group",
    "save_after_first_camera_video_moved",
    "save_after_info_bumped",
    "save_info_half_written",
    "save_after_stats_written",
    "save_tasks_half_written",
    "finalize_after_data_footer",
    "finalize_episode_metadata_without_footer",
]


@pytest.mark.parametrize("stage", RAW_STAGES)
def test_sigkill_while_writing_an_episode_costs_only_that_episode(stage, two_episodes, tmp_path, forkserver):
    root = tmp_path / "raw"
    shutil.copytree(two_episodes, root)
    assert run_child(forkserver, child_record_one_episode, str(root), stage) == -signal.SIGKILL

    report = repair_dataset(root)
    assert report.episodes == 2 and report.frames == 2 * FRAMES
    assert_consistent(root, 2)
    assert repair_dataset(root).actions == []  # repair is idempotent

    saved = record(new_writer(root), NEW_TASK)
    assert saved.episode_index == 2
    assert_consistent(root, 3)


@pytest.mark.parametrize("stage", ["first_episode_mid_add_frame", "first_episode_after_info_bumped"])
def test_sigkill_in_the_very_first_episode(stage, tmp_path, forkserver):
    root = tmp_path / "raw"
    assert run_child(forkserver, child_record_one_episode, str(root), stage) == -signal.SIGKILL
    report = repair_dataset(root)
    assert report.episodes == 0
    if root.exists():
        assert_consistent(root, 0)
    assert record(new_writer(root)).episode_index == 0
    assert_consistent(root, 1)


def test_sigkill_from_outside_at_an_arbitrary_moment(tmp_path, forkserver):
    root = tmp_path / "raw"
    def episode_saved() -> bool:
        try:
            return json.loads((root / "meta" / "info.json").read_text())["total_episodes"] >= 1
        except (OSError, ValueError, KeyError):
            return False  # not written yet, or being written

    # Killed at a moment after its first saved episode, somewhere in the next ones.
    then_s = random.Random(3).uniform(0.05, 0.6)
    assert run_child(forkserver, child_record_forever, str(root), kill_when=episode_saved, then_s=then_s) == -signal.SIGKILL
    report = repair_dataset(root)
    assert report.episodes >= 1, "an episode the child saved was lost"
    assert_consistent(root, report.episodes, frames_per_episode=15)
    for row in committed_episodes(root):
        assert row["length"] == 15


# ── the standardized copy ───────────────────────────────────────────────────────────────


@pytest.fixture(scope="module")
def raw_and_isr(tmp_path_factory, two_episodes):
    """Raw dataset with 3 episodes; ISR copy with episode 0 only."""
    base = tmp_path_factory.mktemp("pair")
    raw, isr = base / "raw", base / "isr"
    shutil.copytree(two_episodes, raw)
    record(new_writer(raw))
    standardize_episode(raw, isr, 0, every_nth_selector(3))
    return base


@pytest.mark.parametrize(
    ("stage", "pending_after_kill"),
    [
        ("standardize_mid_copy", [1, 2]),
        ("standardize_inside_isr_save", [1, 2]),
        ("standardize_before_isr_json", [2]),
    ],
)
def test_sigkill_while_standardizing(stage, pending_after_kill, raw_and_isr, tmp_path, forkserver):
    shutil.copytree(raw_and_isr, tmp_path / "pair")
    raw, isr = tmp_path / "pair" / "raw", tmp_path / "pair" / "isr"
    assert run_child(forkserver, child_standardize, str(raw), str(isr), 1, stage) == -signal.SIGKILL

    assert pending_episodes(raw, isr) == pending_after_kill
    done = complete_pending(raw, isr, every_nth_selector(3))
    assert [d.episode_index for d in done] == pending_after_kill
    assert pending_episodes(raw, isr) == []

    meta = read_isr_meta(isr)
    assert sorted(meta["episodes"]) == ["0", "1", "2"]
    assert meta["episodes"]["1"]["kept"] == 8 and meta["episodes"]["1"]["total"] == FRAMES
    assert meta["episodes"]["1"].get("recomputed", False) == (stage == "standardize_before_isr_json")
    assert (isr / ISR_META_PATH).exists()

    copy = read_episode(isr, 1)
    np.testing.assert_array_equal(copy.columns["source_frame_index"], [0, 3, 6, 9, 12, 15, 18, 19])
    np.testing.assert_array_equal(copy.columns["observation.state"][:, 0], 1)

    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset("local/isr", root=isr, video_backend="pyav")
    assert ds.num_episodes == 3 and len(ds) == 3 * 8
    assert repair_dataset(isr).actions == []


# ── the standardized copy made by copying packets (all-intra raw videos) ────────────────


@pytest.fixture(scope="module")
def all_intra_pair(tmp_path_factory):
    """All-intra raw dataset with 3 episodes; its copy (by remux) with episode 0 only."""
    base = tmp_path_factory.mktemp("intra_pair")
    raw, isr = base / "raw", base / "isr"
    writer = new_writer(raw, gop=1)
    for _ in range(3):
        record(writer)
    assert standardize_episode(raw, isr, 0, every_nth_selector(3)).info["video"] == "remux"
    return base


def _window_packets(root: Path, episode_index: int, key: str) -> list[bytes]:
    import av

    from app.datasets.layout import episode_row, video_window

    info, row = read_info(root), episode_row(root, episode_index)
    from_s, to_s = video_window(row, key)
    with av.open(str(video_file_path(root, info, row, key))) as container:
        stream = container.streams.video[0]
        return [bytes(p) for p in container.demux(stream) if p.size and p.pts is not None
                and from_s - 0.5 / FPS <= float(p.pts * stream.time_base) < to_s - 0.5 / FPS]


@pytest.mark.parametrize(
    ("stage", "pending_after_kill"),
    [
        ("remux_after_first_camera_copied", [1, 2]),
        ("remux_after_first_video_moved", [1, 2]),
        ("remux_before_isr_json", [2]),
    ],
)
def test_sigkill_while_remuxing_leaves_nothing_half_done(stage, pending_after_kill, all_intra_pair, tmp_path,
                                                        forkserver):
    shutil.copytree(all_intra_pair, tmp_path / "pair")
    raw, isr = tmp_path / "pair" / "raw", tmp_path / "pair" / "isr"
    assert run_child(forkserver, child_standardize, str(raw), str(isr), 1, stage) == -signal.SIGKILL

    assert pending_episodes(raw, isr) == pending_after_kill
    done = complete_pending(raw, isr, every_nth_selector(3))
    assert [d.episode_index for d in done] == pending_after_kill
    assert_consistent(isr, 3)  # no temp dir, no unreferenced file, loads in LeRobot
    assert repair_dataset(isr).actions == []

    meta = read_isr_meta(isr)
    assert [meta["episodes"][k]["video"] for k in ("0", "1", "2")] == ["remux"] * 3
    assert meta["episodes"]["1"].get("recomputed", False) == (stage == "remux_before_isr_json")
    source = read_episode(isr, 1).columns["source_frame_index"].astype(int).tolist()
    assert source == [0, 3, 6, 9, 12, 15, 18, 19]
    for key in ("observation.images.front", "observation.images.wrist"):
        raw_packets = _window_packets(raw, 1, key)
        assert _window_packets(isr, 1, key) == [raw_packets[i] for i in source]
