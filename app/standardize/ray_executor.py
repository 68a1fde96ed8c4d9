"""`isr-teleop resample --executor ray`: each episode's staging copy built by a Ray task.

The task runs :func:`app.standardize.executors.build_staging_episode`, as a pool worker does, and
writes its one-episode dataset into the staging directory beside the destination: a cluster's
workers must share that storage with this process (the driver), which appends the finished copies
in episode order. Ray retries a task whose worker or node died (``max_retries``); a task that
raised comes back to the driver, which resubmits it. Ctrl-C cancels the running tasks.

Without an address a new local instance is started, sized to this machine: as many logical CPUs
as the machine has (or as `workers` tasks need, if more are asked for, as the pool starts as many
processes as it is asked for), an object store just large enough for the per-episode results, no
dashboard. "auto" joins the cluster this machine belongs to; HOST:PORT (or ray://HOST:PORT, with
``ray[client]``) a given one.

This is the only module that imports ``ray``, and only when an executor is made.
"""

from __future__ import annotations

import logging
import os
import socket

from app.standardize.errors import ExecutorUnavailableError
from app.standardize.executors import (
    CPUS_PER_WORKER,
    EpisodeExecutor,
    StagingJob,
    build_staging_episode,
    usable_cpus,
)
from app.startup import configure_process

logger = logging.getLogger(__name__)

INSTALL_HINT = "pip install 'isr-teleop[cluster]'"
TASK_NAME_PREFIX = "isr-resample episode "

# A task returns a few kB (kept indices and figures); everything else goes through the shared
# storage. Ray's default would reserve 30 % of the machine's memory in /dev/shm.
LOCAL_OBJECT_STORE_BYTES = 128 * 2**20

# How long ray.wait blocks at a time: Ctrl-C is seen between two waits.
_WAIT_S = 0.5

# How long a TCP connection to the cluster's address may take before it counts as unreachable
# (ray.init itself retries for minutes).
CONNECT_TIMEOUT_S = 10.0

# Cancelled tasks are waited for this long, so their workers stop writing before the staging
# directory is removed.
_CANCEL_WAIT_S = 10.0


def import_ray():
    try:
        import ray
    except ImportError as exc:
        raise ExecutorUnavailableError(
            f"--executor ray needs Ray, which is not installed here ({exc}); install it with {INSTALL_HINT}"
        ) from None
    return ray


def parse_address(address: str) -> tuple[str, int]:
    """'10.0.0.5:6379' or 'ray://head:10001' -> (host, port); ExecutorUnavailableError if malformed."""
    rest = address[len("ray://"):] if address.startswith("ray://") else address
    host, sep, port = rest.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ExecutorUnavailableError(
            f"--address {address!r}: give 'auto' (the cluster this machine belongs to), HOST:PORT of the head "
            "node (e.g. 10.0.0.5:6379) or ray://HOST:PORT (Ray Client)"
        )
    return host.strip("[]"), int(port)


