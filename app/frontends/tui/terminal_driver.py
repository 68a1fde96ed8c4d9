"""The operator's terminal: Textual's Linux driver, with the emergency-stop key taken where it is read.

Textual reads the terminal on a thread of its own and hands each key to the event loop, which also
lays out and draws the screen. The screen runs at a lower CPU priority than the recording (below),
so on a busy 2-core machine a key can wait tens of milliseconds for that loop. The e-stop cannot:
this driver sends it from the input thread the moment the key is parsed, and keeps that one thread
at the process's starting priority while every other thread of the screen is lowered. The key is
not passed on, so the stop is sent once.

The two methods overridden (``run_input_thread``, ``process_message``) are the one place the product
relies on Textual's driver; `tests/test_tui_process.py` drives the real driver in a pseudo-terminal,
so a Textual release that changes them fails there.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
from typing import Protocol

from textual import events
from textual.drivers.linux_driver import LinuxDriver

# The screen runs at a lower CPU priority than anything of the recording: its redraws take a quarter
# of a core, and on a 2-core machine the daemon's ordinary threads (the encoders, the control socket)
# would otherwise wait for them while holding the interpreter lock the control tick needs. (SCHED_IDLE
# was measured too: it starves the drawing thread while it holds the lock the input thread needs.)
# The preview process goes lower still.
UI_NICENESS = 10
# The input thread takes the interpreter lock from the drawing thread within this, not Python's 5 ms.
INPUT_SWITCH_INTERVAL_S = 0.001


class EstopTarget(Protocol):
    """What the driver needs of the app: whether a key is the e-stop now, and a thread-safe send."""

    def is_estop_key(self, key: str) -> bool: ...

    def send_estop(self) -> None: ...


class OperatorTerminalDriver(LinuxDriver):
    """Textual's terminal driver with the e-stop key sent from the input thread (see the module)."""

    def run_input_thread(self) -> None:
        sys.setswitchinterval(INPUT_SWITCH_INTERVAL_S)
        me = threading.get_native_id()
        for tid in thread_ids():
            if tid != me:
                lower_thread(tid)
        super().run_input_thread()

    def process_message(self, message) -> None:
        app: EstopTarget = self._app
        if isinstance(message, events.Key) and app.is_estop_key(message.key):
            app.send_estop()
            return
        super().process_message(message)


def thread_ids() -> list[int]:
    """The native ids of this process's threads."""
    return [int(entry) for entry in os.listdir("/proc/self/task")]


def lower_thread(tid: int) -> None:
    """Raises one thread's niceness by UI_NICENESS (which needs no privilege). Linux keeps a niceness
    per thread and a new thread inherits its creator's, so the threads the screen starts later (from
    its lowered main thread) are lowered too."""
    with contextlib.suppress(OSError):  # the thread may have ended since the listing
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + UI_NICENESS))
