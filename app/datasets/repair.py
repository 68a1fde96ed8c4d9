"""Start-up repair of a dataset a crash left half-written (lerobot has no repair tool).

The commit point of an episode is its ``meta/episodes`` parquet file being complete (lerobot
writes it last, inside ``finalize()``). Everything else is derived: repair drops files no
committed episode references, trims ``info.json`` totals and tasks, and recomputes
``stats.json`` from the per-episode stats.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from app.datasets import frame_histograms, lerobot_api
from app.datasets.editing import stats_of_episodes, write_dataset_stats
from app.datasets.errors import DatasetRepairError
from app.datasets.features import video_keys
from app.datasets.layout import (
    DATA_DIR,
    EPISODES_DIR,
    IMAGES_DIR,
    INFO_BACKUP_PATH,
    INFO_PATH,
    SKELETON_ENTRIES,
    STATS_PATH,
    TASKS_PATH,
    VIDEOS_DIR,
    chunk_file_key,
    data_file_path,
    episode_file_table,
    episode_files_in_order,
    read_episode_rows,
    read_info,
    video_file_path,
    video_window,
)
from app.datasets.storage import (
    atomic_write_bytes,
    atomic_write_json,
    fsync_dir,
    fsync_file,
    suppress_oserror,
)

logger = logging.getLogger(__name__)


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
        with suppress_oserror():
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


def _write_stats_from_episodes(root: Path, rows: list[dict]) -> None:
    write_dataset_stats(root, stats_of_episodes(root, rows))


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
        if entry.is_dir() and lerobot_api.ENCODER_TEMP_DIR.match(entry.name):
            _remove(entry, root, report, "streaming-encoder temp dir of an unfinished episode")
    if (root / IMAGES_DIR).exists():
        _remove(root / IMAGES_DIR, root, report, "temporary frame images")

    info = _load_info_or_backup(root, report)
    for path in sorted(p for top in ("meta", "data") for p in (root / top).rglob(".*.tmp")):
        _remove(path, root, report, "temp file of an interrupted atomic write")
    rows, readable_files, unreadable_files, superseded = read_episode_rows(root, with_stats=False)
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
        shutil.rmtree(root / frame_histograms.HISTOGRAMS_DIR, ignore_errors=True)  # no episode was committed
        leftovers = {p.name for p in root.iterdir()}
        if leftovers <= SKELETON_ENTRIES:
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
    # Frame histograms logged for episodes that were never committed (or were just rolled back).
    frame_histograms.remove_logs(root, from_=len(kept))
    frame_histograms.remove_empty_folder(root)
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


def small_trailing_episode_files(root: Path) -> list[Path]:
    tail: list[Path] = []
    for path in reversed(episode_files_in_order(root)):
        try:
            rows = episode_file_table(path).num_rows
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
    files = list(files) if files is not None else episode_files_in_order(root)
    if len(files) < 2:
        return 0
    merged = pa.concat_tables([pq.read_table(p) for p in files], promote_options="default")
    merged = merged.sort_by("episode_index")
    indices = merged.column("episode_index").to_pylist()
    if indices != list(range(indices[0], indices[0] + len(indices))):
        raise DatasetRepairError(f"{root}: episodes in {files[0].name}.. are not consecutive; run repair_dataset()")
    target = files[0]
    chunk_index, file_index = chunk_file_key(target)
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


