"""`isr-teleop resample`: the ISR-standardized copy of any LeRobot v3.0 dataset on disk.

The copy has the guarantees of the one the recorder writes (it is written by the same code,
:func:`app.standardize.copy.standardize_episode`): every feature copied at the kept frames, images
from the same source frames, re-timed to ``frame_index / fps``, ``source_frame_index`` kept,
per-episode figures in ``meta/isr.json``.

Parallelism. LeRobot datasets are append-only in episode order, so episode k must be written as the
destination's k-th episode. With several workers, each worker standardizes one episode into its own
one-episode *staging* dataset (beside the destination, same writer), and this process appends
finished staging episodes in order (:mod:`app.datasets.editing`); the appended metadata row is the
commit point, so a kill is undone by repair and the next run continues from
:func:`app.standardize.copy.pending_episodes`. Staging datasets are never adopted after a kill: a
rerun deletes them and recomputes those episodes. (lerobot's own ``aggregate_datasets`` does not
fit: it creates a new dataset from complete sources in one pass, re-packs video files, and is not
resumable.) Where the workers run is an executor's business (:mod:`app.standardize.executors`): a
process pool on this machine, or Ray tasks on a local instance or a cluster that shares the
destination's storage; the per-episode code and the appending are the same for both. One pool
worker runs in-process with the destination's own writer, no staging. The default is one worker per
two CPUs: a single copy already overlaps decoding with its encoder threads.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import shutil
import statistics
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import pyarrow.parquet as pq

from app.datasets.editing import AppendError, append_episode
from app.datasets.features import SOURCE_FRAME_INDEX_KEY, isr_features, user_features
from app.datasets.layout import INFO_PATH, STATS_PATH, committed_episodes, describe_mismatch, read_info
from app.datasets.lerobot_api import SUPPORTED_CODEBASE_VERSION
from app.datasets.repair import compact_episode_metadata
from app.datasets.storage import atomic_write_json, fsync_dir
from app.standardize.copy import (
    ISR_META_PATH,
    VIDEO_CHOICES,
    StandardizedEpisode,
    pending_episodes,
    prepare_copy,
    read_isr_meta,
    record_isr_meta,
    standardize_episode,
)
from app.standardize.errors import (
    DestinationError,
    EpisodeFailedError,
    ExecutorUnavailableError,
    SourceDatasetError,
    UnsupportedDatasetVersionError,
)
from app.standardize.executors import (
    DEFAULT_RETRIES,
    EXECUTORS,
    EpisodeExecutor,
    ProcessPoolEpisodeExecutor,
    StagingJob,
    default_worker_count,
)
from app.standardize.sources import OfflineSelector

logger = logging.getLogger(__name__)


# Metadata files merged once a run appended more than this many (as the recorder's writer does).
_COMPACT_AFTER_FILES = 20
# Every append reads every meta/episodes file (a few ms each for their wide footers), and each
# append adds one: a long run merges them as it goes, into files of up to this many episodes, so
# their number stays about episodes / this instead of growing with every episode.
_ROWS_PER_META_FILE = 1000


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


def read_source_stats(src: Path) -> dict:
    """meta/stats.json of the dataset at `src` ({} when it has none or it is unreadable)."""
    try:
        return json.loads((Path(src) / STATS_PATH).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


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
        stored_flat, requested_flat = _flatten(stored), _flatten(settings)
        changed = sorted(k for k in set(stored_flat) | set(requested_flat)
                         if stored_flat.get(k) != requested_flat.get(k))
        differences = "; ".join(f"{k}: stored {stored_flat.get(k)!r}, requested {requested_flat.get(k)!r}"
                                for k in changed)
        raise DestinationError(
            f"destination {dst} was standardized with other settings ({differences}); rerun with the same "
            "options or use a new directory"
        )


def _flatten(settings: dict, prefix: str = "") -> dict:
    """{"params": {"d_target": 0.05}} -> {"params.d_target": 0.05}: differences name the leaf that differs."""
    out = {}
    for key, value in settings.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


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


# ── appending a finished staging episode ────────────────────────────────────────────────


def append_staged_episode(dst: Path, staged: Path, episode_index: int, *, src: Path, settings: dict) -> None:
    """Move the single episode of the staging copy `staged` to the end of `dst` as `episode_index`.

    The first episode: the staging copy (its meta/isr.json pointed at `src`) becomes `dst` by one
    rename. Later ones are appended by :func:`app.datasets.editing.append_episode`; the caller records
    the episode's figures in meta/isr.json.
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
    try:
        append_episode(dst, staged, episode_index)
    except AppendError as exc:
        raise DestinationError(str(exc)) from None


# ── choosing the executor ───────────────────────────────────────────────────────────────


def check_executor(name: str, address: str | None) -> None:
    """Raise ExecutorUnavailableError now, before any file is touched, if `name` cannot run here."""
    if name not in EXECUTORS:
        raise ExecutorUnavailableError(f"unknown executor {name!r}; choose one of {', '.join(EXECUTORS)}")
    if name == "pool":
        if address is not None:
            raise ExecutorUnavailableError("--address names a Ray cluster; it needs --executor ray")
        return
    from app.standardize.ray_executor import check_ray_available

    check_ray_available(address)


