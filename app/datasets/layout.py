"""The on-disk layout of a LeRobot v3.0 dataset, read with pyarrow and PyAV only (no lerobot, no torch).

Only this package knows where lerobot puts its files; everything else asks it for episode rows,
data files, video windows and frames.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from app.datasets.errors import DatasetIntegrityError
from app.datasets.features import user_features
from app.datasets.video import whole_file_frames

INFO_PATH = "meta/info.json"
# Last info.json known to match a verified episode; lerobot rewrites info.json in place
# (truncate + write), so a kill at the wrong instant leaves it empty.
INFO_BACKUP_PATH = "meta/info.json.bak"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
DATA_DIR = "data"
VIDEOS_DIR = "videos"
IMAGES_DIR = "images"
SKELETON_ENTRIES = {"meta", "data", "videos", "images"}


# ── reading the layout (pyarrow + PyAV only) ────────────────────────────────────────────


def read_info(root: Path) -> dict:
    return json.loads((Path(root) / INFO_PATH).read_text(encoding="utf-8"))


class _EpisodeFileCache:
    """The rows (without stats columns) of meta/episodes files read before, by file identity.

    Every reader of the metadata (the copy worker before each copy, the recorder at each open) reads
    all of a dataset's episodes files, and each costs a few ms for its wide footer; a session's
    files only accumulate until the writer merges them. A finished file is never written again: it
    is replaced (a new inode) or deleted, so inode, size and mtime identify its content. Unreadable
    files are not cached: an unfinished session's file may be finished later.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._tables: dict[Path, tuple[tuple[int, int, int], pa.Table]] = {}

    def table(self, path: Path) -> pa.Table:
        """The file's table (pyarrow tables are immutable: callers share it)."""
        st = path.stat()
        identity = (st.st_ino, st.st_size, st.st_mtime_ns)
        with self._lock:
            cached = self._tables.get(path)
        if cached is not None and cached[0] == identity:
            return cached[1]
        table = _read_episode_file(path, with_stats=False)
        with self._lock:
            self._tables[path] = (identity, table)
        return table

    def keep_only(self, episodes_dir: Path, present: list[Path]) -> None:
        """Forget the files of `episodes_dir` that are gone (merged, rolled back)."""
        keep = set(present)
        with self._lock:
            for path in [p for p in self._tables if p.parent.parent == episodes_dir and p not in keep]:
                del self._tables[path]


_EPISODE_FILES = _EpisodeFileCache()


def episode_file_table(path: Path) -> pa.Table:
    """One meta/episodes file's table without its stats columns (cached; raises if unreadable)."""
    return _EPISODE_FILES.table(path)


def _read_episode_file(path: Path, with_stats: bool) -> pa.Table:
    parquet = pq.ParquetFile(path)
    names = parquet.schema_arrow.names
    return parquet.read(columns=names if with_stats else [c for c in names if not c.startswith("stats/")])


def read_episode_rows(root: Path, with_stats: bool) -> tuple[list[dict], list[Path], list[Path], list[Path]]:
    """Rows of the live meta/episodes files, by episode index.

    Returns (rows, live files, unreadable files, superseded files). Unreadable: no footer, the
    commit record of a session that did not finish. Superseded: every row is also in a
    bigger file, which is what a crash in the middle of compaction leaves. Without stats, the rows
    of files read before come from a cache (see :class:`_EpisodeFileCache`).
    """
    file_rows: dict[Path, list[dict]] = {}
    unreadable: list[Path] = []
    files = episode_files_in_order(root)
    _EPISODE_FILES.keep_only(Path(root) / EPISODES_DIR, files)
    for path in files:
        try:
            if with_stats:
                file_rows[path] = _read_episode_file(path, with_stats=True).to_pylist()
            else:
                file_rows[path] = episode_file_table(path).to_pylist()
        except Exception:
            unreadable.append(path)
    indices = {p: {row["episode_index"] for row in rows} for p, rows in file_rows.items()}
    superseded = []
    if sum(map(len, indices.values())) != len(set().union(*indices.values())):
        superseded = [p for p in file_rows if any(indices[p] < indices[q] for q in file_rows)]
    rows: list[dict] = []
    live = [p for p in file_rows if p not in superseded]
    for path in live:
        for row in file_rows[path]:
            row["_meta_file"] = path
            rows.append(row)
    rows.sort(key=lambda r: r["episode_index"])
    return rows, live, unreadable, superseded


def committed_episodes(root: Path) -> list[dict]:
    """Metadata rows of the episodes whose writer session finished, by episode index.

    Files without a footer belong to a session that did not finish and are ignored, so this
    is correct even before :func:`repair_dataset` has run.
    """
    rows, _, _, _ = read_episode_rows(Path(root), with_stats=False)
    out = []
    for expected, row in enumerate(rows):
        if row["episode_index"] != expected:
            break
        out.append(row)
    return out


