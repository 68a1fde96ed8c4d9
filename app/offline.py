"""`isr-teleop resample`: the ISR-standardized copy of any LeRobot v3.0 dataset on disk.

The copy has the guarantees of the one the recorder writes (it is written by the same code,
:func:`app.standardize.standardize_episode`): every feature copied at the kept frames, images
from the same source frames, re-timed to ``frame_index / fps``, ``source_frame_index`` kept,
per-episode figures in ``meta/isr.json``.

Where the positions come from: a named end-effector feature (metres, first three columns), or
joint positions through the Piper forward kinematics. Datasets from other tools often lack
``capture_time_ns``; ISR then uses ``frame_index / fps`` as timestamps.

Parallelism. LeRobot datasets are append-only in episode order, so episode k must be written
as the destination's k-th episode. With several workers, each worker process standardizes one
episode into its own one-episode *staging* dataset (beside the destination, same writer), and
the parent appends finished staging episodes in order: their video files are moved under the
destination's next file indices, the data rows re-indexed, and the episode's metadata row
written last, atomically — that row is the commit point, exactly as for the recorder's own
sessions, so :func:`app.datasets.repair_dataset` undoes whatever a kill leaves half done and
the next run continues from :func:`app.standardize.pending_episodes`. Staging datasets are never
adopted after a kill: a rerun deletes them and recomputes those episodes.
(lerobot's own ``aggregate_datasets`` does not fit: it creates a new dataset from complete
sources in one pass, re-packs video files, and is not resumable.) One worker runs in-process
with the destination's own writer, no staging. The default pool has one worker per two CPUs:
a single copy already overlaps decoding with its encoder threads (see CPUS_PER_WORKER).
"""

from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing as mp
import os
import shutil
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from app.datasets import (
    INFO_BACKUP_PATH,
    INFO_PATH,
    STATS_PATH,
    TASKS_PATH,
    DatasetError,
    DatasetMismatchError,
    atomic_write_bytes,
    atomic_write_json,
    committed_episodes,
    compact_episode_metadata,
    data_file_path,
    describe_mismatch,
    fsync_dir,
    fsync_file,
    read_info,
    video_file_path,
)
from app.features import (
    CAPTURE_TIME_KEY,
    EE_POS_KEY,
    SOURCE_FRAME_INDEX_KEY,
    STATE_KEY,
    TICK_TIME_COLUMN,
    isr_features,
    user_features,
    video_keys,
)
from app.standardize import (
    DEFAULT_GRIPPER_MAX_M,
    ISR_META_PATH,
    EpisodeData,
    Selection,
    StandardizedEpisode,
    default_isr_selector,
    pending_episodes,
    prepare_copy,
    read_isr_meta,
    record_isr_meta,
    standardize_episode,
)

logger = logging.getLogger(__name__)

SUPPORTED_CODEBASE_VERSION = "v3.0"
# Columns added to an episode's columns for the selector: positions and the normalised gripper.
_POSITIONS_COLUMN = "_isr_offline.positions"
_GRIPPER_COLUMN = "_isr_offline.gripper"
# Metadata files merged once a run appended more than this many (as the recorder's writer does).
_COMPACT_AFTER_FILES = 20


# ── errors ──────────────────────────────────────────────────────────────────────────────


class SourceDatasetError(DatasetError):
    """The source is not a LeRobot v3.0 dataset this tool can standardize."""


class UnsupportedDatasetVersionError(SourceDatasetError):
    """The source is a LeRobot dataset of another format version than v3.0."""


class MissingFeatureError(SourceDatasetError):
    """A feature named on the command line (or needed by default) is not in the source dataset."""


class DestinationError(DatasetError):
    """The destination holds something other than the standardized copy of this source."""


# ── where positions, gripper and time come from ─────────────────────────────────────────


def parse_slice(text: str) -> tuple[int, int]:
    """'0:6' -> (0, 6): columns start (inclusive) to stop (exclusive)."""
    try:
        start_text, stop_text = text.split(":")
        start, stop = int(start_text), int(stop_text)
    except ValueError:
        raise ValueError(f"a column range looks like START:STOP (e.g. 0:6), got {text!r}") from None
    if not 0 <= start < stop:
        raise ValueError(f"column range {text!r} must satisfy 0 <= START < STOP")
    return start, stop