def check_reachable(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    host, port = parse_address(address)
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as exc:
        reason = "timed out" if isinstance(exc, TimeoutError) else (exc.strerror or str(exc))
        raise ExecutorUnavailableError(
            f"cannot reach the Ray cluster at {address}: {reason}. Is the head node running (ray start --head) "
            "and its port open from this machine?"
        ) from None


def check_ray_available(address: str | None) -> None:
    """Ray importable, and a given cluster address answering, before anything is written."""
    import_ray()
    if address not in (None, "auto", "local"):
        check_reachable(address)


def _standardize_on_worker(job: StagingJob):
    """A Ray task: a cluster worker is a fresh process, set up as every process of the product."""
    configure_process(log_level=None)
    return build_staging_episode(job)


class RayEpisodeExecutor(EpisodeExecutor):
    """Each job a Ray task asking for :data:`CPUS_PER_WORKER` CPUs; `workers` tasks at once.

    Uses the Ray connection of this process if there is one (a caller's own ``ray.init``),
    else connects to `address` or starts a local instance, which it shuts down at close.
    """

    name = "ray"

    def __init__(self, *, workers: int | None = None, address: str | None = None, crash_retries: int = 0) -> None:
        self._ray = ray = import_ray()
        self._owns_connection = not ray.is_initialized()
        if self._owns_connection:
            self._connect(address, workers)
        try:
            self.cpus_per_task = self._cpus_per_task()
            cluster_cpus = int(ray.cluster_resources().get("CPU", 0))
        except BaseException:
            if self._owns_connection:
                ray.shutdown()
            raise
        self.workers = max(1, int(workers) if workers else cluster_cpus // self.cpus_per_task)
        self._task = ray.remote(_standardize_on_worker)
        self._task_options = {"num_cpus": self.cpus_per_task, "max_retries": int(crash_retries),
                              "retry_exceptions": False}
        self._running: dict = {}  # ObjectRef -> StagingJob
        logger.info("Ray: %d CPU(s) in the cluster, %d task(s) of %d CPU(s) at once", cluster_cpus, self.workers,
                    self.cpus_per_task)

    def _connect(self, address: str | None, workers: int | None) -> None:
        ray = self._ray
        # No usage reports from a product run (set RAY_USAGE_STATS_ENABLED=1 to allow them).
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        try:
            if address in (None, "local"):
                ray.init(address="local", num_cpus=max(usable_cpus(), (workers or 0) * CPUS_PER_WORKER),
                         object_store_memory=LOCAL_OBJECT_STORE_BYTES, include_dashboard=False,
                         logging_level=logging.WARNING)
            else:
                ray.init(address=address, logging_level=logging.WARNING)
        except Exception as exc:  # noqa: BLE001 - whatever Ray says, in one line
            where = ("start a local Ray instance" if address in (None, "local")
                     else f"connect to the Ray cluster at {address}")
            raise ExecutorUnavailableError(f"could not {where}: {exc}") from None

    def _cpus_per_task(self) -> int:
        """Two CPUs per episode, or the largest node's CPUs where no node has two (else nothing runs)."""
        largest = max((node["Resources"].get("CPU", 0) for node in self._ray.nodes() if node.get("Alive")), default=0)
        if largest <= 0 or largest >= CPUS_PER_WORKER:  # no CPU yet: an autoscaler adds nodes for the demand
            return CPUS_PER_WORKER
        return max(1, int(largest))

    def submit(self, job: StagingJob) -> None:
        # The name is the worker's process title and the task's name in Ray's dashboard.
        ref = self._task.options(name=f"{TASK_NAME_PREFIX}{job.episode_index}", **self._task_options).remote(job)
        self._running[ref] = job

    def next_finished(self):
        ray = self._ray
        pending = list(self._running)
        ready: list = []
        while not ready:
            ready, _ = ray.wait(pending, num_returns=1, timeout=_WAIT_S)
        ref = ready[0]
        job = self._running.pop(ref)
        try:
            return job, ray.get(ref)
        except Exception as exc:  # noqa: BLE001 - the task's outcome, judged by the caller
            return job, exc

    def may_retry(self, error: BaseException) -> bool:
        # The task raised: worth another try. A dead worker or node was retried by Ray already.
        return isinstance(error, self._ray.exceptions.RayTaskError)

    def describe_error(self, error: BaseException) -> str:
        cause = getattr(error, "cause", None)
        if isinstance(error, self._ray.exceptions.RayTaskError) and cause is not None:
            return f"{type(cause).__name__}: {cause}"
        first_line = str(error).strip().splitlines()[0] if str(error).strip() else ""
        return f"{type(error).__name__}: {first_line}"

    def close(self, *, cancel: bool) -> None:
        ray = self._ray
        running = list(self._running)
        self._running.clear()
        if cancel and running:
            for ref in running:
                try:
                    ray.cancel(ref, force=True)  # kills the worker: a video encoder does not stop otherwise
                except Exception as exc:  # noqa: BLE001 - e.g. the instance is already gone
                    logger.debug("cancelling a task: %s", exc)
            try:
                ray.wait(running, num_returns=len(running), timeout=_CANCEL_WAIT_S)
            except Exception as exc:  # noqa: BLE001
                logger.debug("waiting for cancelled tasks: %s", exc)
        if self._owns_connection:
            ray.shutdown()  # a local instance stops; a cluster stays up, only this driver leaves
