"""The ISR-standardized copy of a raw LeRobot dataset, built from the raw dataset on disk.

Reading streams the episode (non-video columns as arrays, video frames decoded one at a
time), so memory stays flat in episode length and the same code resamples any LeRobot v3.0
dataset offline. The copy keeps a subset of the raw frames, re-timed by LeRobot to
``frame_index / fps``; ``source_frame_index`` and the raw ``capture_time_ns`` keep the link
to the original. Per-episode figures go to ``meta/isr.json`` beside LeRobot's own metadata.

Crash safety comes from :mod:`app.datasets`: each copy is one writer session, and what is
still to do is derived from disk (raw episodes not yet committed in the copy), not from a
journal.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from app.datasets import (
    DatasetError,
    DatasetIntegrityError,
    EpisodeDatasetWriter,
    SavedEpisode,
    atomic_write_json,
    committed_episodes,
    data_file_path,
    iter_video_frames,
    read_info,
    repair_dataset,
    video_file_path,
    video_window,
)
from app.features import (
    CAPTURE_TIME_KEY,
    EE_POS_KEY,
    GRIPPER_STATE_COLUMN,
    SOURCE_FRAME_INDEX_KEY,
    STATE_KEY,
    TICK_TIME_COLUMN,
    isr_features,
    user_features,
)

logger = logging.getLogger(__name__)

ISR_META_PATH = "meta/isr.json"
ISR_META_VERSION = 1
DEFAULT_GRIPPER_MAX_M = 0.07


class StandardizeOrderError(DatasetError):
    """Episodes must be copied in order: the copy's next episode index is not the one asked for."""


# ── reading an episode from disk ────────────────────────────────────────────────────────


@dataclass
class EpisodeData:
    """One episode of a LeRobot dataset on disk.

    `columns` holds every non-video column of the episode's data rows (user features in
    their declared shape, plus timestamp/frame_index/index/... ), each with one row per frame;
    shape-(1,) features (and those automatic columns) are 1-D arrays of length `length`.
    Video frames are not loaded: :meth:`frames` decodes them on demand.
    """

    root: Path
    episode_index: int
    length: int
    fps: int
    tasks: list[str]
    features: dict
    robot_type: str | None
    columns: dict[str, np.ndarray]
    video_files: dict[str, tuple[Path, float, float]] = field(repr=False)

    @property
    def task(self) -> str:
        return self.tasks[0]

    @property
    def video_keys(self) -> list[str]:
        return list(self.video_files)

    def frames(self, key: str) -> Iterator[np.ndarray]:
        """This episode's frames of camera `key`, RGB uint8 HxWx3, in order, decoded lazily.

        Raises DatasetIntegrityError if the video holds fewer frames than the episode has rows.
        """
        path, from_s, to_s = self.video_files[key]
        count = 0
        for image in iter_video_frames(path, from_s, to_s, self.fps):
            if count >= self.length:
                return
            count += 1
            yield image
        if count != self.length:
            raise DatasetIntegrityError(
                f"{key} of episode {self.episode_index} in {self.root}: video has {count} frames, "
                f"data has {self.length} rows"
            )


def _column_to_numpy(column, feature: dict | None) -> np.ndarray:
    column = column.combine_chunks()
    if pa.types.is_fixed_size_list(column.type) or pa.types.is_list(column.type):
        array = column.flatten().to_numpy(zero_copy_only=False).reshape(len(column), -1)
    else:
        array = column.to_numpy(zero_copy_only=False)
    if feature is not None and feature["dtype"] not in ("video", "image", "string"):
        shape = tuple(feature["shape"])
        # Shape-(1,) features are scalar columns in parquet; keep them 1-D here too.
        array = array.astype(feature["dtype"], copy=False).reshape((len(column), *shape) if shape != (1,) else -1)
    return array