def parse_feature_column(text: str) -> tuple[str, int | None]:
    """'observation.state:6' -> ('observation.state', 6); 'gripper_pos' -> ('gripper_pos', None)."""
    name, sep, index = text.rpartition(":")
    if not sep:
        return text, None
    try:
        return name, int(index)
    except ValueError:
        raise ValueError(f"expected FEATURE or FEATURE:INDEX, got {text!r}") from None


def _feature_width(feature: dict) -> int:
    return int(np.prod(feature["shape"])) if feature["shape"] else 1


def _available(features: dict) -> str:
    numeric = [k for k, ft in user_features(features).items() if ft["dtype"] not in ("video", "image", "string")]
    return ", ".join(f"{k} {tuple(features[k]['shape'])}" for k in numeric) or "none"


@dataclass(frozen=True)
class PositionSource:
    """End-effector positions (metres) and the gripper signal (0..1) of an episode.

    Either `ee_feature` (its columns `ee_columns`, metres) or `state_feature` columns
    `joint_columns` (six Piper joints; radians, or degrees with `joints_in_degrees`) through
    the Piper forward kinematics (tool-centre point). The gripper is `gripper_feature` column
    `gripper_column` divided by `gripper_max` (its fully-open value), or absent.
    """

    ee_feature: str | None = None
    ee_columns: tuple[int, int] = (0, 3)
    state_feature: str | None = None
    joint_columns: tuple[int, int] = (0, 6)
    joints_in_degrees: bool = False
    gripper_feature: str | None = None
    gripper_column: int = 0
    gripper_max: float = DEFAULT_GRIPPER_MAX_M

    def describe_positions(self) -> str:
        if self.ee_feature is not None:
            a, b = self.ee_columns
            return f"{self.ee_feature}[:, {a}:{b}]"
        a, b = self.joint_columns
        unit = "deg" if self.joints_in_degrees else "rad"
        return f"Piper FK (tcp) of {self.state_feature}[:, {a}:{b}] ({unit})"

    def describe_gripper(self) -> str | None:
        if self.gripper_feature is None:
            return None
        return f"{self.gripper_feature}[:, {self.gripper_column}] / {self.gripper_max}"

    def positions(self, episode: EpisodeData) -> np.ndarray:
        if self.ee_feature is not None:
            a, b = self.ee_columns
            values = np.asarray(episode.columns[self.ee_feature], dtype=np.float64).reshape(episode.length, -1)
            return np.ascontiguousarray(values[:, a:b])
        a, b = self.joint_columns
        joints = np.asarray(episode.columns[self.state_feature], dtype=np.float64).reshape(episode.length, -1)[:, a:b]
        if self.joints_in_degrees:
            joints = np.deg2rad(joints)
        return _piper_kinematics().ee_positions(np.ascontiguousarray(joints))

    def gripper(self, episode: EpisodeData) -> np.ndarray | None:
        if self.gripper_feature is None:
            return None
        values = np.asarray(episode.columns[self.gripper_feature], dtype=np.float64).reshape(episode.length, -1)
        return np.clip(values[:, self.gripper_column] / self.gripper_max, 0.0, 1.0)


@lru_cache(maxsize=1)
def _piper_kinematics():
    from isr.kinematics import PiperKinematics

    return PiperKinematics()


