"""Start-up of every process of the product: the CLI's commands, the recording daemon, the copy
worker, offline pool workers, benchmarks and the test suite.

Datasets live on local disk: never reach for the Hugging Face Hub, no per-save progress bars.
Third-party chatter (FFmpeg's per-stream statistics, torchcodec's fallback traceback, numba,
HF datasets) is not the operator's concern. Logs read ``time LEVEL logger: message``.
"""

from __future__ import annotations

import gc
import logging
import multiprocessing
import multiprocessing.context
import os

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
NOISY_LOGGERS = ("numba", "datasets", "urllib3", "huggingface_hub", "PIL", "fsspec", "libav", "lerobot.configs.video")
ENVIRONMENT = {
    "HF_HUB_OFFLINE": "1",
    "HF_DATASETS_DISABLE_PROGRESS_BARS": "1",
    "SVT_LOG": "1",  # SVT-AV1 prints its banner per encode; errors only
}


def configure_process(log_level: int | None = logging.INFO, *, media: bool = True) -> None:
    """Environment and quiet libraries; with ``log_level``, the root logger at that level (None
    leaves logging to the caller, e.g. a test runner). ``media=False``: the process encodes and
    reads no video (the simulated rig), so FFmpeg and torchcodec are not loaded only to quiet them."""
    for key, value in ENVIRONMENT.items():
        os.environ.setdefault(key, value)
    if log_level is not None:
        logging.basicConfig(level=log_level, format=LOG_FORMAT)
    for name in NOISY_LOGGERS:
        logging.getLogger(name).setLevel(logging.WARNING)
    if not media:
        return
    quiet_ffmpeg()
    from app.datasets.lerobot_api import quiet_torchcodec_warning

    quiet_torchcodec_warning()


def freeze_heap() -> None:
    """Moves everything alive now out of the cycle collector's sight, after one collection (so no
    garbage is frozen with it). For what a process keeps to its end (modules, torch, lerobot:
    ~400 000 objects), which a full collection would otherwise walk holding the interpreter lock
    (0.05-0.2 s); later collections scan only what is allocated after this."""
    gc.collect()
    gc.freeze()


# What a process that writes datasets runs, imported once by the dataset workers' fork server.
DATASET_WORKER_MODULES = ("lerobot.datasets.lerobot_dataset", "app.datasets.writer", "app.standardize.copy",
                          "app.standardize.executors", "app.standardize.worker")


def dataset_worker_context() -> multiprocessing.context.BaseContext:
    """The multiprocessing context of the processes that write datasets (offline pool workers, and the
    copy worker of a recording process that cannot fork it itself: Session.prepare). A fork server:
    one fresh process imports lerobot's dataset stack and the copy's modules (torch, HF datasets:
    about 5 s of CPU) once, and every worker is forked from it, so a pool of N workers imports once,
    not N times, and shares those pages. The server is started from this process's environment and
    sys.path and has no threads, so forking from it is safe; a worker's parent is the server, which
    ignores SIGTERM and exits when this process does (app/fork_server_preload.py)."""
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(["app.fork_server_preload"])
    return context


def quiet_ffmpeg() -> None:
    """libx264 prints per-stream statistics at INFO through FFmpeg's own logger on every close."""
    try:
        import av

        av.logging.set_level(av.logging.ERROR)
        av.logging.set_libav_level(av.logging.ERROR)
    except ImportError:
        pass
