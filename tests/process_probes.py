"""Targets for child processes whose import must not load anything a test asks about (this
module imports only the standard library)."""

from __future__ import annotations

import sys


def put_loaded_modules(queue, names: list[str]) -> None:
    """Puts which of ``names`` are already imported when the child starts running."""
    queue.put([name for name in names if name in sys.modules])