def resolve_position_source(
    features: dict,
    *,
    ee_feature: str | None = None,
    ee_columns: tuple[int, int] | None = None,
    state_feature: str | None = None,
    joint_columns: tuple[int, int] | None = None,
    joints_in_degrees: bool = False,
    gripper: str | None = None,
    gripper_max: float = DEFAULT_GRIPPER_MAX_M,
) -> PositionSource:
    """Check the named features against the dataset's `features` and fill in the defaults.

    Defaults: `observation.ee_pos` if the dataset has it, else Piper FK of `observation.state`
    columns 0:6. Gripper: `gripper` is FEATURE[:INDEX] or "none"; by default the column named
    "gripper" of the state feature (or of observation.state), if there is one.
    Raises MissingFeatureError naming the dataset's numeric features.
    """

    def require(name: str, what: str, min_width: int) -> dict:
        if name not in features:
            raise MissingFeatureError(f"{what} feature {name!r} is not in the dataset; it has: {_available(features)}")
        ft = features[name]
        if ft["dtype"] in ("video", "image", "string"):
            raise MissingFeatureError(f"{what} feature {name!r} is a {ft['dtype']} feature, not numbers")
        if _feature_width(ft) < min_width:
            raise MissingFeatureError(
                f"{what} feature {name!r} has shape {tuple(ft['shape'])}; at least {min_width} column(s) needed"
            )
        return ft

    if ee_feature is not None and state_feature is not None:
        raise ValueError("give either --ee-feature (positions) or --state-feature (joints through FK), not both")
    if not gripper_max > 0:
        raise ValueError(f"--gripper-max must be > 0, got {gripper_max}")
    use_fk = state_feature is not None or (ee_feature is None and EE_POS_KEY not in features)
    source = PositionSource(gripper_max=float(gripper_max), joints_in_degrees=joints_in_degrees)
    if use_fk:
        state_feature = state_feature or STATE_KEY
        columns = joint_columns or (0, 6)
        if columns[1] - columns[0] != 6:
            raise ValueError(f"--joint-slice must select the six Piper joints, got {columns[0]}:{columns[1]}")
        if state_feature not in features and ee_feature is None and EE_POS_KEY not in features:
            raise MissingFeatureError(
                f"no end-effector positions: the dataset has neither {EE_POS_KEY!r} nor joints in {state_feature!r}; "
                f"name them with --ee-feature or --state-feature/--joint-slice. It has: {_available(features)}"
            )
        require(state_feature, "joint", columns[1])
        source = replace(source, state_feature=state_feature, joint_columns=columns)
    else:
        ee_feature = ee_feature or EE_POS_KEY
        columns = ee_columns or (0, 3)
        require(ee_feature, "end-effector", columns[1])
        source = replace(source, ee_feature=ee_feature, ee_columns=columns)

    if gripper is not None and gripper.lower() == "none":
        return source
    if gripper is not None:
        name, column = parse_feature_column(gripper)
        ft = require(name, "gripper", 1 if column is None else column + 1)
        if column is None:
            if _feature_width(ft) != 1:
                raise ValueError(f"--gripper {name}: the feature has {_feature_width(ft)} columns; add :INDEX")
            column = 0
        return replace(source, gripper_feature=name, gripper_column=column)
    for name in (source.state_feature, STATE_KEY):
        names = (features.get(name) or {}).get("names") or []
        if isinstance(names, dict):  # LeRobot v2-style {"motors": [...]}
            names = next(iter(names.values()), [])
        if "gripper" in list(names):
            return replace(source, gripper_feature=name, gripper_column=list(names).index("gripper"))
    return source


def episode_timestamps(episode: EpisodeData, use_capture_times: bool = True) -> tuple[np.ndarray, str]:
    """Seconds from the episode's first frame, and where they came from (as the ISR selector does):
    the recorder's tick times when present and increasing, else ``frame_index / fps``."""
    if use_capture_times and CAPTURE_TIME_KEY in episode.columns:
        ticks = np.asarray(episode.columns[CAPTURE_TIME_KEY]).reshape(episode.length, -1)[:, TICK_TIME_COLUMN]
        ticks = ticks.astype(np.int64)
        if ticks.size < 2 or np.all(np.diff(ticks) > 0):
            return (ticks - ticks[0]).astype(np.float64) / 1e9, f"{CAPTURE_TIME_KEY}[:, {TICK_TIME_COLUMN}]"
    return np.arange(episode.length, dtype=np.float64) / episode.fps, "frame_index/fps"


