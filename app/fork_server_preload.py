"""The start-up of the dataset workers' fork server (app.startup.dataset_worker_context), run by
importing this module in that server only: the process start-up, then lerobot's dataset stack,
so every worker forked from the server starts with them loaded.

The server ignores SIGTERM, as the copy worker does: systemd's stop signal reaches the whole
process group, and the process that started the server decides when its workers stop. The
server exits when that process does (multiprocessing closes its end of the server's pipe)."""

import signal

from app.datasets import lerobot_api
from app.startup import configure_process

signal.signal(signal.SIGTERM, signal.SIG_IGN)
configure_process(log_level=None)
lerobot_api.import_dataset_stack()
