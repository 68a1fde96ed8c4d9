"""Where `isr-teleop resample` builds its episodes: a local process pool or tasks on Ray.

Every executor runs the same per-episode function, :func:`build_staging_episode`: one source
episode standardized into its own one-episode *staging* dataset. The executor only decides where
that runs; the caller (:mod:`app.standardize.resample`) submits jobs, takes finished ones as they
come and appends them to the destination in episode order. An executor never touches the
destination, so whatever happens to it (a crash, a cancelled task, a lost node) costs at most
work not yet appended.

:class:`ProcessPoolEpisodeExecutor` is a pool of worker processes on this machine;
``RayEpisodeExecutor`` (:mod:`app.standardize.ray_executor`, imported only when asked for, as is
``ray``) runs each job as a Ray task on a local instance or a cluster.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import os
import shutil
import signal
import socket
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path

from app.datasets.layout import INFO_PATH
from app.standardize.copy import StandardizedEpisode, standardize_episode
from app.standardize.errors import StagingNotSharedError
from app.startup import configure_process, dataset_worker_context

logger = logging.getLogger(__name__)

EXECUTORS = ("pool", "ray")

# Attempts after a failed one, per episode, when --retries is not given. On a cluster a task
# fails mostly because its node went away, and a retry elsewhere succeeds; on this machine a
# failure is the data's or the disk's, and repeating it only delays the message.
DEFAULT_RETRIES = {"pool": 0, "ray": 2}


# ── the per-episode job ─────────────────────────────────────────────────────────────────


@dataclass(frozen=True)
class StagingJob:
    """Standardize source episode `episode_index` of `src` into the one-episode dataset `staged`.

    Everything a worker needs travels in the job (pickled to a pool process or a Ray task):
    paths as strings, the picklable selector, the video settings.
    """

    src: str
    staged: str
    episode_index: int
    selector: object  # app.standardize.sources.OfflineSelector, or any picklable Selector
    vcodec: str
    writer_kwargs: dict = field(default_factory=dict)
    video: str = "auto"  # "auto": the kept frames' packets copied where the source is all-intra; "reencode"


def check_storage_visible(job: StagingJob) -> None:
    """Fail with a clear message when this worker does not see the driver's files.

    The driver creates the staging directory before it submits any job, so a worker on a machine
    that does not share that file system at the same path finds it missing.
    """
    staging_dir = Path(job.staged).parent
    for what, path in (("staging directory", staging_dir), ("source dataset", Path(job.src) / INFO_PATH)):
        if not path.exists():
            raise StagingNotSharedError(
                f"episode {job.episode_index}: the {what} {path} does not exist on worker host {socket.gethostname()}; "
                "every worker must see the source and the destination's directory at the same paths (shared storage)"
            )


def build_staging_episode(job: StagingJob) -> StandardizedEpisode:
    """The per-episode work of every executor: a fresh one-episode staging copy of `job`."""
    check_storage_visible(job)
    shutil.rmtree(job.staged, ignore_errors=True)  # what a failed or killed earlier attempt left
    return standardize_episode(job.src, job.staged, job.episode_index, job.selector, vcodec=job.vcodec,
                               writer_kwargs=job.writer_kwargs, copy_as=0, video=job.video)


# ── the executor interface ──────────────────────────────────────────────────────────────


class EpisodeExecutor(ABC):
    """Runs :func:`build_staging_episode` for submitted jobs and hands back each one that ends.

    `workers` episodes are built at once; `max_in_flight` jobs may be submitted and not yet
    taken back. Use as a context manager: leaving it with an exception (Ctrl-C included) cancels
    what is still running.
    """

    name: str = ""
    workers: int = 1

    @property
    def max_in_flight(self) -> int:
        return self.workers

    @abstractmethod
    def submit(self, job: StagingJob) -> None:
        """Start `job` (or queue it until a worker is free)."""

    @abstractmethod
    def next_finished(self) -> tuple[StagingJob, StandardizedEpisode | BaseException]:
        """Block until a submitted job ends; return it with its result or the exception it ended with."""

    @abstractmethod
    def may_retry(self, error: BaseException) -> bool:
        """Whether resubmitting the job that ended with `error` can help (not already retried, pool alive)."""

    @abstractmethod
    def close(self, *, cancel: bool) -> None:
        """Release the workers; with `cancel`, stop the jobs still running first."""

    def describe_error(self, error: BaseException) -> str:
        """One line for the operator: the exception type and message, not a remote traceback."""
        return f"{type(error).__name__}: {error}"

    def __enter__(self) -> EpisodeExecutor:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(cancel=exc_type is not None)


# ── a process pool on this machine ──────────────────────────────────────────────────────


def usable_cpus() -> int:
    """Processes the machine can run at once (CPU affinity, not the host's core count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


# One episode being copied keeps about 1.4 cores busy (decoding in the caller's thread, one
# encoder thread per camera), measured with benchmarks/bench_offline.py: on 2 cores a second
# worker gained nothing and cost 15 % more CPU, so the pool gets one worker per two CPUs, and a
# Ray task asks for two CPUs.
CPUS_PER_WORKER = 2


def default_worker_count() -> int:
    return max(1, usable_cpus() // CPUS_PER_WORKER)


def _set_parent_death_signal() -> None:
    """Linux: a pool worker dies with the parent, so a killed run leaves no writer behind."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _pool_worker_init(run_pid: int) -> None:
    # The fork server ignores SIGTERM (app/fork_server_preload.py); a pool worker is ended by it, as
    # the pool does when it breaks.
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    # The worker's parent is the fork server, which exits when the run does: then the signal fires.
    _set_parent_death_signal()
    try:
        os.kill(run_pid, 0)
    except ProcessLookupError:  # the run died before the signal was armed
        os._exit(1)
    configure_process(log_level=None)  # the workers' own logging stays as the pool left it


class ProcessPoolEpisodeExecutor(EpisodeExecutor):
    """`workers` processes on this machine (forked from the dataset workers' fork server), each
    building one episode at a time."""

    name = "pool"

    def __init__(self, workers: int) -> None:
        self.workers = max(1, int(workers))
        self._pool = cf.ProcessPoolExecutor(max_workers=self.workers, mp_context=dataset_worker_context(),
                                            initializer=_pool_worker_init, initargs=(os.getpid(),))
        self._running: dict[cf.Future, StagingJob] = {}

    @property
    def max_in_flight(self) -> int:
        # One queued job per worker, so a worker that finishes starts its next episode at once.
        return 2 * self.workers

    def submit(self, job: StagingJob) -> None:
        self._running[self._pool.submit(build_staging_episode, job)] = job

    def next_finished(self) -> tuple[StagingJob, StandardizedEpisode | BaseException]:
        done, _ = cf.wait(self._running, return_when=cf.FIRST_COMPLETED)
        future = next(iter(done))
        job = self._running.pop(future)
        error = future.exception()
        return job, error if error is not None else future.result()

    def may_retry(self, error: BaseException) -> bool:
        return not isinstance(error, cf.process.BrokenProcessPool)  # a dead worker took the pool with it

    def describe_error(self, error: BaseException) -> str:
        if isinstance(error, cf.process.BrokenProcessPool):
            return "a worker process died (killed, or out of memory) while the episode was being built"
        return super().describe_error(error)

    def close(self, *, cancel: bool) -> None:
        self._pool.shutdown(wait=True, cancel_futures=cancel)
        self._running.clear()