def read_episode(raw_dir: str | Path, episode_index: int) -> EpisodeData:
    """Read episode `episode_index` of the LeRobot dataset at `raw_dir` (a finished episode)."""
    root = Path(raw_dir)
    info = read_info(root)
    rows = committed_episodes(root)
    if not 0 <= episode_index < len(rows):
        raise IndexError(f"{root} has {len(rows)} finished episode(s); there is no episode {episode_index}")
    row = rows[episode_index]
    features = info["features"]
    table = pq.read_table(
        data_file_path(root, info, row), filters=[("episode_index", "==", episode_index)]
    )
    order = np.argsort(table.column("frame_index").to_numpy(), kind="stable")
    if table.num_rows != row["length"]:
        raise DatasetIntegrityError(
            f"episode {episode_index} of {root}: data file has {table.num_rows} rows, metadata says {row['length']}"
        )
    columns = {
        name: _column_to_numpy(table.column(name), features.get(name))[order] for name in table.column_names
    }
    video_files = {}
    for key, ft in features.items():
        if ft["dtype"] == "video":
            from_s, to_s = video_window(row, key)
            video_files[key] = (video_file_path(root, info, row, key), from_s, to_s)
    return EpisodeData(
        root=root,
        episode_index=episode_index,
        length=int(row["length"]),
        fps=int(info["fps"]),
        tasks=list(row["tasks"]),
        features=features,
        robot_type=info.get("robot_type"),
        columns=columns,
        video_files=video_files,
    )


# ── selection ───────────────────────────────────────────────────────────────────────────


@dataclass(frozen=True)
class Selection:
    """Frames to keep (sorted unique int64 indices into the episode) and JSON-able figures."""

    indices: np.ndarray
    info: dict = field(default_factory=dict)


Selector = Callable[[EpisodeData], Selection]


def _validated_indices(indices, length: int) -> np.ndarray:
    array = np.asarray(indices)
    if array.ndim != 1 or array.size == 0:
        raise ValueError(f"selection must be a non-empty 1-D array of frame indices, got shape {array.shape}")
    if not np.issubdtype(array.dtype, np.integer):
        raise ValueError(f"selection indices must be integers, got dtype {array.dtype}")
    array = array.astype(np.int64)
    if np.any(np.diff(array) <= 0):
        raise ValueError("selection indices must be sorted and unique")
    if array[0] < 0 or array[-1] >= length:
        raise ValueError(f"selection indices must lie in [0, {length}), got {array[0]}..{array[-1]}")
    return array


def _jsonable(value):
    if is_dataclass(value) and not isinstance(value, type):
        return _jsonable(asdict(value))
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    return value