@dataclass(frozen=True)
class OfflineSelector:
    """ISR on an episode's positions from `source` (a picklable selector for worker processes)."""

    source: PositionSource
    params: object  # isr.ISRParams
    keyframes: str | None = "constrained"
    use_capture_times: bool = True

    def settings(self) -> dict:
        """What decides the kept frames; a resumed run must use the same."""
        from dataclasses import asdict

        return {
            "params": asdict(self.params),
            "keyframes": self.keyframes,
            "positions": self.source.describe_positions(),
            "gripper": self.source.describe_gripper(),
            "use_capture_times": self.use_capture_times,
        }

    def __call__(self, episode: EpisodeData) -> Selection:
        columns = dict(episode.columns)
        columns[_POSITIONS_COLUMN] = self.source.positions(episode)
        gripper = self.source.gripper(episode)
        if gripper is not None:
            columns[_GRIPPER_COLUMN] = gripper[:, None]
        select = default_isr_selector(
            self.params,
            keyframes=self.keyframes,
            position_key=_POSITIONS_COLUMN,
            gripper_key=None if gripper is None else _GRIPPER_COLUMN,
            gripper_column=0,
            gripper_max_m=1.0,  # already normalised by the source
            use_capture_times=self.use_capture_times,
        )
        selection = select(replace(episode, columns=columns))
        info = dict(selection.info)
        info["position_key"] = self.source.describe_positions()
        info["gripper"] = self.source.describe_gripper()
        return Selection(selection.indices, info)


def isr_settings_from_config(config, task: str | None = None):
    """ISR settings of `task` (a key of [isr.tasks.*]) or of the config's own task."""
    from app.config import ConfigError

    if task is None:
        return config.isr
    if task not in config.isr_by_task:
        known = ", ".join(sorted(config.isr_by_task)) or "none"
        raise ConfigError(f"--task {task!r}: no [isr.tasks.{task}] section in {config.source}; known: {known}")
    return config.isr_by_task[task]


def make_selector(settings, source: PositionSource, **overrides) -> OfflineSelector:
    """An OfflineSelector from ISRSettings (app.config) with command-line `overrides`
    (d_target, lambda_vel, lambda_acc, keyframes, gripper_threshold, use_capture_times; None = keep)."""
    import isr

    values = {
        "d_target": settings.d_target,
        "lambda_vel": settings.lambda_vel,
        "lambda_acc": settings.lambda_acc,
        "keyframes": settings.keyframes,
        "gripper_threshold": settings.gripper_threshold,
        "use_capture_times": settings.use_capture_times,
    }
    values.update({k: v for k, v in overrides.items() if v is not None})
    params = isr.ISRParams(
        d_target=values["d_target"],
        lambda_vel=values["lambda_vel"],
        lambda_acc=values["lambda_acc"],
        gripper_threshold=values["gripper_threshold"],
        gripper_merge_gap=settings.gripper_merge_gap,
    )
    keyframes = None if values["keyframes"] in (None, "none") else values["keyframes"]
    return OfflineSelector(source, params, keyframes, bool(values["use_capture_times"]))


# ── checks ──────────────────────────────────────────────────────────────────────────────


def read_source_info(src: Path) -> dict:
    """info.json of a LeRobot v3.0 dataset at `src`, or a SourceDatasetError saying why not."""
    src = Path(src)
    if not src.is_dir():
        raise SourceDatasetError(f"{src} is not a directory")
    if not (src / INFO_PATH).is_file():
        hint = ""
        if (src / "raw" / INFO_PATH).is_file():
            hint = f" (the recorder's raw dataset is {src / 'raw'})"
        raise SourceDatasetError(f"{src} is not a LeRobot dataset: it has no {INFO_PATH}{hint}")
    try:
        info = read_info(src)
    except ValueError as exc:
        raise SourceDatasetError(f"{src / INFO_PATH} is not valid JSON: {exc}") from exc
    version = info.get("codebase_version")
    if version != SUPPORTED_CODEBASE_VERSION:
        raise UnsupportedDatasetVersionError(
            f"{src} is a LeRobot {version or 'unknown-version'} dataset; resample reads {SUPPORTED_CODEBASE_VERSION} "
            "only. Convert it first with lerobot's converter (python -m lerobot.scripts.convert_dataset_v21_to_v30)."
        )
    features = info.get("features", {})
    if SOURCE_FRAME_INDEX_KEY in features:
        raise SourceDatasetError(f"{src} is already a standardized copy (it has {SOURCE_FRAME_INDEX_KEY!r})")
    images = [k for k, ft in features.items() if ft.get("dtype") == "image"]
    if images:
        raise SourceDatasetError(
            f"{src}: image features stored in parquet ({', '.join(images)}) are not supported; only video features"
        )
    return info


