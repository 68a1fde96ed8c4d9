"""The start-up of the dataset workers' fork server (app.startup.dataset_worker_context), run by
importing this module in that server only: the process start-up, then lerobot's dataset stack and
the workers' modules, so every worker forked from the server starts with them loaded.

The server ignores SIGTERM, as the copy worker does: systemd's stop signal reaches the whole
process group, and the process that started the server decides when its workers stop. The
server exits when that process does (multiprocessing closes its end of the server's pipe)."""

import importlib
import signal

from app.startup import DATASET_WORKER_MODULES, configure_process, freeze_heap

signal.signal(signal.SIGTERM, signal.SIG_IGN)
configure_process(log_level=None)
for name in DATASET_WORKER_MODULES:
    importlib.import_module(name)
# Frozen before any fork: a full collection in a worker neither walks this heap nor copies its pages,
# which the workers share with the server.
freeze_heap()
