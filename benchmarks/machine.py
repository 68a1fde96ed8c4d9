"""What machine a benchmark ran on (shared by the benchmark scripts)."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path


def cpu_model() -> str:
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith(("model name", "hardware", "cpu model")):
                return line.split(":", 1)[1].strip()
    return "unknown"


def usable_cores() -> int:
    """Cores this process may run on (affinity), which is what a benchmark competes for."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 0