def _is_within(path: Path, other: Path) -> bool:
    try:
        path.resolve().relative_to(other.resolve())
        return True
    except ValueError:
        return False


def check_destination(src: Path, dst: Path, src_info: dict, settings: dict | None = None) -> None:
    """Raise DestinationError unless `dst` is absent, empty, or this source's copy made with `settings`."""
    if _is_within(dst, src) or _is_within(src, dst):
        raise DestinationError(f"destination {dst} and source {src} must not contain each other")
    if not dst.exists():
        return
    if not dst.is_dir():
        raise DestinationError(f"destination {dst} exists and is not a directory")
    if not (dst / INFO_PATH).exists() and not (dst / "meta" / "info.json.bak").exists():
        entries = sorted(p.name for p in dst.iterdir())
        if entries and not set(entries) <= {"meta", "data", "videos", "images"}:
            raise DestinationError(
                f"destination {dst} exists and is not a LeRobot dataset (holds {entries[:5]}); "
                "give a new or empty directory"
            )
        return
    info = read_info(dst) if (dst / INFO_PATH).exists() else {}
    expected = isr_features(user_features(src_info["features"]))
    problems = describe_mismatch(info, fps=src_info["fps"], features=expected, robot_type=src_info.get("robot_type"))
    if problems and info:
        raise DestinationError(
            f"destination {dst} holds a different dataset: " + "; ".join(problems) + ". Give a new directory."
        )
    meta = read_isr_meta(dst)
    source_ref = meta.get("source")
    if source_ref is None:
        raise DestinationError(f"destination {dst} is a LeRobot dataset but not a standardized copy (no {ISR_META_PATH})")
    if (dst / source_ref).resolve() != src.resolve():
        raise DestinationError(
            f"destination {dst} is the standardized copy of {(dst / source_ref).resolve()}, not of {src.resolve()}"
        )
    done, total = len(committed_episodes(dst)), len(committed_episodes(src))
    if done > total:
        raise DestinationError(f"destination {dst} has {done} episodes but its source {src} only {total}")
    stored = meta.get("offline")
    if settings is not None and stored is not None and stored != settings:
        changed = sorted(k for k in set(stored) | set(settings) if stored.get(k) != settings.get(k))
        raise DestinationError(
            f"destination {dst} was standardized with other settings ({', '.join(changed)} differ: "
            f"stored {({k: stored.get(k) for k in changed})}); rerun with the same options or use a new directory"
        )


def _record_settings(dst: Path, settings: dict) -> None:
    meta = read_isr_meta(dst)
    if meta.get("offline") != settings:
        meta["offline"] = settings
        atomic_write_json(dst / ISR_META_PATH, meta)


@contextlib.contextmanager
def destination_lock(dst: Path):
    """One resample run per destination: a second one fails at once instead of interleaving."""
    import fcntl

    dst.parent.mkdir(parents=True, exist_ok=True)
    path = dst.parent / f".{dst.name}.lock"
    with open(path, "a+") as handle:
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DestinationError(f"another resample run is writing {dst} (lock {path})") from None
        try:
            yield
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


