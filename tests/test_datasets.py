"""Writing raw episodes: sessions per episode, resume checks, integrity checks, full disk."""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
import uuid

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from app.datasets.errors import DatasetIntegrityError, DatasetMismatchError, DiskFullError
from app.datasets.features import ROBOT_TYPE, build_features, isr_features  # noqa: E402
from app.datasets.layout import (
    committed_episodes,
    count_video_frames,
    episode_count,
    read_info,
    video_file_path,
    video_window,
)
from app.datasets.repair import repair_dataset
from app.datasets.writer import EpisodeDatasetWriter

pytestmark = pytest.mark.batch  # CPU-bound, no clock to keep: it yields the CPU to the real-time tests

FPS = 30
H, W = 48, 64
CAMS = ("front", "wrist")


def grey_level(i: int) -> int:
    """Per-frame image brightness, 8 levels apart so lossy video still tells frames apart."""
    return (8 * i) % 256


def make_frame(i: int, episode: int, *, task: str = "pick the cube", h: int = H, w: int = W) -> dict:
    image = np.full((h, w, 3), grey_level(i), dtype=np.uint8)
    return {
        "observation.state": np.array([episode, i, 0, 0, 0, 0, 0.001 * i], dtype=np.float32),
        "action": np.array([episode, i, 1, 1, 1, 1, 0.002 * i], dtype=np.float32),
        "observation.images.front": image,
        "observation.images.wrist": 255 - image,
        "observation.ee_pos": np.array([0.3, 0.01 * i, 0.2], dtype=np.float32),
        "capture_time_ns": np.array([1_700_000_000_000_000_000 + i * 33_333_333 + k for k in range(4)], dtype=np.int64),
        "task": task,
    }


def record(writer: EpisodeDatasetWriter, n_frames: int, *, save: bool = True, task: str = "pick the cube"):
    index = writer.open()
    for i in range(n_frames):
        writer.add_frame(make_frame(i, index, task=task))
    return writer.save() if save else writer.discard()


def new_writer(root, **kw) -> EpisodeDatasetWriter:
    kw.setdefault("fps", FPS)
    kw.setdefault("features", build_features(CAMS, H, W))
    return EpisodeDatasetWriter(root, **kw)


def load(root):
    from lerobot.datasets import LeRobotDataset

    return LeRobotDataset("local/test", root=root, video_backend="pyav")


# ── features ────────────────────────────────────────────────────────────────────────────


def test_features_schema():
    features = build_features()
    assert features["observation.state"]["names"] == [*(f"joint_{i}" for i in range(1, 7)), "gripper"]
    assert features["action"]["shape"] == (7,)
    assert features["observation.images.front"] == {
        "dtype": "video",
        "shape": (480, 640, 3),
        "names": ["height", "width", "channels"],
    }
    assert features["observation.ee_pos"]["names"] == ["x", "y", "z"]
    assert features["capture_time_ns"] == {"dtype": "int64", "shape": (4,), "names": ["tick", "follower", "front", "wrist"]}
    isr = isr_features(features)
    assert isr["source_frame_index"] == {"dtype": "int64", "shape": (1,), "names": None}
    assert "source_frame_index" not in features
    with pytest.raises(ValueError):
        build_features(("front", "front"))
    with pytest.raises(ValueError):
        build_features(("a/b",))