def every_nth_selector(n: int) -> Selector:
    """Time-uniform downsampling (the usual 'keep every n-th frame'), last frame always kept."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")

    def select(episode: EpisodeData) -> Selection:
        indices = np.arange(0, episode.length, n, dtype=np.int64)
        if indices[-1] != episode.length - 1:
            indices = np.append(indices, episode.length - 1)
        return Selection(indices, {"selector": "every_nth", "n": n})

    return select


def default_isr_selector(
    params=None,
    *,
    keyframes: str | None = "constrained",
    position_key: str = EE_POS_KEY,
    gripper_key: str | None = STATE_KEY,
    gripper_column: int = GRIPPER_STATE_COLUMN,
    gripper_max_m: float = DEFAULT_GRIPPER_MAX_M,
    use_capture_times: bool = True,
) -> Selector:
    """ISR on the end-effector path (`position_key`, metres).

    The gripper signal is the opening in metres (`gripper_key[:, gripper_column]`) divided by
    `gripper_max_m`, so ISR's 0.05 change threshold means 5 % of the full stroke.

    Timestamps: with `use_capture_times` the real tick times (``capture_time_ns[:, 0]``) are
    used, because a jittery or overrunning control loop makes ``frame_index / fps`` wrong and
    ISR's velocity and acceleration terms depend on true dt. If those times are missing or
    not strictly increasing (a wall-clock step), ``frame_index / fps`` is used instead; the
    choice is recorded per episode.
    """
    import isr

    if params is None:
        params = isr.ISRParams()
    if gripper_max_m <= 0:
        raise ValueError(f"gripper_max_m must be > 0, got {gripper_max_m}")

    def select(episode: EpisodeData) -> Selection:
        positions = np.asarray(episode.columns[position_key], dtype=np.float64)
        gripper = None
        if gripper_key is not None:
            opening = np.asarray(episode.columns[gripper_key], dtype=np.float64)[:, gripper_column]
            gripper = np.clip(opening / gripper_max_m, 0.0, 1.0)
        timestamps, time_source = None, "frame_index/fps"
        if use_capture_times and CAPTURE_TIME_KEY in episode.columns:
            ticks = np.asarray(episode.columns[CAPTURE_TIME_KEY])[:, TICK_TIME_COLUMN].astype(np.int64)
            if ticks.size < 2 or np.all(np.diff(ticks) > 0):
                # Relative to the first tick so float64 keeps sub-microsecond resolution.
                timestamps = (ticks - ticks[0]).astype(np.float64) / 1e9
                time_source = f"{CAPTURE_TIME_KEY}[:, {TICK_TIME_COLUMN}]"
            else:
                time_source = "frame_index/fps (capture times not increasing)"
        if timestamps is None:
            timestamps = np.arange(episode.length, dtype=np.float64) / episode.fps
        result = isr.resample(positions, timestamps, params=params, gripper=gripper, keyframes=keyframes)
        info = {
            "selector": "isr",
            "params": _jsonable(params),
            "keyframes": keyframes,
            "position_key": position_key,
            "gripper": None if gripper_key is None else f"{gripper_key}[:, {gripper_column}] / {gripper_max_m}",
            "timestamps": time_source,
            "cost": float(result.cost),
            "kept_ratio": float(result.kept_ratio),
        }
        forced = getattr(result, "forced_indices", None)
        if forced is not None:
            info["forced_frames"] = int(len(forced))
        return Selection(np.asarray(result.indices, dtype=np.int64), info)

    return select


# ── writing the copy ────────────────────────────────────────────────────────────────────


@dataclass(frozen=True)
class StandardizedEpisode:
    """One standardized copy: kept/total frames, the kept source indices and the selector's figures."""

    episode_index: int
    kept: int
    total: int
    indices: np.ndarray
    info: dict
    saved: SavedEpisode | None
    seconds: float


def _frame_value(array: np.ndarray, i: int, feature: dict) -> np.ndarray:
    return np.asarray(array[i], dtype=feature["dtype"]).reshape(tuple(feature["shape"]))


def _isr_writer(raw_info: dict, isr_dir: Path, vcodec: str, **writer_kwargs) -> EpisodeDatasetWriter:
    # Decoding outruns encoding, so the encoder queue would fill to its maximum: keep it at one
    # second of frames (the writer waits for room, so nothing is dropped) to bound memory.
    writer_kwargs.setdefault("encoder_queue_maxsize", raw_info["fps"])
    return EpisodeDatasetWriter(
        isr_dir,
        fps=raw_info["fps"],
        features=isr_features(user_features(raw_info["features"])),
        robot_type=raw_info.get("robot_type"),
        vcodec=vcodec,
        **writer_kwargs,
    )


def standardize_episode(
    raw_dir: str | Path,
    isr_dir: str | Path,
    episode_index: int,
    selector: Selector,
    *,
    vcodec: str = "h264",
    progress: Callable[[int, int], None] | None = None,
    writer_kwargs: dict | None = None,
    copy_as: int | None = None,
) -> StandardizedEpisode:
    """Write the frames `selector` keeps of raw episode `episode_index` to the copy at `isr_dir`.

    The copy's episode gets the same index (it must be the copy's next one) and task; every
    feature of a kept frame comes from the same raw row, images from the same source frame.
    `copy_as` gives the copy another index instead (e.g. 0 in a one-episode staging dataset
    that is appended to the real copy later). `progress(frames_done, total)` is called as raw
    frames are decoded.
    """
    copy_index = episode_index if copy_as is None else copy_as
    raw_dir, isr_dir = Path(raw_dir), Path(isr_dir)
    start = time.perf_counter()
    episode = read_episode(raw_dir, episode_index)
    selection = selector(episode)
    indices = _validated_indices(selection.indices, episode.length)
    info = _jsonable(dict(selection.info))

    raw_info = read_info(raw_dir)
    writer = _isr_writer(raw_info, isr_dir, vcodec, **(writer_kwargs or {}))
    next_index = writer.open()
    saved = None
    try:
        if next_index != copy_index:
            raise StandardizeOrderError(
                f"{isr_dir} has {next_index} episode(s); raw episode {episode_index} can only be copied as "
                f"episode {next_index}. Copy episodes in order (complete_pending does)."
            )
        saved = _copy_frames(episode, indices, writer, progress)
    finally:
        if writer.is_open:
            writer.discard()

    _record_isr_meta(isr_dir, raw_dir, copy_index, len(indices), episode.length, info)
    return StandardizedEpisode(
        episode_index, len(indices), episode.length, indices, info, saved, time.perf_counter() - start
    )