def usable_cpus() -> int:
    """Processes the machine can run at once (CPU affinity, not the host's core count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


# One episode being copied keeps about 1.4 cores busy (decoding in the caller's thread, one
# encoder thread per camera), measured with benchmarks/bench_offline.py: on 2 cores a second
# worker gained nothing and cost 15 % more CPU, so the pool gets one worker per two CPUs.
CPUS_PER_WORKER = 2


def default_worker_count() -> int:
    return max(1, usable_cpus() // CPUS_PER_WORKER)


# ── appending a one-episode staging dataset to the destination ──────────────────────────


def _next_file(chunk_index: int, file_index: int, chunks_size: int) -> tuple[int, int]:
    # lerobot's update_chunk_file_indices, without importing lerobot (and torch) in the parent.
    if file_index == chunks_size - 1:
        return chunk_index + 1, 0
    return chunk_index, file_index + 1


def _stats_from_row(row: dict) -> dict[str, dict[str, np.ndarray]]:
    stats: dict[str, dict[str, np.ndarray]] = {}
    for column, value in row.items():
        if column.startswith("stats/") and value is not None:
            feature, stat = column[len("stats/"):].rsplit("/", 1)
            stats.setdefault(feature, {})[stat] = np.asarray(value, dtype=np.float64)
    return stats


def _aggregate_two(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Stats of the union of two sets of frames: the combination rule of lerobot's aggregate_stats
    (count-weighted means, parallel variance, count-weighted quantiles)."""
    counts = np.stack([a["count"], b["count"]])
    means = np.stack([a["mean"], b["mean"]])
    total = counts.sum(axis=0)
    weights = counts
    while weights.ndim < means.ndim:
        weights = np.expand_dims(weights, axis=-1)
    mean = (means * weights).sum(axis=0) / total
    variance = ((np.stack([a["std"] ** 2, b["std"] ** 2]) + (means - mean) ** 2) * weights).sum(axis=0) / total
    out = {"min": np.minimum(a["min"], b["min"]), "max": np.maximum(a["max"], b["max"]), "mean": mean,
           "std": np.sqrt(variance), "count": total}
    for key in a:
        if key.startswith("q") and key[1:].isdigit() and key in b:
            out[key] = (np.stack([a[key], b[key]]) * weights).sum(axis=0) / total
    return out


def _jsonable_stats(stats: dict) -> dict:
    return {f: {k: np.asarray(v).tolist() for k, v in s.items()} for f, s in stats.items()}


