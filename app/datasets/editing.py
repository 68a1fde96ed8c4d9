"""Editing a dataset on disk: stats, file numbering, and appending a finished one-episode dataset.

Appending moves the episode's video files under the destination's next file indices, re-indexes
its data rows, and writes its metadata row last, atomically: that row is the commit point, as for
the writer's own sessions, so :func:`app.datasets.repair.repair_dataset` undoes whatever a kill
leaves half done. File numbering and stats aggregation are lerobot's own rules, through
:mod:`app.datasets.lerobot_api`; repair and the offline resample use the same functions.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from app.datasets import lerobot_api
from app.datasets.errors import DatasetMismatchError
from app.datasets.features import video_keys
from app.datasets.layout import (
    INFO_BACKUP_PATH,
    INFO_PATH,
    STATS_PATH,
    TASKS_PATH,
    chunk_file_key,
    committed_episodes,
    data_file_path,
    describe_mismatch,
    read_info,
    video_file_path,
)
from app.datasets.storage import atomic_write_bytes, atomic_write_json, fsync_dir, fsync_file


class AppendError(ValueError):
    """The episode cannot be appended where it was asked to go."""


# ── stats ───────────────────────────────────────────────────────────────────────────────


def episode_stats(row: dict) -> dict[str, dict[str, np.ndarray]]:
    """The per-episode stats an episode's metadata row holds (its ``stats/<feature>/<stat>`` columns)."""
    stats: dict[str, dict[str, np.ndarray]] = {}
    for column, value in row.items():
        if column.startswith("stats/") and value is not None:
            feature, stat = column[len("stats/"):].rsplit("/", 1)
            stats.setdefault(feature, {})[stat] = np.asarray(value, dtype=np.float64)
    return stats


def write_dataset_stats(root: Path, per_episode: list[dict]) -> None:
    """``meta/stats.json`` as lerobot computes it from per-episode stats."""
    if per_episode:
        atomic_write_json(Path(root) / STATS_PATH,
                          lerobot_api.serialize_stats(lerobot_api.aggregate_stats(per_episode)))


def stats_of_episodes(root: Path, rows: list[dict]) -> list[dict]:
    """The stats of the committed episodes ``rows`` (read from their metadata files)."""
    wanted = {r["episode_index"] for r in rows}
    out = []
    for path in sorted({r["_meta_file"] for r in rows}, key=chunk_file_key):
        for row in pq.read_table(path).to_pylist():
            if row["episode_index"] in wanted:
                stats = episode_stats(row)
                if stats:
                    out.append(stats)
    return out


def _shift_stats(row: dict, feature: str, offset: float) -> None:
    """Stats of `feature` after adding `offset` to every value (min/max/mean/quantiles move, std stays)."""
    for column in list(row):
        if column.startswith(f"stats/{feature}/") and row[column] is not None:
            stat = column.rsplit("/", 1)[1]
            if stat in ("min", "max", "mean") or (stat.startswith("q") and stat[1:].isdigit()):
                row[column] = (np.asarray(row[column], dtype=np.float64) + offset).tolist()