def _copy_frames(episode: EpisodeData, indices: np.ndarray, writer: EpisodeDatasetWriter, progress) -> SavedEpisode:
    features = user_features(episode.features)
    scalar_keys = [k for k, ft in features.items() if ft["dtype"] != "video"]
    video_keys = episode.video_keys
    streams = [episode.frames(k) for k in video_keys]
    keep = np.zeros(episode.length, dtype=bool)
    keep[indices] = True
    last_kept = int(indices[-1])
    try:
        for i in range(last_kept + 1):  # frames after the last kept one need no decoding
            images = [next(s) for s in streams]
            if keep[i]:
                frame = {k: _frame_value(episode.columns[k], i, features[k]) for k in scalar_keys}
                frame.update(zip(video_keys, images, strict=True))
                frame[SOURCE_FRAME_INDEX_KEY] = np.array([i], dtype=np.int64)
                frame["task"] = episode.task
                writer.add_frame(frame)
            if progress is not None:
                progress(i + 1, episode.length)
    finally:
        for s in streams:
            s.close()  # closes the video files now rather than at garbage collection
    return writer.save()


# ── meta/isr.json ───────────────────────────────────────────────────────────────────────


def record_isr_meta(isr_dir: str | Path, raw_dir: str | Path, episode_index: int, kept: int, total: int,
                    info: dict) -> None:
    """Record one copied episode's figures in the copy's meta/isr.json (atomically)."""
    _record_isr_meta(Path(isr_dir), Path(raw_dir), episode_index, kept, total, _jsonable(dict(info)))


def read_isr_meta(isr_dir: str | Path) -> dict:
    path = Path(isr_dir) / ISR_META_PATH
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return {"version": ISR_META_VERSION, "source": None, "episodes": {}}
    except ValueError as exc:  # written atomically, so this means someone edited it
        raise DatasetError(f"{path} is not valid JSON: {exc}") from exc
    meta.setdefault("episodes", {})
    return meta


def _source_ref(isr_dir: Path, raw_dir: Path) -> str:
    try:
        return os.path.relpath(raw_dir.resolve(), isr_dir.resolve())
    except ValueError:  # different drives
        return str(raw_dir.resolve())


def _record_isr_meta(isr_dir: Path, raw_dir: Path, episode_index: int, kept: int, total: int, info: dict) -> None:
    meta = read_isr_meta(isr_dir)
    meta["version"] = ISR_META_VERSION
    meta["source"] = _source_ref(isr_dir, raw_dir)
    entry = {"kept": kept, "total": total, "kept_ratio": kept / total if total else 0.0}
    entry.update({k: v for k, v in info.items() if k not in entry})
    meta["episodes"][str(episode_index)] = entry
    meta["episodes"] = dict(sorted(meta["episodes"].items(), key=lambda kv: int(kv[0])))
    atomic_write_json(isr_dir / ISR_META_PATH, meta)


# ── catching up after a crash ───────────────────────────────────────────────────────────


