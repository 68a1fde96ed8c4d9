"""Crash-proof writing of LeRobot v3.0 datasets (lerobot 0.6.x), and start-up repair.

Durability model
----------------
lerobot keeps the per-episode metadata row (``meta/episodes/...parquet``) in RAM and writes
the data-parquet footer only in ``finalize()``; a process that dies before that loses every
episode of the writer session. So :class:`EpisodeDatasetWriter` runs ONE LeRobot writer
session per episode (``create()``/``resume()`` -> frames -> ``save_episode()`` ->
``finalize()``). Each session writes its own new files (``data/.../file-N.parquet``,
``videos/<key>/.../file-N.mp4``, ``meta/episodes/.../file-N.parquet``), so a half-written
session never touches a finished episode's files.

The commit point of an episode is its ``meta/episodes`` parquet file being complete (it is
written last, inside ``finalize()``). :func:`repair_dataset` treats everything else as
derived: it drops files no committed episode references, trims ``info.json`` totals, trims
tasks and recomputes ``stats.json`` from the per-episode stats.

Only this module and :mod:`app.standardize` know lerobot's on-disk layout. lerobot (and so
torch) is imported lazily: reading and repairing need only pyarrow and PyAV.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import re
import shutil
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from app.features import ROBOT_TYPE, user_features, video_keys

logger = logging.getLogger(__name__)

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
# tempfile.mkdtemp(dir=root) names used by lerobot's streaming encoder.
_LEROBOT_TMP_DIR = re.compile(r"^tmp[a-z0-9_]{8}$")
_SKELETON_ENTRIES = {"meta", "data", "videos", "images"}


# ── errors ──────────────────────────────────────────────────────────────────────────────


class DatasetError(Exception):
    """Base class of the dataset layer's errors."""


class DatasetMismatchError(DatasetError):
    """An existing dataset was recorded with a different fps, feature set or robot type."""


class DatasetIntegrityError(DatasetError):
    """What was written does not match what was recorded (e.g. a video shorter than its rows)."""


class DiskFullError(DatasetError):
    """The disk filled up while writing; the partial episode has been rolled back."""


class DatasetRepairError(DatasetError):
    """A dataset is damaged in a way repair cannot undo without losing finished episodes."""


def is_disk_full(exc: BaseException) -> bool:
    """True if `exc` (or anything in its cause chain) reports ENOSPC.

    lerobot's encoder threads turn the OSError into a RuntimeError carrying only the
    message, so the message is checked as well as errno.
    """
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, OSError) and exc.errno == errno.ENOSPC:
            return True
        if "No space left on device" in str(exc):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


# ── small durable-file helpers ──────────────────────────────────────────────────────────


def fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def fsync_file(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` so that `path` holds either the old or the new content, never a mix."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        with _suppress_oserror():
            os.unlink(tmp_name)
        raise
    fsync_dir(path.parent)


def atomic_write_json(path: Path, data) -> None:
    atomic_write_bytes(path, (json.dumps(data, indent=4, ensure_ascii=False) + "\n").encode("utf-8"))


class _suppress_oserror:
    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        return exc_type is not None and issubclass(exc_type, OSError)


# ── reading the layout (pyarrow + PyAV only) ────────────────────────────────────────────


def read_info(root: Path) -> dict:
    return json.loads((Path(root) / INFO_PATH).read_text(encoding="utf-8"))


def _read_episode_rows(root: Path, with_stats: bool) -> tuple[list[dict], list[Path], list[Path], list[Path]]:
    """Rows of the live meta/episodes files, by episode index.

    Returns (rows, live files, unreadable files, superseded files). Unreadable: no footer, the
    commit record of a session that did not finish. Superseded: every row is also in a
    bigger file, which is what a crash in the middle of compaction leaves.
    """
    tables: dict[Path, pa.Table] = {}
    unreadable: list[Path] = []
    for path in _episode_files_in_order(root):
        try:
            names = pq.read_schema(path).names
            columns = names if with_stats else [c for c in names if not c.startswith("stats/")]
            tables[path] = pq.read_table(path, columns=columns)
        except Exception:
            unreadable.append(path)
    indices = {p: set(t.column("episode_index").to_pylist()) for p, t in tables.items()}
    superseded = []
    if sum(map(len, indices.values())) != len(set().union(*indices.values())):
        superseded = [p for p in tables if any(indices[p] < indices[q] for q in tables)]
    rows: list[dict] = []
    live = [p for p in tables if p not in superseded]
    for path in live:
        for row in tables[path].to_pylist():
            row["_meta_file"] = path
            rows.append(row)
    rows.sort(key=lambda r: r["episode_index"])
    return rows, live, unreadable, superseded


def committed_episodes(root: Path) -> list[dict]:
    """Metadata rows of the episodes whose writer session finished, by episode index.

    Files without a footer belong to a session that did not finish and are ignored, so this
    is correct even before :func:`repair_dataset` has run.
    """
    rows, _, _, _ = _read_episode_rows(Path(root), with_stats=False)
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

    Counts demuxed packets (one per frame for these codecs), so nothing is decoded.
    Half a frame of slack absorbs rounding of the window ends.
    """
    half = 0.5 / fps
    count = 0
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        for packet in container.demux(stream):
            if packet.pts is None or packet.size == 0:
                continue
            t = float(packet.pts * stream.time_base)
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


def _episode_rows_in_data_file(path: Path, episode_index: int) -> int:
    column = pq.read_table(path, columns=["episode_index"]).column("episode_index").to_numpy()
    return int(np.count_nonzero(column == episode_index))


# ── repair ──────────────────────────────────────────────────────────────────────────────


@dataclass
class RepairReport:
    """What :func:`repair_dataset` found and did. `actions` is empty when nothing was wrong."""

    root: Path
    episodes: int = 0
    frames: int = 0
    actions: list[str] = field(default_factory=list)
    removed: list[str] = field(default_factory=list)
    dropped_episodes: list[int] = field(default_factory=list)

    @property
    def changed(self) -> bool:
        return bool(self.actions)

    def __str__(self) -> str:
        head = f"{self.root}: {self.episodes} episode(s), {self.frames} frame(s)"
        return head if not self.actions else head + "; repaired: " + "; ".join(self.actions)


def _remove(path: Path, root: Path, report: RepairReport, why: str) -> None:
    rel = str(path.relative_to(root))
    if path.is_dir():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with _suppress_oserror():
            path.unlink()
    report.removed.append(rel)
    report.actions.append(f"removed {rel} ({why})")


def _remove_empty_dirs(top: Path) -> None:
    if not top.is_dir():
        return
    for dirpath, _, _ in sorted(os.walk(top), key=lambda w: -len(w[0])):
        p = Path(dirpath)
        if p != top and not any(p.iterdir()):
            p.rmdir()


def _load_info_or_backup(root: Path, report: RepairReport) -> dict | None:
    info_path, backup_path = root / INFO_PATH, root / INFO_BACKUP_PATH
    try:
        return read_info(root)
    except FileNotFoundError:
        pass
    except (OSError, ValueError):
        report.actions.append(f"{INFO_PATH} was unreadable")
    try:
        info = json.loads(backup_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    report.actions.append(f"restored {INFO_PATH} from {INFO_BACKUP_PATH}")
    atomic_write_json(info_path, info)
    return info


def _validate_episode(root: Path, info: dict, row: dict, data_cache: dict, video_cache: dict) -> str | None:
    """Why episode `row` cannot be loaded, or None when its files are there and long enough."""
    data_path = data_file_path(root, info, row)
    if data_path not in data_cache:
        try:
            column = pq.read_table(data_path, columns=["episode_index"]).column("episode_index")
            data_cache[data_path] = column.to_numpy()
        except Exception as exc:
            data_cache[data_path] = exc
    column = data_cache[data_path]
    if isinstance(column, Exception):
        return f"data file {data_path.relative_to(root)} unreadable ({type(column).__name__})"
    rows = int(np.count_nonzero(column == row["episode_index"]))
    if rows != row["length"]:
        return f"data file has {rows} rows for it, metadata says {row['length']}"
    fps = info["fps"]
    for key in video_keys(info["features"]):
        path = video_file_path(root, info, row, key)
        if path not in video_cache:
            try:
                with av.open(str(path)) as container:
                    stream = container.streams.video[0]
                    if stream.duration is not None:
                        video_cache[path] = float(stream.duration * stream.time_base)
                    else:
                        video_cache[path] = float(container.duration / av.time_base)
            except Exception as exc:
                video_cache[path] = exc
        duration = video_cache[path]
        if isinstance(duration, Exception):
            return f"video {path.relative_to(root)} unreadable ({type(duration).__name__})"
        _, to_s = video_window(row, key)
        if duration < to_s - 0.5 / fps:
            return f"video {path.relative_to(root)} lasts {duration:.3f} s, episode ends at {to_s:.3f} s"
    return None


def _missing_files(root: Path, info: dict, row: dict) -> str | None:
    paths = [data_file_path(root, info, row)]
    paths += [video_file_path(root, info, row, k) for k in video_keys(info["features"])]
    for path in paths:
        if not path.is_file():
            return f"{path.relative_to(root)} is missing"
    return None


def _rewrite_parquet_keeping(path: Path, column: str, keep: set[int]) -> int:
    """Rewrite `path` atomically keeping rows whose `column` is in `keep`; returns rows kept."""
    table = pq.read_table(path)
    mask = pa.array(np.isin(table.column(column).to_numpy(), list(keep)))
    kept = table.filter(mask)
    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(kept, tmp, compression="snappy")
    fsync_file(tmp)
    os.replace(tmp, path)
    fsync_dir(path.parent)
    return kept.num_rows


def _episode_stats_from_row(row: dict) -> dict[str, dict[str, np.ndarray]]:
    stats: dict[str, dict[str, np.ndarray]] = {}
    for column, value in row.items():
        if not column.startswith("stats/") or value is None:
            continue
        feature, stat = column[len("stats/") :].rsplit("/", 1)
        stats.setdefault(feature, {})[stat] = np.asarray(value, dtype=np.float64)
    return stats


def _write_stats_from_episodes(root: Path, rows: list[dict]) -> None:
    from lerobot.datasets.compute_stats import aggregate_stats
    from lerobot.datasets.utils import serialize_dict

    wanted = {r["episode_index"] for r in rows}
    per_episode = []
    for path in sorted({r["_meta_file"] for r in rows}, key=_chunk_file_key):
        for row in pq.read_table(path).to_pylist():
            if row["episode_index"] in wanted:
                stats = _episode_stats_from_row(row)
                if stats:
                    per_episode.append(stats)
    if not per_episode:
        return
    atomic_write_json(root / STATS_PATH, serialize_dict(aggregate_stats(per_episode)))


def _repair_tasks(root: Path, info: dict, kept: list[dict], report: RepairReport):
    """Make tasks.parquet list exactly the tasks up to the last one a kept episode uses."""
    import pandas as pd

    path = root / TASKS_PATH
    if not kept:
        if path.exists():
            _remove(path, root, report, "no finished episode uses a task")
        return None
    rebuilt = False
    try:
        tasks = pd.read_parquet(path)
        tasks.index.name = "task"
    except Exception:
        tasks = _rebuild_tasks(root, info, kept)
        rebuilt = True
        report.actions.append(f"rebuilt {TASKS_PATH} from the data files")
    used = {t for row in kept for t in row["tasks"]}
    missing = used - set(tasks.index)
    if missing:
        raise DatasetRepairError(f"{root}: tasks {sorted(missing)} are used by episodes but not in {TASKS_PATH}")
    max_used = max(int(tasks.loc[t, "task_index"]) for t in used)
    trimmed = tasks[tasks["task_index"] <= max_used]
    if len(trimmed) != len(tasks) or rebuilt:
        buffer = pa.BufferOutputStream()
        trimmed.to_parquet(buffer)
        atomic_write_bytes(path, buffer.getvalue().to_pybytes())
        if len(trimmed) != len(tasks):
            dropped = sorted(set(tasks.index) - set(trimmed.index))
            report.actions.append(f"dropped task(s) {dropped} of the unfinished episode")
    return trimmed


def _rebuild_tasks(root: Path, info: dict, kept: list[dict]):
    import pandas as pd

    index_to_task: dict[int, str] = {}
    for row in kept:
        if len(row["tasks"]) != 1:
            raise DatasetRepairError(
                f"{root}: {TASKS_PATH} is unreadable and episode {row['episode_index']} has several tasks, "
                "so task indices cannot be recovered"
            )
        table = pq.read_table(data_file_path(root, info, row), columns=["episode_index", "task_index"])
        ep = table.column("episode_index").to_numpy()
        for task_index in np.unique(table.column("task_index").to_numpy()[ep == row["episode_index"]]):
            index_to_task[int(task_index)] = row["tasks"][0]
    order = sorted(index_to_task)
    return pd.DataFrame(
        {"task_index": order}, index=pd.Index([index_to_task[i] for i in order], name="task")
    )


# Episodes whose files repair opens and measures; earlier ones only need to exist. A kill
# only hurts the unfinished session and save() fsyncs before returning, so damage is at the end.
DEEP_CHECKED_EPISODES = 5


def repair_dataset(
    root: str | Path, *, keep_episodes: int | None = None, check_all: bool = False
) -> RepairReport:
    """Bring the dataset at `root` back to its last consistent state; safe to run any time
    no writer is open on it (at start-up, or after a failed save).

    Restores info.json from its backup if unreadable; deletes lerobot's streaming temp dirs and
    ``images/``; deletes meta/episodes files without a footer (the unfinished session's
    commit record); keeps the longest run of episodes 0..K-1 whose data rows and video windows
    are all on disk (`keep_episodes` caps K, used to roll back a just-saved episode); deletes
    every data/video/meta file no kept episode references; trims tasks, info.json totals and
    recomputes stats.json from the per-episode stats when anything changed. A directory that
    holds no finished episode and no info.json is removed, so ``create()`` can start afresh.

    The last DEEP_CHECKED_EPISODES episodes (all with `check_all`) have their data rows
    counted and video durations measured; earlier ones are checked for existence only.
    """
    root = Path(root)
    report = RepairReport(root=root)
    if not root.exists():
        return report

    for entry in sorted(root.iterdir()):
        if entry.is_dir() and _LEROBOT_TMP_DIR.match(entry.name):
            _remove(entry, root, report, "streaming-encoder temp dir of an unfinished episode")
    if (root / IMAGES_DIR).exists():
        _remove(root / IMAGES_DIR, root, report, "temporary frame images")

    info = _load_info_or_backup(root, report)
    for path in sorted(p for top in ("meta", "data") for p in (root / top).rglob(".*.tmp")):
        _remove(path, root, report, "temp file of an interrupted atomic write")
    rows, readable_files, unreadable_files, superseded = _read_episode_rows(root, with_stats=False)
    for path in unreadable_files:
        _remove(path, root, report, "episode metadata without footer: the unfinished episode")
    for path in superseded:
        _remove(path, root, report, "rows already merged into a compacted metadata file")

    if info is None:
        if rows:
            raise DatasetRepairError(
                f"{root}: {INFO_PATH} is missing or unreadable and there is no {INFO_BACKUP_PATH}; "
                f"{len(rows)} finished episode(s) cannot be described"
            )
        leftovers = {p.name for p in root.iterdir()}
        if leftovers <= _SKELETON_ENTRIES:
            shutil.rmtree(root)
            report.actions.append("removed a dataset directory that never got an info.json")
            return report
        raise DatasetRepairError(f"{root} has no {INFO_PATH} and holds non-dataset entries {sorted(leftovers)}")

    # Longest valid prefix 0..K-1.
    kept: list[dict] = []
    data_cache: dict = {}
    video_cache: dict = {}
    for expected, row in enumerate(rows):
        if keep_episodes is not None and expected >= keep_episodes:
            report.actions.append(f"rolled back episode {row['episode_index']} and later")
            break
        if row["episode_index"] != expected:
            report.actions.append(
                f"episode indices in the metadata are not 0..N-1 at {expected}; dropped episodes from there"
            )
            break
        if check_all or expected >= len(rows) - DEEP_CHECKED_EPISODES:
            problem = _validate_episode(root, info, row, data_cache, video_cache)
        else:
            problem = _missing_files(root, info, row)
        if problem:
            report.actions.append(f"dropped episode {expected}: {problem}")
            break
        kept.append(row)
    kept_ids = {r["episode_index"] for r in kept}
    report.dropped_episodes = [r["episode_index"] for r in rows if r["episode_index"] not in kept_ids]

    # Metadata files: keep, rewrite without dropped rows, or delete.
    if report.dropped_episodes:
        for path in readable_files:
            in_file = [r for r in rows if r["_meta_file"] == path]
            keep_here = [r for r in in_file if r["episode_index"] in kept_ids]
            if not keep_here:
                _remove(path, root, report, "metadata of dropped episodes only")
            elif len(keep_here) != len(in_file):
                _rewrite_parquet_keeping(path, "episode_index", kept_ids)
                report.actions.append(f"rewrote {path.relative_to(root)} without dropped episodes")

    referenced: set[Path] = {r["_meta_file"] for r in kept}
    for row in kept:
        referenced.add(data_file_path(root, info, row))
        for key in video_keys(info["features"]):
            referenced.add(video_file_path(root, info, row, key))
    # Data files shared with dropped episodes (several episodes per file, as other tools write)
    # must lose those rows, because the loader reads every parquet under data/.
    shared = {data_file_path(root, info, r) for r in rows if r["episode_index"] not in kept_ids}
    shared &= {data_file_path(root, info, r) for r in kept}
    for path in sorted(shared):
        _rewrite_parquet_keeping(path, "episode_index", kept_ids)
        report.actions.append(f"rewrote {path.relative_to(root)} without rows of dropped episodes")

    for top, pattern in ((DATA_DIR, "*.parquet"), (EPISODES_DIR, "*.parquet"), (VIDEOS_DIR, "*.mp4")):
        for path in sorted((root / top).rglob(pattern)):
            if path not in referenced:
                _remove(path, root, report, "not referenced by any finished episode")
        _remove_empty_dirs(root / top)

    tasks = _repair_tasks(root, info, kept, report)

    total_frames = sum(int(r["length"]) for r in kept)
    total_tasks = 0 if tasks is None else len(tasks)
    splits = {"train": f"0:{len(kept)}"} if kept else {}
    counters_wrong = (
        info.get("total_episodes") != len(kept)
        or info.get("total_frames") != total_frames
        or info.get("total_tasks") != total_tasks
    )
    stats_unreadable = False
    if kept:
        try:
            json.loads((root / STATS_PATH).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            stats_unreadable = True
    if kept and (report.dropped_episodes or counters_wrong or stats_unreadable):
        _write_stats_from_episodes(root, kept)
        report.actions.append("recomputed stats.json from the finished episodes")
    elif not kept and (root / STATS_PATH).exists():
        _remove(root / STATS_PATH, root, report, "no finished episode")
    if counters_wrong:
        report.actions.append(
            f"info.json totals {info.get('total_episodes')} episodes/{info.get('total_frames')} frames "
            f"-> {len(kept)}/{total_frames}"
        )
        info.update(total_episodes=len(kept), total_frames=total_frames, total_tasks=total_tasks, splits=splits)
        atomic_write_json(root / INFO_PATH, info)

    report.episodes = len(kept)
    report.frames = total_frames
    if report.changed:
        logger.warning("repaired dataset %s", report)
    return report


# Once more than this many small meta/episodes files (fewer rows than this each) follow the
# last big one, open() merges them: every reader of the metadata (repair, standardize,
# LeRobotDataset) pays a few ms per file for its wide footer. Merging only the small tail
# keeps the cost of a merge constant however large the dataset grows.
COMPACT_AFTER_FILES = 20


def _small_trailing_episode_files(root: Path) -> list[Path]:
    tail: list[Path] = []
    for path in reversed(_episode_files_in_order(root)):
        try:
            rows = pq.read_metadata(path).num_rows
        except Exception:
            break
        if rows >= COMPACT_AFTER_FILES:
            break
        tail.append(path)
    return tail[::-1]


def compact_episode_metadata(root: str | Path, files: list[Path] | None = None) -> int:
    """Merge consecutive meta/episodes `files` (default: all) into the first; returns how many.

    Only for a repaired dataset with no writer open. Crash-safe: the merged file replaces the
    first file atomically, then the others are deleted; a crash in between leaves files whose
    rows are all in the merged one, which repair recognises as superseded and deletes.
    """
    root = Path(root)
    files = list(files) if files is not None else _episode_files_in_order(root)
    if len(files) < 2:
        return 0
    merged = pa.concat_tables([pq.read_table(p) for p in files], promote_options="default")
    merged = merged.sort_by("episode_index")
    indices = merged.column("episode_index").to_pylist()
    if indices != list(range(indices[0], indices[0] + len(indices))):
        raise DatasetRepairError(f"{root}: episodes in {files[0].name}.. are not consecutive; run repair_dataset()")
    target = files[0]
    chunk_index, file_index = _chunk_file_key(target)
    for name, value in (("meta/episodes/chunk_index", chunk_index), ("meta/episodes/file_index", file_index)):
        position = merged.schema.get_field_index(name)
        column = pa.array([value] * merged.num_rows, type=merged.schema.field(name).type)
        merged = merged.set_column(position, name, column)
    tmp = target.with_name(f".compact-{os.getpid()}.tmp")
    pq.write_table(merged, tmp, compression="snappy")
    fsync_file(tmp)
    os.replace(tmp, target)
    fsync_dir(target.parent)
    for path in files[1:]:
        path.unlink()
    for d in {p.parent for p in files}:
        fsync_dir(d)
    _remove_empty_dirs(root / EPISODES_DIR)
    return len(files)


# ── writer ──────────────────────────────────────────────────────────────────────────────


def _skip_embedding_without_images() -> None:
    """lerobot 0.6.1 runs `embed_images` on every saved episode: a per-row `datasets.map` that
    costs about 1 ms a frame even when no column holds an image (ours are all video), so
    save() grew to 10 s for a 5-minute episode. Skip it when there is nothing to embed."""
    import datasets
    from lerobot.datasets import dataset_writer

    original = dataset_writer.embed_images
    if getattr(original, "skips_without_images", False):
        return

    def has_images(feature) -> bool:
        if isinstance(feature, datasets.Image):
            return True
        if isinstance(feature, dict):
            return any(has_images(f) for f in feature.values())
        if isinstance(feature, (list, tuple)):
            return any(has_images(f) for f in feature)
        inner = getattr(feature, "feature", None)
        return inner is not None and has_images(inner)

    def embed_images(dataset):
        return original(dataset) if has_images(dict(dataset.features)) else dataset

    embed_images.skips_without_images = True
    dataset_writer.embed_images = embed_images


def _quiet_torchcodec_warning() -> None:
    """torchcodec cannot load without system FFmpeg libs and logs a long traceback on every
    import; lerobot falls back to PyAV, which is what this product uses anyway."""

    class _Filter(logging.Filter):
        def filter(self, record: logging.LogRecord) -> bool:
            return "torchcodec" not in record.getMessage()

    logging.getLogger("lerobot.utils.import_utils").addFilter(_Filter())


# Encoder presets used when the caller gives none. x264 "veryfast" costs 4.2 ms/frame at
# 640x480 on the 2-core target vs 6.0 ms for its default "medium" (files ~30 % larger);
# encoding competes with the control loop. Other codecs keep lerobot's defaults.
DEFAULT_PRESETS = {"h264": "veryfast", "hevc": "veryfast"}

# Datasets repaired by this process: after that, every save either verifies or rolls back,
# so later writers on the same directory (one per episode is fine) skip the start-up scan.
_REPAIRED_THIS_PROCESS: set[Path] = set()


class _Session:
    """One lerobot writer session: the dataset metadata and lerobot's DatasetWriter on it."""

    def __init__(self, meta, writer):
        self.meta = meta
        self.writer = writer

    def add_frame(self, frame: dict) -> None:
        self.writer.add_frame(frame)

    def save_episode(self) -> None:
        self.writer.save_episode()

    def clear_episode_buffer(self) -> None:
        self.writer.clear_episode_buffer()

    def finalize(self) -> None:
        self.writer.finalize()


_APPEND_ONLY_METADATA = None


def _append_only_metadata_class():
    """LeRobotDatasetMetadata that loads only the newest meta/episodes file.

    lerobot's writer needs nothing but the last episode's row (to continue file and frame
    numbering). Loading every row, as LeRobotDataset.resume() does, goes through the HF
    `datasets` cache: with hundreds of one-episode files that takes seconds per resume and
    writes a fresh full copy of meta/episodes under ~/.cache on every new episode.
    """
    global _APPEND_ONLY_METADATA
    if _APPEND_ONLY_METADATA is None:
        import datasets
        from lerobot.datasets.dataset_metadata import CODEBASE_VERSION, LeRobotDatasetMetadata
        from lerobot.datasets.io_utils import load_info, load_stats, load_tasks
        from lerobot.datasets.utils import check_version_compatibility

        class AppendOnlyMetadata(LeRobotDatasetMetadata):
            def _load_metadata(self):
                self.info = load_info(self.root)
                check_version_compatibility(self.repo_id, self._version, CODEBASE_VERSION)
                self.tasks = load_tasks(self.root) if self.total_tasks > 0 else None
                self.stats = load_stats(self.root)
                self.episodes = None
                if self.total_episodes > 0:
                    table = _newest_episode_rows(self.root)
                    last = table.column("episode_index").to_pylist()[-1]
                    if last != self.total_episodes - 1:
                        raise DatasetIntegrityError(
                            f"{self.root}: info.json counts {self.total_episodes} episodes but the newest "
                            f"metadata file ends at episode {last}; run repair_dataset() first"
                        )
                    self.episodes = datasets.Dataset(datasets.table.InMemoryTable(table))

        _APPEND_ONLY_METADATA = AppendOnlyMetadata
    return _APPEND_ONLY_METADATA


def _episode_files_in_order(root: Path) -> list[Path]:
    return sorted((Path(root) / EPISODES_DIR).glob("chunk-*/file-*.parquet"), key=_chunk_file_key)


def _chunk_file_key(path: Path) -> tuple[int, int]:
    return int(path.parent.name.split("-")[1]), int(path.stem.split("-")[1])


def _newest_episode_rows(root: Path) -> pa.Table:
    for path in reversed(_episode_files_in_order(root)):
        try:
            columns = [c for c in pq.read_schema(path).names if not c.startswith("stats/")]
            return pq.read_table(path, columns=columns).sort_by("episode_index")
        except Exception:
            continue  # an unfinished session's file; repair removes it
    raise DatasetIntegrityError(f"{root}: no readable meta/episodes file")


@dataclass(frozen=True)
class SavedEpisode:
    """An episode that is on disk, committed and verified."""

    root: Path
    episode_index: int
    length: int
    tasks: tuple[str, ...]
    video_frames: dict[str, int]
    save_seconds: float


class EpisodeDatasetWriter:
    """Writes episodes to the LeRobot dataset at `root`, one lerobot writer session each.

    Usage: ``open()`` -> ``add_frame(frame)`` per tick -> ``save()`` or ``discard()``; repeat.
    The first ``open()`` creates the dataset, or repairs and resumes an existing one after
    checking that fps, features and robot type agree.

    Video: streaming encoding (frames are encoded while recording, so ``save()`` does not
    encode). lerobot 0.6.1 silently drops a frame when a camera's encoder queue stays full for
    0.1 s, which leaves the MP4 shorter than the parquet; ``add_frame`` therefore waits for
    queue room instead (whoever calls add_frame is slowed down rather than the episode corrupted).

    Parameters: `fps`, `features` (see app.features), `robot_type` — checked against an
    existing dataset; `repo_id` only names the dataset (nothing is uploaded); `vcodec` (any
    lerobot RGBEncoderConfig codec), `crf`, `preset` (None: DEFAULT_PRESETS), `gop` (keyframe
    interval, lerobot's 2 keeps random access fast for training), `encoder_threads` per
    camera, `encoder_queue_maxsize` frames buffered per camera (default 10 s worth).
    One thread uses a writer; one writer per dataset directory at a time.
    """

    def __init__(
        self,
        root: str | Path,
        *,
        fps: int,
        features: dict,
        robot_type: str = ROBOT_TYPE,
        repo_id: str | None = None,
        vcodec: str = "h264",
        crf: int | None = 30,
        preset: str | int | None = None,
        gop: int = 2,
        encoder_threads: int | None = 2,
        encoder_queue_maxsize: int | None = None,
    ):
        if int(fps) != fps or fps <= 0:
            raise ValueError(f"fps must be a positive integer, got {fps!r}")
        self.root = Path(root)
        self.fps = int(fps)
        self.features = user_features(features)
        self.robot_type = robot_type
        self.repo_id = repo_id or f"local/{self.root.parent.name or 'dataset'}_{self.root.name}"
        self.vcodec = vcodec
        self.crf = crf
        self.preset = preset
        self.gop = gop
        self.encoder_threads = encoder_threads
        # Ten seconds of frames per camera: bursts are absorbed; beyond that add_frame waits.
        self.encoder_queue_maxsize = encoder_queue_maxsize or 10 * self.fps
        self._ds = None
        self._episode_index: int | None = None
        self._frames = 0
        self.last_repair: RepairReport | None = None

    # state

    @property
    def is_open(self) -> bool:
        return self._ds is not None

    @property
    def episode_index(self) -> int | None:
        """Index the episode being recorded will get (None when no session is open)."""
        return self._episode_index

    @property
    def frames_pending(self) -> int:
        return self._frames

    # lifecycle

    def open(self) -> int:
        """Start a writer session for one episode; returns that episode's index."""
        if self._ds is not None:
            raise RuntimeError("a session is already open: save() or discard() it first")
        try:
            key = self.root.resolve()
            if key not in _REPAIRED_THIS_PROCESS:
                self.last_repair = repair_dataset(self.root)
                _REPAIRED_THIS_PROCESS.add(key)
            if (self.root / INFO_PATH).exists():
                self._check_compatible(read_info(self.root))
                small_tail = _small_trailing_episode_files(self.root)
                if len(small_tail) > COMPACT_AFTER_FILES:
                    compact_episode_metadata(self.root, small_tail)
                self._ds = self._resume()
            else:
                self._ds = self._create()
                atomic_write_json(self.root / INFO_BACKUP_PATH, read_info(self.root))
        except OSError as exc:
            self._ds = None
            if is_disk_full(exc):
                raise DiskFullError(f"disk full while opening dataset {self.root}: {exc}") from exc
            raise
        self._episode_index = self._ds.meta.total_episodes
        self._frames = 0
        return self._episode_index

    def _encoder_config(self):
        from lerobot.configs import RGBEncoderConfig

        preset = self.preset if self.preset is not None else DEFAULT_PRESETS.get(self.vcodec)
        return RGBEncoderConfig(vcodec=self.vcodec, crf=self.crf, preset=preset, g=self.gop)

    def _create(self) -> _Session:
        _quiet_torchcodec_warning()
        from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

        self.root.parent.mkdir(parents=True, exist_ok=True)
        meta = LeRobotDatasetMetadata.create(
            repo_id=self.repo_id,
            fps=self.fps,
            features={k: {**v, "shape": tuple(v["shape"])} for k, v in self.features.items()},
            robot_type=self.robot_type,
            root=self.root,
            use_videos=True,
        )
        return self._session(meta)

    def _resume(self) -> _Session:
        _quiet_torchcodec_warning()
        return self._session(_append_only_metadata_class()(self.repo_id, self.root))

    def _session(self, meta) -> _Session:
        """lerobot's own writer (what LeRobotDataset.create/resume wrap) on `meta`."""
        from lerobot.datasets.dataset_writer import DatasetWriter
        from lerobot.datasets.video_utils import StreamingVideoEncoder

        _skip_embedding_without_images()

        encoder = self._encoder_config()
        writer = DatasetWriter(
            meta=meta,
            root=meta.root,
            rgb_encoder=encoder,
            depth_encoder=None,
            encoder_threads=self.encoder_threads,
            batch_encoding_size=1,
            streaming_encoder=StreamingVideoEncoder(
                fps=meta.fps,
                rgb_encoder=encoder,
                queue_maxsize=self.encoder_queue_maxsize,
                encoder_threads=self.encoder_threads,
            ),
            initial_frames=meta.total_frames,
        )
        return _Session(meta, writer)

    def _check_compatible(self, info: dict) -> None:
        problems = describe_mismatch(info, fps=self.fps, features=self.features, robot_type=self.robot_type)
        if problems:
            raise DatasetMismatchError(
                f"dataset {self.root} was recorded differently; " + "; ".join(problems)
                + ". Record into a new dataset directory, or use the settings it was recorded with."
            )

    def add_frame(self, frame: dict) -> None:
        """Append one tick: every feature plus "task" (str); no timestamp/frame_index."""
        if self._ds is None:
            raise RuntimeError("no open session: call open() first")
        self._wait_for_encoder_room()
        try:
            self._ds.add_frame(dict(frame))  # lerobot pops "task" from the dict it is given
        except (OSError, RuntimeError) as exc:
            if is_disk_full(exc):
                raise DiskFullError(
                    f"disk full while recording episode {self._episode_index} of {self.root}: {exc}. "
                    "discard() this episode and free disk space."
                ) from exc
            raise
        self._frames += 1

    def _streaming_encoder(self):
        writer = getattr(self._ds, "writer", None)
        return getattr(writer, "_streaming_encoder", None)

    def _wait_for_encoder_room(self) -> None:
        encoder = self._streaming_encoder()
        if encoder is None:
            return
        queues = getattr(encoder, "_frame_queues", {})
        threads = getattr(encoder, "_threads", {})
        for key, q in queues.items():
            while q.qsize() >= max(1, q.maxsize - 1):
                thread = threads.get(key)
                if thread is not None and not thread.is_alive():
                    return  # lerobot raises the encoder's own error on the next feed
                time.sleep(0.002)

    def _dropped_frames(self) -> dict[str, int]:
        encoder = self._streaming_encoder()
        dropped = getattr(encoder, "_dropped_frames", {}) if encoder is not None else {}
        return {k: v for k, v in dropped.items() if v}

    def save(self) -> SavedEpisode:
        """Commit the episode (save_episode + finalize) and verify it; returns what was saved.

        Raises DiskFullError or DatasetIntegrityError after rolling the episode back, so the
        dataset is left exactly as before ``open()``.
        """
        if self._ds is None:
            raise RuntimeError("no open session: call open() first")
        if self._frames == 0:
            raise ValueError("the episode has no frames; discard() it instead")
        dropped = self._dropped_frames()
        if dropped:
            self.discard()
            raise DatasetIntegrityError(
                f"episode {self._episode_index} of {self.root} was not saved: the video encoder dropped "
                f"frames {dropped}, so videos would be shorter than the data"
            )
        ds, index, length = self._ds, self._episode_index, self._frames
        start = time.perf_counter()
        failure: BaseException | None = None
        try:
            ds.save_episode()
        except BaseException as exc:
            failure = exc
        finally:
            try:
                ds.finalize()
            except BaseException as exc:
                failure = failure or exc
            self._ds = None
            self._episode_index = None
            self._frames = 0
        if failure is not None:
            self._roll_back(index)
            if is_disk_full(failure):
                raise DiskFullError(
                    f"disk full while saving episode {index} to {self.root}; the episode was rolled back "
                    f"and the {index} earlier episode(s) are intact. Free disk space before recording again."
                ) from failure
            raise failure
        try:
            row = self._saved_row(ds, index)
            video_frames = self._verify(row, index, length)
            self._make_durable(row)
        except DatasetIntegrityError:
            self._roll_back(index)
            raise
        except OSError as exc:
            self._roll_back(index)
            if is_disk_full(exc):
                raise DiskFullError(f"disk full while saving episode {index} to {self.root}: {exc}") from exc
            raise
        return SavedEpisode(
            self.root, index, length, tuple(row["tasks"]), video_frames, time.perf_counter() - start
        )

    def _roll_back(self, episode_index: int) -> None:
        try:
            self.last_repair = repair_dataset(self.root, keep_episodes=episode_index)
        except Exception:
            logger.exception("rolling back episode %s of %s failed; start-up repair will retry", episode_index, self.root)

    def _saved_row(self, ds, episode_index: int) -> dict:
        """The episode's metadata row, read back from the file this session wrote.

        Only that file is read, so save() does not slow down as the dataset grows.
        """
        latest = getattr(ds.meta, "latest_episode", None) or {}

        def first(value):
            return value[0] if isinstance(value, list) else value

        try:
            path = self.root / EPISODES_DIR / "chunk-{:03d}/file-{:03d}.parquet".format(
                first(latest["meta/episodes/chunk_index"]), first(latest["meta/episodes/file_index"])
            )
        except KeyError:
            raise DatasetIntegrityError(f"episode {episode_index} of {self.root} was not committed") from None
        try:
            columns = [c for c in pq.read_schema(path).names if not c.startswith("stats/")]
            rows = pq.read_table(path, columns=columns).to_pylist()
        except Exception as exc:
            raise DatasetIntegrityError(
                f"episode {episode_index} of {self.root}: its metadata file {path.relative_to(self.root)} "
                f"is unreadable ({exc})"
            ) from exc
        for row in rows:
            if row["episode_index"] == episode_index:
                row["_meta_file"] = path
                return row
        raise DatasetIntegrityError(f"episode {episode_index} is missing from {path.relative_to(self.root)}")

    def _verify(self, row: dict, episode_index: int, length: int) -> dict[str, int]:
        info = read_info(self.root)
        problems = []
        if info["total_episodes"] != episode_index + 1:
            problems.append(f"info.json counts {info['total_episodes']} episodes, expected {episode_index + 1}")
        if row["length"] != length:
            problems.append(f"metadata length {row['length']} != {length} frames recorded")
        data_rows = _episode_rows_in_data_file(data_file_path(self.root, info, row), episode_index)
        if data_rows != length:
            problems.append(f"data file holds {data_rows} rows != {length} frames recorded")
        video_frames = {}
        for key in video_keys(info["features"]):
            from_s, to_s = video_window(row, key)
            n = count_video_frames(video_file_path(self.root, info, row, key), from_s, to_s, info["fps"])
            video_frames[key] = n
            if n != length:
                problems.append(f"{key} video has {n} frames in [{from_s:.3f}, {to_s:.3f}) s != {length} rows")
        if problems:
            raise DatasetIntegrityError(
                f"episode {episode_index} of {self.root} failed verification and was rolled back: "
                + "; ".join(problems)
            )
        return video_frames

    def _make_durable(self, row: dict) -> None:
        """fsync the episode's files so a power cut after save() cannot lose it."""
        info = read_info(self.root)
        paths = [row["_meta_file"], data_file_path(self.root, info, row)]
        paths += [video_file_path(self.root, info, row, k) for k in video_keys(info["features"])]
        paths += [self.root / p for p in (INFO_PATH, STATS_PATH, TASKS_PATH)]
        for path in paths:
            if path.exists():
                fsync_file(path)
        for d in {p.parent for p in paths}:
            fsync_dir(d)
        atomic_write_json(self.root / INFO_BACKUP_PATH, info)

    def discard(self) -> None:
        """Throw the episode in progress away; nothing of it stays on disk."""
        if self._ds is None:
            return
        ds = self._ds
        self._ds = None
        self._episode_index = None
        self._frames = 0
        try:
            ds.clear_episode_buffer()
        finally:
            ds.finalize()
            for entry in self.root.iterdir():
                if entry.is_dir() and _LEROBOT_TMP_DIR.match(entry.name):
                    shutil.rmtree(entry, ignore_errors=True)

    def close(self) -> None:
        """Discard an unsaved episode, if any. The writer can be opened again afterwards."""
        self.discard()

    def __enter__(self) -> EpisodeDatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()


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


__all__ = [
    "DatasetError",
    "DatasetIntegrityError",
    "DatasetMismatchError",
    "DatasetRepairError",
    "DiskFullError",
    "EpisodeDatasetWriter",
    "RepairReport",
    "SavedEpisode",
    "atomic_write_json",
    "committed_episodes",
    "compact_episode_metadata",
    "count_video_frames",
    "describe_mismatch",
    "episode_count",
    "iter_video_frames",
    "read_info",
    "repair_dataset",
]