def _write_parquet_atomically(table: pa.Table, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")  # repair removes ".*.tmp" leftovers
    pq.write_table(table, tmp, compression="snappy")
    fsync_file(tmp)
    os.replace(tmp, path)
    fsync_dir(path.parent)


def _set_column(table: pa.Table, name: str, values) -> pa.Table:
    position = table.schema.get_field_index(name)
    return table.set_column(position, table.schema.field(name), pa.array(values, type=table.schema.field(name).type))


def _shift_stats(row: dict, feature: str, offset: float) -> None:
    """Stats of `feature` after adding `offset` to every value (min/max/mean/quantiles move, std stays)."""
    for column in list(row):
        if column.startswith(f"stats/{feature}/") and row[column] is not None:
            stat = column.rsplit("/", 1)[1]
            if stat in ("min", "max", "mean") or (stat.startswith("q") and stat[1:].isdigit()):
                row[column] = (np.asarray(row[column], dtype=np.float64) + offset).tolist()


def append_staged_episode(dst: Path, staged: Path, episode_index: int, *, src: Path, settings: dict) -> None:
    """Move the single episode of the staging dataset `staged` to the end of `dst` as `episode_index`.

    The first episode: the staging dataset (with its meta/isr.json pointed at `src`) becomes
    `dst` by one rename. Later ones, in this order: video and data files under new names
    (unreferenced until the commit), new tasks, the episode's meta/episodes file (the commit),
    then info.json, its backup and stats.json (repair recomputes them from the committed rows
    if a kill lands in between). The caller records the episode's figures in meta/isr.json.
    """
    if not (dst / INFO_PATH).exists():
        if episode_index != 0:
            raise DestinationError(f"{dst} has no dataset yet; episode {episode_index} cannot come first")
        meta = read_isr_meta(staged)
        meta["source"] = os.path.relpath(src.resolve(), dst.resolve())
        meta["offline"] = settings
        atomic_write_json(staged / ISR_META_PATH, meta)
        if dst.exists():
            shutil.rmtree(dst)  # empty, or a skeleton without info.json (check_destination)
        os.rename(staged, dst)
        fsync_dir(dst.parent)
        return
    (staged / ISR_META_PATH).unlink(missing_ok=True)

    info = read_info(dst)
    rows = committed_episodes(dst)
    if len(rows) != episode_index:
        raise DestinationError(f"{dst} has {len(rows)} episodes; cannot append episode {episode_index}")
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
    data_chunk, data_file = _next_file(last["data/chunk_index"], last["data/file_index"], chunks)
    table = pq.read_table(data_file_path(staged, staged_info, row))
    table = _set_column(table, "episode_index", np.full(table.num_rows, episode_index, dtype=np.int64))
    table = _set_column(table, "index", table.column("index").to_numpy() + frame_offset)
    table = _set_column(table, "task_index", [task_map[int(t)] for t in table.column("task_index").to_pylist()])
    new_row = dict(row, episode_index=episode_index, dataset_from_index=frame_offset,
                   dataset_to_index=frame_offset + length)
    new_row["data/chunk_index"], new_row["data/file_index"] = data_chunk, data_file
    _write_parquet_atomically(table, data_file_path(dst, info, new_row))

    for key in video_keys(info["features"]):
        chunk, file = _next_file(last[f"videos/{key}/chunk_index"], last[f"videos/{key}/file_index"], chunks)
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
    meta_chunk, meta_file = _next_file(last["meta/episodes/chunk_index"], last["meta/episodes/file_index"], chunks)
    new_row["meta/episodes/chunk_index"], new_row["meta/episodes/file_index"] = meta_chunk, meta_file
    meta_table = pa.Table.from_pylist([new_row], schema=staged_meta.schema)
    meta_path = dst / "meta" / "episodes" / f"chunk-{meta_chunk:03d}" / f"file-{meta_file:03d}.parquet"
    _write_parquet_atomically(meta_table, meta_path)  # commit point

    total_episodes = episode_index + 1
    info.update(total_episodes=total_episodes, total_frames=frame_offset + length, total_tasks=len(tasks),
                splits={"train": f"0:{total_episodes}"})
    atomic_write_json(dst / INFO_PATH, info)
    atomic_write_json(dst / INFO_BACKUP_PATH, info)
    _append_stats(dst, new_row)
    shutil.rmtree(staged, ignore_errors=True)


def _append_stats(dst: Path, row: dict) -> None:
    import json

    episode = _stats_from_row(row)
    try:
        current = json.loads((dst / STATS_PATH).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        current = {}
    merged = {}
    for feature, stats in episode.items():
        if feature in current:
            merged[feature] = _aggregate_two({k: np.asarray(v, dtype=np.float64) for k, v in current[feature].items()},
                                             stats)
        else:
            merged[feature] = stats
    atomic_write_json(dst / STATS_PATH, _jsonable_stats(merged))


# ── running ─────────────────────────────────────────────────────────────────────────────


@dataclass
class ResampleResult:
    """What a run did: episodes written now, already there before, frames kept of frames read."""

    dst: Path
    written: list[int] = field(default_factory=list)
    already_done: int = 0
    kept_frames: int = 0
    total_frames: int = 0
    seconds: float = 0.0
    workers: int = 1

    @property
    def kept_ratio(self) -> float:
        return self.kept_frames / self.total_frames if self.total_frames else math.nan


def _set_parent_death_signal() -> None:
    """Linux: a pool worker dies with the parent, so a killed run leaves no writer behind."""
    try:
        import ctypes
        import signal

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _worker_init(parent_pid: int) -> None:
    _set_parent_death_signal()
    if os.getppid() != parent_pid:  # the parent died before the signal was armed
        os._exit(1)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("HF_DATASETS_DISABLE_PROGRESS_BARS", "1")
    from app.cli import quiet_ffmpeg

    quiet_ffmpeg()


def _standardize_into_staging(src: str, staged: str, episode_index: int, selector, vcodec: str,
                              writer_kwargs: dict) -> StandardizedEpisode:
    shutil.rmtree(staged, ignore_errors=True)
    return standardize_episode(src, staged, episode_index, selector, vcodec=vcodec, writer_kwargs=writer_kwargs,
                               copy_as=0)


def staging_root(dst: Path) -> Path:
    """Where workers write their one-episode datasets: beside dst, so moving files is a rename."""
    return dst.parent / f".{dst.name}.staging"


def resample_dataset(
    src: str | Path,
    dst: str | Path,
    selector: OfflineSelector,
    *,
    workers: int = 1,
    vcodec: str = "h264",
    crf: int | None = 23,
    progress: Callable[[StandardizedEpisode], None] | None = None,
    on_pending: Callable[[int, int], None] | None = None,
) -> ResampleResult:
    """Write (or complete) the standardized copy of `src` at `dst`.

    `on_pending(pending, already_done)` is called once the work is known; `progress(result)`
    after each episode is committed, in episode order. An interrupted run (killed, or failed)
    is continued by calling this again with the same settings.
    """
    src, dst = Path(src).resolve(), Path(dst).resolve()
    start = time.perf_counter()
    src_info = read_source_info(src)
    settings = selector.settings()
    check_destination(src, dst, src_info, settings)
    result = ResampleResult(dst=dst, workers=max(1, int(workers)))
    with destination_lock(dst):
        staging = staging_root(dst)
        shutil.rmtree(staging, ignore_errors=True)  # a killed run's unfinished episodes: redone below
        prepare_copy(src, dst, selector)
        pending = pending_episodes(src, dst)
        result.already_done = len(committed_episodes(dst)) if dst.exists() else 0
        if on_pending is not None:
            on_pending(len(pending), result.already_done)
        if (dst / INFO_PATH).exists():
            _record_settings(dst, settings)

        def committed(episode: StandardizedEpisode) -> None:
            _record_settings(dst, settings)
            result.written.append(episode.episode_index)
            result.kept_frames += episode.kept
            result.total_frames += episode.total
            if progress is not None:
                progress(episode)

        try:
            if result.workers == 1 or len(pending) <= 1:
                writer_kwargs = {"crf": crf}
                for k in pending:
                    committed(standardize_episode(src, dst, k, selector, vcodec=vcodec, writer_kwargs=writer_kwargs))
            else:
                _run_parallel(src, dst, staging, pending, selector, result.workers, vcodec,
                              {"crf": crf, "encoder_threads": 1}, settings, committed)
        finally:
            _compact_appended_metadata(dst, len(result.written))
            shutil.rmtree(staging, ignore_errors=True)
    result.seconds = time.perf_counter() - start
    return result


def _run_parallel(src: Path, dst: Path, staging: Path, pending: list[int], selector, workers: int, vcodec: str,
                  writer_kwargs: dict, settings: dict, committed: Callable[[StandardizedEpisode], None]) -> None:
    staging.mkdir(parents=True, exist_ok=True)
    # Episodes are appended in order: a slow episode holds back the ones after it, so only a
    # bounded number run ahead (this also bounds the staging disk space).
    lookahead = 2 * workers
    queue: deque = deque()
    upcoming = iter(pending)
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                               initializer=_worker_init, initargs=(os.getpid(),))
    try:
        def fill() -> None:
            while len(queue) < lookahead:
                k = next(upcoming, None)
                if k is None:
                    return
                staged = staging / f"episode-{k:06d}"
                queue.append((k, staged, pool.submit(_standardize_into_staging, str(src), str(staged), k,
                                                     selector, vcodec, writer_kwargs)))

        fill()
        while queue:
            k, staged, future = queue.popleft()
            episode = future.result()
            append_staged_episode(dst, staged, k, src=src, settings=settings)
            if k > 0:
                record_isr_meta(dst, src, k, episode.kept, episode.total, episode.info)
            committed(replace(episode, saved=None))
            fill()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _compact_appended_metadata(dst: Path, appended: int) -> None:
    """Merge the small meta/episodes files this run added, as the recorder's writer does on open."""
    if appended <= _COMPACT_AFTER_FILES or not (dst / "meta" / "episodes").exists():
        return
    files = sorted({row["_meta_file"] for row in committed_episodes(dst)},
                   key=lambda p: (int(p.parent.name.split("-")[1]), int(p.stem.split("-")[1])))
    tail = []
    for path in reversed(files):
        if pq.read_metadata(path).num_rows >= _COMPACT_AFTER_FILES:
            break
        tail.append(path)
    if len(tail) > _COMPACT_AFTER_FILES:
        compact_episode_metadata(dst, tail[::-1])


__all__ = [
    "DestinationError",
    "MissingFeatureError",
    "OfflineSelector",
    "PositionSource",
    "ResampleResult",
    "SourceDatasetError",
    "UnsupportedDatasetVersionError",
    "check_destination",
    "default_worker_count",
    "usable_cpus",
    "episode_timestamps",
    "isr_settings_from_config",
    "make_selector",
    "parse_feature_column",
    "parse_slice",
    "read_source_info",
    "resample_dataset",
    "resolve_position_source",
]