# ── writing, discarding, resuming ───────────────────────────────────────────────────────


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Episodes 0 (30 frames), a discarded one, 1 (30), then a fresh writer adds 2 (40)."""
    root = tmp_path_factory.mktemp("rec") / "raw"
    writer = new_writer(root)
    saved = [record(writer, 30)]
    assert record(writer, 12, save=False) is None
    saved.append(record(writer, 30, task="stack the cubes"))
    fresh = new_writer(root)
    saved.append(record(fresh, 40))
    assert repair_dataset(root).actions == []
    return root, saved


def test_saved_episodes_report_index_length_and_video_frames(recorded):
    _, saved = recorded
    assert [s.episode_index for s in saved] == [0, 1, 2]
    assert [s.length for s in saved] == [30, 30, 40]
    for s in saved:
        assert s.video_frames == {"observation.images.front": s.length, "observation.images.wrist": s.length}
    assert saved[1].tasks == ("stack the cubes",)


def test_dataset_loads_offline_with_right_lengths_and_contents(recorded):
    root, _ = recorded
    ds = load(root)
    assert ds.num_episodes == 3
    assert len(ds) == 100
    assert list(ds.meta.episodes["length"]) == [30, 30, 40]
    assert ds.meta.robot_type == ROBOT_TYPE
    for global_index, (episode, i) in {0: (0, 0), 29: (0, 29), 30: (1, 0), 75: (2, 15), 99: (2, 39)}.items():
        item = ds[global_index]
        assert int(item["episode_index"]) == episode and int(item["frame_index"]) == i
        np.testing.assert_allclose(item["observation.state"].numpy()[:2], [episode, i])
        np.testing.assert_allclose(item["timestamp"].item(), i / FPS, atol=1e-6)
        front = item["observation.images.front"].numpy() * 255
        assert abs(front.mean() - grey_level(i)) < 3
        assert int(item["capture_time_ns"][0]) == 1_700_000_000_000_000_000 + i * 33_333_333
    assert ds[30]["task"] == "stack the cubes"
    info = read_info(root)
    for row in committed_episodes(root):
        for key in ("observation.images.front", "observation.images.wrist"):
            n = count_video_frames(video_file_path(root, info, row, key), *video_window(row, key), FPS)
            assert n == row["length"]


def test_no_leftovers_after_discard(recorded):
    root, _ = recorded
    assert not (root / "images").exists()
    assert not [p for p in root.iterdir() if p.name.startswith("tmp")]
    assert repair_dataset(root).actions == []


# ── resume checks ───────────────────────────────────────────────────────────────────────


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        ({"fps": 15}, "fps: dataset has 30, writer uses 15"),
        ({"robot_type": "so100"}, "robot type: dataset has 'piper', writer uses 'so100'"),
        ({"features": build_features(("front",), H, W)}, "features the writer does not record: ['observation.images.wrist']"),
        ({"features": build_features(CAMS, 96, 128)}, "'observation.images.front' shape"),
        ({"features": isr_features(build_features(CAMS, H, W))}, "features not in the dataset: ['source_frame_index']"),
    ],
)
def test_resume_refuses_a_dataset_recorded_differently(recorded, change, expected):
    root, _ = recorded
    writer = new_writer(root, **change)
    with pytest.raises(DatasetMismatchError) as err:
        writer.open()
    assert expected in str(err.value)
    assert not writer.is_open


# ── integrity ───────────────────────────────────────────────────────────────────────────


def test_video_shorter_than_rows_is_caught_and_rolled_back(tmp_path, monkeypatch):
    from lerobot.datasets.video_utils import StreamingVideoEncoder

    root = tmp_path / "raw"
    writer = new_writer(root)
    record(writer, 20)

    original = StreamingVideoEncoder.feed_frame
    fed = {"n": 0}

    def lose_one_frame_silently(self, video_key, image):
        fed["n"] += 1
        if fed["n"] == 7:  # what a frame dropped behind lerobot's back looks like on disk
            return
        original(self, video_key, image)

    monkeypatch.setattr(StreamingVideoEncoder, "feed_frame", lose_one_frame_silently)
    with pytest.raises(DatasetIntegrityError, match=r"observation.images.front video has 19 frames .* != 20 rows"):
        record(writer, 20)
    monkeypatch.undo()

    assert episode_count(root) == 1
    assert load(root).num_episodes == 1
    assert record(writer, 20).episode_index == 1


def test_frames_dropped_by_the_encoder_are_refused(tmp_path):
    root = tmp_path / "raw"
    writer = new_writer(root)
    writer.open()
    for i in range(5):
        writer.add_frame(make_frame(i, 0))
    writer._ds.encoder._dropped_frames["observation.images.wrist"] = 2  # what lerobot counts when it drops
    with pytest.raises(DatasetIntegrityError, match="dropped"):
        writer.save()
    assert episode_count(root) == 0
    assert not writer.is_open


def test_add_frame_leaves_the_callers_frame_alone(tmp_path):
    writer = new_writer(tmp_path / "raw")
    writer.open()
    frame = make_frame(0, 0)
    writer.add_frame(frame)
    assert frame["task"] == "pick the cube"
    writer.discard()


# ── full disk ───────────────────────────────────────────────────────────────────────────


def test_disk_full_inside_save_rolls_back_the_episode(tmp_path, monkeypatch):
    from lerobot.datasets.dataset_writer import DatasetWriter

    root = tmp_path / "raw"
    writer = new_writer(root)
    record(writer, 20)
    record(writer, 20)

    original = DatasetWriter._save_episode_data

    def write_then_fill_the_disk(self, buffer):
        original(self, buffer)  # the row group reaches the file, as when the disk fills mid-save
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(DatasetWriter, "_save_episode_data", write_then_fill_the_disk)
    with pytest.raises(DiskFullError) as err:
        record(writer, 20)
    message = str(err.value)
    assert "disk full" in message and "rolled back" in message and "2 earlier episode(s) are intact" in message
    monkeypatch.undo()

    assert not writer.is_open
    assert repair_dataset(root).actions == []
    assert load(root).num_episodes == 2
    assert record(writer, 20).episode_index == 2
    assert len(load(root)) == 60


def _mount_tmpfs(path, size: str) -> bool:
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    path.mkdir(parents=True, exist_ok=True)
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True)
    return result.returncode == 0


def test_real_full_disk_on_a_small_tmpfs(tmp_path):
    mount_point = tmp_path / f"small-disk-{uuid.uuid4().hex[:6]}"
    if not _mount_tmpfs(mount_point, "2m"):
        pytest.skip("cannot mount a 2 MB tmpfs here (needs root and mount permission)")
    try:
        root = mount_point / "raw"
        writer = new_writer(root, features=build_features(CAMS, 120, 160))
        rng = np.random.default_rng(0)
        saved = 0
        with pytest.raises(DiskFullError, match="disk full"):
            for _ in range(50):
                writer.open()
                for i in range(30):
                    frame = make_frame(i, saved, h=120, w=160)
                    noise = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)  # incompressible
                    frame["observation.images.front"] = noise
                    frame["observation.images.wrist"] = noise
                    writer.add_frame(frame)
                writer.save()
                saved += 1
        writer.discard()
        assert saved >= 1, "the disk should hold at least one episode"
        repair_dataset(root)
        assert episode_count(root) == saved
        ds = load(root)
        assert ds.num_episodes == saved and len(ds) == 30 * saved
        ds[len(ds) - 1]  # the last finished episode decodes
    finally:
        subprocess.run(["umount", "-l", str(mount_point)], check=False)


# ── repair of damage a kill cannot cause but a power cut or a disk can ──────────────────


def test_repair_drops_a_finished_episode_whose_video_was_cut_short(tmp_path):
    root = tmp_path / "raw"
    writer = new_writer(root)
    for _ in range(3):
        record(writer, 20)
    info, last = read_info(root), committed_episodes(root)[-1]
    video = video_file_path(root, info, last, "observation.images.wrist")
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 3])

    report = repair_dataset(root)
    assert report.episodes == 2 and report.dropped_episodes == [2]
    assert any("dropped episode 2" in a for a in report.actions)
    assert read_info(root)["total_frames"] == 40
    assert load(root).num_episodes == 2
    assert record(writer, 20).episode_index == 2


def test_repair_recomputes_unreadable_stats(tmp_path):
    root = tmp_path / "raw"
    writer = new_writer(root)
    record(writer, 20)
    record(writer, 10)
    (root / "meta/stats.json").write_text("{")
    report = repair_dataset(root)
    assert "recomputed stats.json from the finished episodes" in report.actions
    stats = __import__("json").loads((root / "meta/stats.json").read_text())
    assert stats["observation.state"]["count"] == [30]
    assert stats["observation.state"]["max"][1] == 19


def test_rolling_back_an_episode_of_a_multi_episode_session(tmp_path):
    """Datasets written by other tools put several episodes in one file; rollback rewrites it."""
    from lerobot.configs import RGBEncoderConfig
    from lerobot.datasets import LeRobotDataset

    root = tmp_path / "other"
    ds = LeRobotDataset.create(
        "local/other", FPS, build_features(CAMS, H, W), root=root, robot_type=ROBOT_TYPE,
        streaming_encoding=True, rgb_encoder=RGBEncoderConfig(vcodec="h264"),
    )
    try:
        for episode in range(3):
            for i in range(10 + episode):
                ds.add_frame(make_frame(i, episode))
            ds.save_episode()
    finally:
        ds.finalize()
    assert len(list((root / "data").rglob("*.parquet"))) == 1
    from app.datasets.reader import read_episode

    middle = read_episode(root, 1)  # its frames sit in the middle of a shared video file
    assert [round(f.mean() / 8) for f in middle.frames("observation.images.front")] == list(range(11))
    np.testing.assert_array_equal(middle.columns["frame_index"], np.arange(11))

    report = repair_dataset(root, keep_episodes=2)
    assert report.dropped_episodes == [2]
    assert any("rewrote data/" in a for a in report.actions)
    loaded = load(root)
    assert loaded.num_episodes == 2 and len(loaded) == 21
    assert record(new_writer(root), 5).episode_index == 2
    assert len(load(root)) == 26


def test_metadata_files_are_compacted_and_a_crash_mid_compaction_is_repaired(tmp_path, monkeypatch):
    import app.datasets.repair as repair_module
    import app.datasets.writer as writer_module

    monkeypatch.setattr(writer_module, "COMPACT_AFTER_FILES", 3)
    root = tmp_path / "raw"
    writer = new_writer(root)
    for _ in range(5):
        record(writer, 6)
    episode_files = sorted((root / "meta/episodes").rglob("*.parquet"))
    assert len(episode_files) <= 4, "open() merges the files once there are more than 3"
    assert load(root).num_episodes == 5

    # A crash between replacing the first file and deleting the others leaves duplicates.
    before = {p: p.read_bytes() for p in sorted((root / "meta/episodes").rglob("*.parquet"))}
    assert repair_module.compact_episode_metadata(root) == len(before)
    for path, content in before.items():
        if not path.exists():
            path.write_bytes(content)
    assert len(committed_episodes(root)) == 5
    report = repair_dataset(root)
    assert any("merged into a compacted" in a for a in report.actions)
    assert len(list((root / "meta/episodes").rglob("*.parquet"))) == 1
    assert load(root).num_episodes == 5
    assert record(writer, 6).episode_index == 5
    assert list(load(root).meta.episodes["length"]) == [6] * 6


def test_video_frames_are_counted_in_a_window_of_a_file_and_in_a_whole_file(tmp_path):
    """A whole-file window is counted from the file's index, part of a file packet by packet: the same
    frames either way."""
    import av

    path = tmp_path / "v.mp4"
    with av.open(str(path), "w") as out:
        stream = out.add_stream("h264", FPS, options={"g": "1"})
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        for i in range(30):
            frame = av.VideoFrame.from_ndarray(np.full((H, W, 3), 8 * i, np.uint8), format="rgb24")
            frame.pts = i
            out.mux(stream.encode(frame))
        out.mux(stream.encode())
    assert count_video_frames(path, 0.0, 1.0, FPS) == 30
    assert count_video_frames(path, 0.0, 0.5, FPS) == 15
    assert count_video_frames(path, 0.5, 1.0, FPS) == 15
    assert count_video_frames(path, 0.2, 0.9, FPS) == 21
    assert count_video_frames(path, 0.0, 1.2, FPS) == 30  # a window longer than the file: its frames


def _episodes_file(root, file_index: int, episodes: list[int], length: int):
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = root / "meta" / "episodes" / "chunk-000" / f"file-{file_index:03d}.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    table = pa.table({"episode_index": episodes, "length": [length] * len(episodes),
                      "tasks": [["t"]] * len(episodes), "stats/x/mean": [[0.0]] * len(episodes)})
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)  # as the writer and the merge put them: a new file, never rewritten
    return path


def test_episode_rows_read_again_come_from_the_files_as_they_are_now(tmp_path):
    from app.datasets.layout import committed_episodes

    root = tmp_path / "ds"
    _episodes_file(root, 0, [0], 10)
    second = _episodes_file(root, 1, [1], 11)
    rows = committed_episodes(root)
    assert [(r["episode_index"], r["length"], r["tasks"]) for r in rows] == [(0, 10, ["t"]), (1, 11, ["t"])]
    assert "stats/x/mean" not in rows[0]
    rows[0]["tasks"].append("changed by a caller")
    rows[0]["length"] = -1
    assert [(r["length"], r["tasks"]) for r in committed_episodes(root)] == [(10, ["t"]), (11, ["t"])]

    # A merge replaces the first file and deletes the second: the rows are the merged file's.
    _episodes_file(root, 0, [0, 1], 12)
    second.unlink()
    rows = committed_episodes(root)
    assert [(r["episode_index"], r["length"], r["_meta_file"].name) for r in rows] == [
        (0, 12, "file-000.parquet"), (1, 12, "file-000.parquet")]

    # A file without its footer yet (a session still writing) is not taken, and is once it is finished.
    unfinished = root / "meta" / "episodes" / "chunk-000" / "file-001.parquet"
    unfinished.write_bytes(b"PAR1" + b"\0" * 64)
    assert [r["episode_index"] for r in committed_episodes(root)] == [0, 1]
    _episodes_file(root, 1, [2], 13)
    assert [(r["episode_index"], r["length"]) for r in committed_episodes(root)] == [(0, 12), (1, 12), (2, 13)]
