"""Test-suite wide settings: the product's process start-up (datasets never reach for the Hub,
FFmpeg and torchcodec stay quiet); pytest keeps its own logging.

`make test` runs the suite on one pytest worker per core (pytest-xdist, `--dist loadgroup`), with
two kinds of tests:

- Real-time tests (every module not marked ``batch``) run a control loop, its devices or the
  sim-rig against the clock. They run one after the other, on one worker: two of them side by
  side on two cores starve each other's devices past their timeouts.
- ``batch`` tests (CPU-bound work with no clock to keep: offline resampling, Ray, dataset building
  and repair) run on the other workers, a module on one worker (its module-scoped recordings are
  built once), at a higher niceness, so the real-time test beside them gets the CPU first. Lowering
  the niceness back after a test needs CAP_SYS_NICE or RLIMIT_NICE; without it they keep the default.
"""

import fcntl
import functools
import os
import resource
import shutil
from pathlib import Path

from app.startup import configure_process

configure_process(log_level=None)

import pytest  # noqa: E402

BATCH_NICENESS = 10
REAL_TIME_GROUP = "real-time"
# Order only, never correctness: the longest first, so the workers finish together.
LONGEST_MODULES = (
    "test_crash_recovery.py", "test_bench_record_smoke.py", "test_daemon.py", "test_tui.py", "test_sim_rig_faults.py",
    "test_recording_e2e.py", "test_tui_process.py", "test_replay.py",  # real-time
    "test_ray_resample.py", "test_offline_resample.py", "test_dataset_crash.py", "test_report.py",
    "test_datasets.py",  # batch
)


def pytest_collection_modifyitems(items):
    """The real-time tests first, then the batch modules; each item in its xdist group."""
    rank = {name: i for i, name in enumerate(LONGEST_MODULES)}

    def is_batch(item) -> bool:
        return item.get_closest_marker("batch") is not None

    items.sort(key=lambda item: (is_batch(item), rank.get(item.path.name, len(rank))))  # stable otherwise
    for item in items:
        item.add_marker(pytest.mark.xdist_group(item.path.name if is_batch(item) else REAL_TIME_GROUP))


@functools.cache  # a worker's rights do not change during a run
def _can_lower_niceness_to(niceness: int) -> bool:
    with open("/proc/self/status") as f:
        effective = next((int(line.split()[1], 16) for line in f if line.startswith("CapEff:")), 0)
    cap_sys_nice = 23
    if effective >> cap_sys_nice & 1:
        return True
    soft_limit = resource.getrlimit(resource.RLIMIT_NICE)[0]  # the floor is 20 - limit
    return soft_limit == resource.RLIM_INFINITY or 20 - soft_limit <= niceness


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """A batch test's set-up (module fixtures too), call and teardown at BATCH_NICENESS. Linux keeps a
    niceness per thread: this is pytest's thread, and what it starts inherits it."""
    base = os.getpriority(os.PRIO_PROCESS, 0)
    lowered = item.get_closest_marker("batch") is not None and base < 19 and _can_lower_niceness_to(base)
    if lowered:
        os.setpriority(os.PRIO_PROCESS, 0, min(19, base + BATCH_NICENESS))
    try:
        yield
    finally:
        if lowered:
            os.setpriority(os.PRIO_PROCESS, 0, base)


def _shared_between_workers(tmp_path_factory, name: str) -> Path:
    """A directory all pytest workers of this run share (the run's own when it has no workers)."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # the run's directory, above each worker's own
    return base / name


@pytest.fixture(scope="session")
def synthetic_recording(tmp_path_factory):
    """Three episodes (steady, hesitant, hurried) shaped like the simulated rig's, with the recorder's
    standardized copy: ``{dir}/raw`` and ``{dir}/isr``. Built once per test run, by the first worker
    that needs it; read-only for every test."""
    from synthetic_datasets import build_synthetic_recording

    shared = _shared_between_workers(tmp_path_factory, "synthetic-recording")
    shared.mkdir(parents=True, exist_ok=True)
    dataset_dir, built = shared / "sim", shared / "built"
    with open(shared / "lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # the others wait here while the first one builds
        if not built.exists():
            shutil.rmtree(dataset_dir, ignore_errors=True)  # what a worker that failed building left
            build_synthetic_recording(dataset_dir)
            built.touch()
    return dataset_dir