def episode_row(root: Path, episode_index: int) -> dict:
    for row in committed_episodes(root):
        if row["episode_index"] == episode_index:
            return row
    raise IndexError(f"episode {episode_index} is not a finished episode of {root}")


def data_file_path(root: Path, info: dict, row: dict) -> Path:
    return Path(root) / info["data_path"].format(
        chunk_index=row["data/chunk_index"], file_index=row["data/file_index"]
    )


def video_file_path(root: Path, info: dict, row: dict, key: str) -> Path:
    return Path(root) / info["video_path"].format(
        video_key=key,
        chunk_index=row[f"videos/{key}/chunk_index"],
        file_index=row[f"videos/{key}/file_index"],
    )


def video_window(row: dict, key: str) -> tuple[float, float]:
    return float(row[f"videos/{key}/from_timestamp"]), float(row[f"videos/{key}/to_timestamp"])


def count_video_frames(path: Path, from_s: float, to_s: float, fps: float) -> int:
    """Frames of `path` whose presentation time lies in [from_s, to_s).

    When the window is the whole file (each episode's own file, as this product's writer sessions
    leave them), the count is read from the file's index; otherwise demuxed packets (one per frame
    for these codecs) are counted. Nothing is decoded either way. Half a frame of slack absorbs
    rounding of the window ends.
    """
    half = 0.5 / fps
    count = 0
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        whole_file = whole_file_frames(stream, from_s, to_s, fps)
        if whole_file is not None:
            return whole_file
        seconds_per_tick = float(stream.time_base)  # Fraction arithmetic per packet would dominate
        for packet in container.demux(stream):
            if packet.pts is None or packet.size == 0:
                continue
            t = packet.pts * seconds_per_tick
            if from_s - half <= t < to_s - half:
                count += 1
    return count


def iter_video_frames(path: Path, from_s: float, to_s: float, fps: float) -> Iterator[np.ndarray]:
    """Decoded frames (RGB uint8, HxWx3) of the window [from_s, to_s) of `path`, in order."""
    half = 0.5 / fps
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        if from_s > half:
            # Lands on the keyframe at or before the window; earlier frames are skipped below.
            container.seek(max(0, round(from_s / stream.time_base) - 1), stream=stream, backward=True)
        for frame in container.decode(stream):
            if frame.pts is None:
                continue
            t = float(frame.pts * stream.time_base)
            if t < from_s - half:
                continue
            if t >= to_s - half:
                break
            yield frame.to_ndarray(format="rgb24")


def episode_rows_in_data_file(path: Path, episode_index: int) -> int:
    column = pq.read_table(path, columns=["episode_index"]).column("episode_index").to_numpy()
    return int(np.count_nonzero(column == episode_index))


def episode_files_in_order(root: Path) -> list[Path]:
    return sorted((Path(root) / EPISODES_DIR).glob("chunk-*/file-*.parquet"), key=chunk_file_key)


def chunk_file_key(path: Path) -> tuple[int, int]:
    return int(path.parent.name.split("-")[1]), int(path.stem.split("-")[1])


def newest_episode_rows(root: Path) -> pa.Table:
    for path in reversed(episode_files_in_order(root)):
        try:
            return episode_file_table(path).sort_by("episode_index")
        except Exception:
            continue  # an unfinished session's file; repair removes it
    raise DatasetIntegrityError(f"{root}: no readable meta/episodes file")


def describe_mismatch(info: dict, *, fps: int, features: dict, robot_type: str | None) -> list[str]:
    """Human-readable differences between a dataset's info.json and a writer's settings."""
    problems = []
    if info.get("fps") != fps:
        problems.append(f"fps: dataset has {info.get('fps')}, writer uses {fps}")
    if info.get("robot_type") != robot_type:
        problems.append(f"robot type: dataset has {info.get('robot_type')!r}, writer uses {robot_type!r}")
    have, want = user_features(info.get("features", {})), user_features(features)
    missing = sorted(set(want) - set(have))
    extra = sorted(set(have) - set(want))
    if missing:
        problems.append(f"features not in the dataset: {missing}")
    if extra:
        problems.append(f"features the writer does not record: {extra}")
    for key in sorted(set(have) & set(want)):
        for attr in ("dtype", "shape", "names"):
            if have[key][attr] != want[key][attr]:
                problems.append(
                    f"feature {key!r} {attr}: dataset has {have[key][attr]!r}, writer uses {want[key][attr]!r}"
                )
    return problems


def episode_count(root: str | Path) -> int:
    """Finished episodes of the dataset at `root` (0 if it does not exist)."""
    return len(committed_episodes(Path(root))) if Path(root).exists() else 0


