"""`isr-teleop resample`: the ISR-standardized copy of any LeRobot v3.0 dataset on disk.

The copy has the guarantees of the one the recorder writes (it is written by the same code,
:func:`app.standardize.copy.standardize_episode`): every feature copied at the kept frames, images
from the same source frames, re-timed to ``frame_index / fps``, ``source_frame_index`` kept,
per-episode figures in ``meta/isr.json``.

Parallelism. LeRobot datasets are append-only in episode order, so episode k must be written as the
destination's k-th episode. With several workers, each worker process standardizes one episode into
its own one-episode *staging* dataset (beside the destination, same writer), and the parent appends
finished staging episodes in order (:mod:`app.datasets.editing`); the appended metadata row is the
commit point, so a kill is undone by repair and the next run continues from
:func:`app.standardize.copy.pending_episodes`. Staging datasets are never adopted after a kill: a
rerun deletes them and recomputes those episodes. (lerobot's own ``aggregate_datasets`` does not
fit: it creates a new dataset from complete sources in one pass, re-packs video files, and is not
resumable.) One worker runs in-process with the destination's own writer, no staging. The default
pool has one worker per two CPUs: a single copy already overlaps decoding with its encoder threads.
"""

from __future__ import annotations

import contextlib
import json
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
    StandardizedEpisode,
    pending_episodes,
    prepare_copy,
    read_isr_meta,
    record_isr_meta,
    standardize_episode,
)
from app.standardize.errors import DestinationError, SourceDatasetError, UnsupportedDatasetVersionError
from app.standardize.sources import OfflineSelector
from app.startup import configure_process

logger = logging.getLogger(__name__)


# Metadata files merged once a run appended more than this many (as the recorder's writer does).
_COMPACT_AFTER_FILES = 20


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
    configure_process(log_level=None)  # the workers' own logging stays as the pool left it


def _standardize_into_staging(src: str, staged: str, episode_index: int, selector, vcodec: str,
                              writer_kwargs: dict, video: str = "auto") -> StandardizedEpisode:
    shutil.rmtree(staged, ignore_errors=True)
    return standardize_episode(src, staged, episode_index, selector, vcodec=vcodec, writer_kwargs=writer_kwargs,
                               copy_as=0, video=video)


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
    video: str = "auto",
) -> ResampleResult:
    """Write (or complete) the standardized copy of `src` at `dst`.

    `video`: "auto" copies the kept frames' packets of episodes whose videos are all-intra (their codec
    is kept) and re-encodes the others with `vcodec` / `crf`; "reencode" re-encodes every episode.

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
                    committed(standardize_episode(src, dst, k, selector, vcodec=vcodec, writer_kwargs=writer_kwargs,
                                                  video=video))
            else:
                _run_parallel(src, dst, staging, pending, selector, result.workers, vcodec,
                              {"crf": crf, "encoder_threads": 1}, settings, committed, video)
        finally:
            _compact_appended_metadata(dst, len(result.written))
            shutil.rmtree(staging, ignore_errors=True)
    result.seconds = time.perf_counter() - start
    return result


def _run_parallel(src: Path, dst: Path, staging: Path, pending: list[int], selector, workers: int, vcodec: str,
                  writer_kwargs: dict, settings: dict, committed: Callable[[StandardizedEpisode], None],
                  video: str = "auto") -> None:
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
                                                     selector, vcodec, writer_kwargs, video)))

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