def open_executor(name: str, *, workers: int | None, address: str | None = None,
                  retries: int = 0) -> EpisodeExecutor:
    """The executor `name` ("pool" or "ray") with `workers` episodes at once (None: its default).

    `retries` is what Ray retries by itself: tasks whose worker or node died. Jobs that raised are
    resubmitted by :func:`_run_staged`, for every executor alike.
    """
    check_executor(name, address)
    if name == "pool":
        return ProcessPoolEpisodeExecutor(workers or default_worker_count())
    from app.standardize.ray_executor import RayEpisodeExecutor  # imports ray: only when asked for

    return RayEpisodeExecutor(workers=workers, address=address, crash_retries=retries)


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
    # Seconds this process spent appending each staging copy: appends are serial, so however many
    # workers there are, a run cannot go faster than one episode per typical append.
    append_seconds: list[float] = field(default_factory=list)

    @property
    def median_append_seconds(self) -> float:
        return float(statistics.median(self.append_seconds)) if self.append_seconds else math.nan

    @property
    def kept_ratio(self) -> float:
        return self.kept_frames / self.total_frames if self.total_frames else math.nan


def staging_root(dst: Path) -> Path:
    """Where workers write their one-episode datasets: beside dst, so moving files is a rename."""
    return dst.parent / f".{dst.name}.staging"


def resample_dataset(
    src: str | Path,
    dst: str | Path,
    selector: OfflineSelector,
    *,
    workers: int | None = 1,
    executor: str = "pool",
    address: str | None = None,
    retries: int | None = None,
    vcodec: str = "h264",
    crf: int | None = 23,
    progress: Callable[[StandardizedEpisode], None] | None = None,
    on_pending: Callable[[int, int], None] | None = None,
    video: str = "auto",
) -> ResampleResult:
    """Write (or complete) the standardized copy of `src` at `dst`.

    `executor` is where episodes are built: "pool" (processes on this machine; one worker runs
    in this process) or "ray" (Ray tasks; `address` None starts a local instance, "auto" or
    HOST:PORT joins a cluster). `workers` episodes are built at once (None: the executor's
    default). An episode whose build raised is tried again up to `retries` times (None:
    :data:`app.standardize.executors.DEFAULT_RETRIES`); one that fails for good raises
    EpisodeFailedError once the episodes before it are appended.

    `video`: "auto" copies the kept frames' packets of episodes whose videos are all-intra (their codec
    is kept) and re-encodes the others with `vcodec` / `crf`; "reencode" re-encodes every episode.

    `on_pending(pending, already_done)` is called once the work is known; `progress(result)`
    after each episode is committed, in episode order. An interrupted run (killed, failed or
    Ctrl-C) is continued by calling this again with the same settings.
    """
    src, dst = Path(src).resolve(), Path(dst).resolve()
    start = time.perf_counter()
    check_executor(executor, address)  # before anything is written: a missing Ray, an unreachable cluster
    retries = DEFAULT_RETRIES[executor] if retries is None else int(retries)
    if retries < 0:
        raise ValueError(f"retries must be >= 0, got {retries}")
    if video not in VIDEO_CHOICES:  # said once here, not as every episode's failure
        raise ValueError(f"video must be one of {', '.join(VIDEO_CHOICES)}, got {video!r}")
    src_info = read_source_info(src)
    settings = selector.settings()
    check_destination(src, dst, src_info, settings)
    result = ResampleResult(dst=dst, workers=max(1, int(workers or default_worker_count())))
    with destination_lock(dst):
        shutil.rmtree(staging_root(dst), ignore_errors=True)  # a killed run's unfinished episodes: redone below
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
            if executor == "pool" and (result.workers == 1 or len(pending) <= 1):
                _run_in_process(src, dst, pending, selector, retries, vcodec, {"crf": crf}, committed, video)
            elif pending:
                # A staging directory of this run's own: a task of a killed earlier run that is still
                # writing (a cluster notices a dead driver only after a while) cannot touch this run's.
                staging = staging_root(dst) / f"run-{uuid.uuid4().hex[:12]}"
                staging.mkdir(parents=True)
                fsync_dir(staging.parent)
                jobs = [StagingJob(str(src), str(staging / f"episode-{k:06d}"), k, selector, vcodec,
                                   {"crf": crf, "encoder_threads": 1}, video) for k in pending]
                with open_executor(executor, workers=workers, address=address, retries=retries) as running:
                    result.workers = running.workers
                    _run_staged(src, dst, jobs, running, retries, settings, committed, result)
        finally:
            if len(result.written) > _COMPACT_AFTER_FILES:
                _compact_appended_metadata(dst)
            shutil.rmtree(staging_root(dst), ignore_errors=True)
    result.seconds = time.perf_counter() - start
    return result