def pending_episodes(raw_dir: str | Path, isr_dir: str | Path) -> list[int]:
    """Raw episodes that have no standardized copy yet, in the order they must be written."""
    raw = len(committed_episodes(Path(raw_dir))) if Path(raw_dir).exists() else 0
    done = len(committed_episodes(Path(isr_dir))) if Path(isr_dir).exists() else 0
    if done > raw:
        logger.warning("%s has %d episodes but its source %s only %d", isr_dir, done, raw_dir, raw)
    return list(range(done, raw))


def _isr_source_indices(isr_dir: Path, episode_index: int) -> np.ndarray:
    episode = read_episode(isr_dir, episode_index)
    return np.asarray(episode.columns[SOURCE_FRAME_INDEX_KEY]).reshape(-1).astype(np.int64)


def _fix_isr_meta(raw_dir: Path, isr_dir: Path, selector: Selector) -> list[int]:
    """Make meta/isr.json describe exactly the copy's finished episodes; returns those recomputed.

    Entries go missing when a crash falls between saving a copy and recording its figures;
    entries become stale when repair rolled a copy back.
    """
    if not (isr_dir / "meta" / "info.json").exists():
        return []
    done = len(committed_episodes(isr_dir))
    meta = read_isr_meta(isr_dir)
    stale = [k for k in meta["episodes"] if int(k) >= done]
    if stale:
        for k in stale:
            del meta["episodes"][k]
        atomic_write_json(isr_dir / ISR_META_PATH, meta)
    recomputed = []
    for episode_index in range(done):
        if str(episode_index) in meta["episodes"]:
            continue
        stored = _isr_source_indices(isr_dir, episode_index)
        raw_episode = read_episode(raw_dir, episode_index)
        selection = selector(raw_episode)
        info = _jsonable(dict(selection.info))
        if not np.array_equal(np.asarray(selection.indices, dtype=np.int64), stored):
            info = {"note": "the selector now keeps other frames than the stored copy; kept/total are from disk"}
        info["recomputed"] = True
        _record_isr_meta(isr_dir, raw_dir, episode_index, len(stored), raw_episode.length, info)
        recomputed.append(episode_index)
    return recomputed


def prepare_copy(raw_dir: str | Path, isr_dir: str | Path, selector: Selector) -> None:
    """Repair the copy (what a crash left) and make meta/isr.json match its finished episodes:
    the first half of :func:`complete_pending`, for callers that write the episodes themselves."""
    raw_dir, isr_dir = Path(raw_dir), Path(isr_dir)
    if isr_dir.exists():
        repair_dataset(isr_dir)
    _fix_isr_meta(raw_dir, isr_dir, selector)


def complete_pending(
    raw_dir: str | Path,
    isr_dir: str | Path,
    selector: Selector,
    *,
    vcodec: str = "h264",
    progress: Callable[[int, int], None] | None = None,
    writer_kwargs: dict | None = None,
    on_start: Callable[[int], None] | None = None,
    on_episode: Callable[[StandardizedEpisode], None] | None = None,
) -> list[StandardizedEpisode]:
    """Repair the copy, fix meta/isr.json, then standardize every pending raw episode in order.

    `on_start(episode_index)` and `on_episode(result)` report each copy as it begins and ends, for
    progress displays; the list of results is returned at the end.
    """
    raw_dir, isr_dir = Path(raw_dir), Path(isr_dir)
    if isr_dir.exists():
        repair_dataset(isr_dir)
    _fix_isr_meta(raw_dir, isr_dir, selector)
    results = []
    for k in pending_episodes(raw_dir, isr_dir):
        if on_start is not None:
            on_start(k)
        result = standardize_episode(
            raw_dir, isr_dir, k, selector, vcodec=vcodec, progress=progress, writer_kwargs=writer_kwargs
        )
        results.append(result)
        if on_episode is not None:
            on_episode(result)
    return results


__all__ = [
    "EpisodeData",
    "ISR_META_PATH",
    "Selection",
    "Selector",
    "StandardizeOrderError",
    "StandardizedEpisode",
    "complete_pending",
    "default_isr_selector",
    "every_nth_selector",
    "pending_episodes",
    "prepare_copy",
    "read_episode",
    "read_isr_meta",
    "record_isr_meta",
    "standardize_episode",
]