def _append_stats(dst: Path, row: dict) -> None:
    """stats.json of `dst` with one more episode: lerobot's aggregation of the current and its stats."""
    try:
        current = json.loads((dst / STATS_PATH).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        current = {}
    current = {f: {k: np.asarray(v, dtype=np.float64) for k, v in s.items()} for f, s in current.items()}
    episode = episode_stats(row)
    parts = [current, episode] if current else [episode]
    write_dataset_stats(dst, parts)


# ── files ───────────────────────────────────────────────────────────────────────────────


def write_parquet_atomically(table: pa.Table, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")  # repair removes ".*.tmp" leftovers
    pq.write_table(table, tmp, compression="snappy")
    fsync_file(tmp)
    os.replace(tmp, path)
    fsync_dir(path.parent)


def _set_column(table: pa.Table, name: str, values) -> pa.Table:
    position = table.schema.get_field_index(name)
    return table.set_column(position, table.schema.field(name), pa.array(values, type=table.schema.field(name).type))


# ── appending ───────────────────────────────────────────────────────────────────────────


def append_episode(dst: Path, staged: Path, episode_index: int) -> None:
    """Move the single episode of the dataset `staged` to the end of `dst` as `episode_index`.

    In this order: video and data files under new names (unreferenced until the commit), new tasks,
    the episode's meta/episodes file (the commit), then info.json, its backup and stats.json (repair
    recomputes them from the committed rows if a kill lands in between). `staged` is removed.
    """
    info = read_info(dst)
    rows = committed_episodes(dst)
    if len(rows) != episode_index:
        raise AppendError(f"{dst} has {len(rows)} episodes; cannot append episode {episode_index}")
    last = rows[-1]
    staged_info = read_info(staged)
    problems = describe_mismatch(info, fps=staged_info["fps"], features=staged_info["features"],
                                 robot_type=staged_info.get("robot_type"))
    if problems:
        raise DatasetMismatchError(f"staging episode {episode_index} does not match {dst}: " + "; ".join(problems))
    staged_meta_path = committed_episodes(staged)[0]["_meta_file"]
    staged_meta = pq.read_table(staged_meta_path)  # with the stats columns
    row = staged_meta.to_pylist()[0]
    chunks = int(info["chunks_size"])
    frame_offset = int(info["total_frames"])
    length = int(row["length"])


    import pandas as pd

    tasks = pd.read_parquet(dst / TASKS_PATH)
    tasks.index.name = "task"
    staged_tasks = pd.read_parquet(staged / TASKS_PATH)
    staged_tasks.index.name = "task"
    task_map: dict[int, int] = {}
    new_tasks = []
    for task, staged_index in zip(staged_tasks.index, staged_tasks["task_index"], strict=True):
        if task in tasks.index:
            task_map[int(staged_index)] = int(tasks.loc[task, "task_index"])
        else:
            task_map[int(staged_index)] = len(tasks) + len(new_tasks)
            new_tasks.append(task)

    # Data rows: global frame index, episode index and task index of the destination.
    data_chunk, data_file = lerobot_api.update_chunk_file_indices(last["data/chunk_index"], last["data/file_index"], chunks)
    table = pq.read_table(data_file_path(staged, staged_info, row))
    table = _set_column(table, "episode_index", np.full(table.num_rows, episode_index, dtype=np.int64))
    table = _set_column(table, "index", table.column("index").to_numpy() + frame_offset)
    table = _set_column(table, "task_index", [task_map[int(t)] for t in table.column("task_index").to_pylist()])
    new_row = dict(row, episode_index=episode_index, dataset_from_index=frame_offset,
                   dataset_to_index=frame_offset + length)
    new_row["data/chunk_index"], new_row["data/file_index"] = data_chunk, data_file
    write_parquet_atomically(table, data_file_path(dst, info, new_row))

    for key in video_keys(info["features"]):
        chunk, file = lerobot_api.update_chunk_file_indices(last[f"videos/{key}/chunk_index"], last[f"videos/{key}/file_index"], chunks)
        new_row[f"videos/{key}/chunk_index"], new_row[f"videos/{key}/file_index"] = chunk, file
        target = video_file_path(dst, info, new_row, key)
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(video_file_path(staged, staged_info, row, key), target)
        fsync_dir(target.parent)

    if new_tasks:
        added = pd.DataFrame({"task_index": range(len(tasks), len(tasks) + len(new_tasks))},
                             index=pd.Index(new_tasks, name="task"))
        tasks = pd.concat([tasks, added])
        buffer = pa.BufferOutputStream()
        tasks.to_parquet(buffer)
        atomic_write_bytes(dst / TASKS_PATH, buffer.getvalue().to_pybytes())

    _shift_stats(new_row, "episode_index", episode_index - row["episode_index"])
    _shift_stats(new_row, "index", frame_offset - row["dataset_from_index"])
    if len(set(task_map.values())) == 1 and len(task_map) == 1:
        (old, new), = task_map.items()
        _shift_stats(new_row, "task_index", new - old)
    meta_chunk, meta_file = lerobot_api.update_chunk_file_indices(last["meta/episodes/chunk_index"], last["meta/episodes/file_index"], chunks)
    new_row["meta/episodes/chunk_index"], new_row["meta/episodes/file_index"] = meta_chunk, meta_file
    meta_table = pa.Table.from_pylist([new_row], schema=staged_meta.schema)
    meta_path = dst / "meta" / "episodes" / f"chunk-{meta_chunk:03d}" / f"file-{meta_file:03d}.parquet"
    write_parquet_atomically(meta_table, meta_path)  # commit point

    total_episodes = episode_index + 1
    info.update(total_episodes=total_episodes, total_frames=frame_offset + length, total_tasks=len(tasks),
                splits={"train": f"0:{total_episodes}"})
    atomic_write_json(dst / INFO_PATH, info)
    atomic_write_json(dst / INFO_BACKUP_PATH, info)
    _append_stats(dst, new_row)
    shutil.rmtree(staged, ignore_errors=True)