def _failure_message(src: Path, dst: Path, episode_index: int, attempts: int, reason: str) -> str:
    done = len(committed_episodes(dst)) if (dst / INFO_PATH).exists() else 0
    tries = "once" if attempts == 1 else f"{attempts} times"
    return (f"episode {episode_index} of {src} could not be standardized (failed {tries}; last: {reason}). "
            f"{dst} keeps its {done} finished episode(s); rerun the same command to continue from episode "
            f"{episode_index}")


def _episode_failed(src: Path, dst: Path, episode_index: int, attempts: int, reason: str,
                    cause: BaseException) -> EpisodeFailedError:
    error = EpisodeFailedError(_failure_message(src, dst, episode_index, attempts, reason),
                               episode_index=episode_index, attempts=attempts)
    error.__cause__ = cause
    return error


def _run_in_process(src: Path, dst: Path, pending: list[int], selector, retries: int, vcodec: str,
                    writer_kwargs: dict, committed: Callable[[StandardizedEpisode], None], video: str) -> None:
    """One worker: each episode written straight into `dst` by its own writer session, no staging."""
    for k in pending:
        for attempt in range(1, retries + 2):
            try:
                episode = standardize_episode(src, dst, k, selector, vcodec=vcodec, writer_kwargs=writer_kwargs,
                                              video=video)
                break
            except Exception as exc:  # noqa: BLE001 - reported as this episode's failure, with its cause
                reason = f"{type(exc).__name__}: {exc}"
                if attempt > retries:
                    raise _episode_failed(src, dst, k, attempt, reason, exc) from exc
                logger.warning("episode %d failed (%s); retrying (attempt %d of %d)", k, reason, attempt + 1,
                               retries + 1)
                prepare_copy(src, dst, selector)  # undo what the failed attempt left
        committed(episode)


def _run_staged(src: Path, dst: Path, jobs: list[StagingJob], executor: EpisodeExecutor, retries: int,
                settings: dict, committed: Callable[[StandardizedEpisode], None], result: ResampleResult) -> None:
    """Build `jobs` on `executor` and append each finished one in episode order.

    Episodes are appended in order: a slow episode holds back the ones after it, so only a
    bounded number run or wait ahead of the next one to append (this also bounds the staging disk
    space). A job that raised is resubmitted up to `retries` times (crashes are the executor's to
    retry); when one fails for good, the episodes before it are still appended, then the run stops
    with an EpisodeFailedError naming it.
    """
    lookahead = 2 * executor.workers
    upcoming = iter(jobs)
    in_flight = 0
    finished: dict[int, StandardizedEpisode] = {}
    attempts: dict[int, int] = {}
    failed: dict[int, tuple[str, BaseException]] = {}  # episode -> (reason, error), failed for good

    def fill() -> None:
        nonlocal in_flight
        while not failed and in_flight < executor.max_in_flight and in_flight + len(finished) < lookahead:
            job = next(upcoming, None)
            if job is None:
                return
            attempts[job.episode_index] = 1
            executor.submit(job)
            in_flight += 1

    fill()
    for job in jobs:
        k = job.episode_index
        while k not in finished:
            if k in failed:
                reason, error = failed[k]
                raise _episode_failed(src, dst, k, attempts[k], reason, error) from error
            done_job, outcome = executor.next_finished()
            in_flight -= 1
            done_k = done_job.episode_index
            if not isinstance(outcome, BaseException):
                finished[done_k] = outcome
                continue
            reason = executor.describe_error(outcome)
            if attempts[done_k] <= retries and executor.may_retry(outcome):
                attempts[done_k] += 1
                logger.warning("episode %d failed (%s); retrying (attempt %d of %d)", done_k, reason,
                               attempts[done_k], retries + 1)
                executor.submit(done_job)
                in_flight += 1
            else:
                failed[done_k] = (reason, outcome)  # the episodes before it are still appended
        episode = finished.pop(k)
        appending = time.perf_counter()
        append_staged_episode(dst, Path(job.staged), k, src=src, settings=settings)
        if k > 0:
            record_isr_meta(dst, src, k, episode.kept, episode.total, episode.info)
        if (len(result.written) + 1) % _COMPACT_AFTER_FILES == 0:
            _compact_appended_metadata(dst)
        result.append_seconds.append(time.perf_counter() - appending)
        committed(replace(episode, saved=None))
        fill()


def _compact_appended_metadata(dst: Path) -> None:
    """Merge the trailing meta/episodes files (into files of up to :data:`_ROWS_PER_META_FILE`
    episodes) once there are more than :data:`_COMPACT_AFTER_FILES` of them."""
    if not (dst / "meta" / "episodes").exists():
        return
    files = sorted({row["_meta_file"] for row in committed_episodes(dst)},
                   key=lambda p: (int(p.parent.name.split("-")[1]), int(p.stem.split("-")[1])))
    tail, rows = [], 0
    for path in reversed(files):
        rows += pq.read_metadata(path).num_rows
        if rows > _ROWS_PER_META_FILE:
            break
        tail.append(path)
    if len(tail) > _COMPACT_AFTER_FILES:
        compact_episode_metadata(dst, tail[::-1])
