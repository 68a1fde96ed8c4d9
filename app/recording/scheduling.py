"""CPU scheduling of the recording process's time-critical threads, and a report of what it got.

The control tick and the device I/O threads (leader poll, CAN receive, camera capture) are short
and periodic; everything else in the process (the dataset writer's encoder, the control socket)
may wait. Linux schedules threads individually, so the critical ones ask for SCHED_FIFO at the
configured priority; where that is not permitted (no CAP_SYS_NICE, RLIMIT_RTPRIO 0) they ask for
a negative niceness instead, and where that is refused too they keep the default. Children (the
standardized-copy worker) are unaffected: policies are set per thread, after they are spawned.

Most desktop kernels share the CPU between sessions before threads (autogroup scheduling): there a
niceness counts only against the threads of the same session, and a TUI or a desktop application in
another session takes as much CPU as the whole recording process, whatever its niceness. The daemon
therefore also asks for a niceness for its session (``schedule_session``), where it leads one.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ThreadScheduling:
    name: str
    native_id: int
    policy: str  # "SCHED_FIFO" | "SCHED_OTHER"
    priority: int  # SCHED_FIFO priority, 0 for SCHED_OTHER
    nice: int | None
    note: str = ""


@dataclass(frozen=True)
class SessionScheduling:
    """The niceness of this process's session (its autogroup) and, where it differs from what was
    asked for, why."""

    requested: int
    nice: int | None  # None: the kernel does not schedule by session
    note: str = ""

    def describe(self) -> str:
        if self.nice is None:
            return f"session: {self.note}"
        return f"session nice {self.nice}" + (f" ({self.note})" if self.note else "")


@dataclass
class SchedulingReport:
    """What the process asked for and what each critical thread, and its session, got."""

    requested_priority: int
    requested_nice: int
    threads: list[ThreadScheduling] = field(default_factory=list)
    session: SessionScheduling | None = None

    def summary(self) -> str:
        kinds = (sorted({self._describe(t) for t in self.threads}) if self.threads
                 else ["default scheduling (no critical thread registered)"])
        if self.session is not None:
            kinds.append(self.session.describe())
        return "; ".join(kinds)

    @staticmethod
    def _describe(t: ThreadScheduling) -> str:
        if t.policy == "SCHED_FIFO":
            return f"SCHED_FIFO priority {t.priority}"
        text = f"SCHED_OTHER nice {t.nice}"
        return f"{text} ({t.note})" if t.note else text

    def to_wire(self) -> dict:
        return {
            "summary": self.summary(),
            "requested": {"realtime_priority": self.requested_priority, "nice": self.requested_nice},
            "threads": [vars(t) for t in self.threads],
            "session": None if self.session is None else vars(self.session),
        }


def _thread_nice(native_id: int) -> int | None:
    try:
        return os.getpriority(os.PRIO_PROCESS, native_id)
    except OSError:
        return None


def schedule_thread(name: str, native_id: int, *, realtime_priority: int, nice: int) -> ThreadScheduling:
    """SCHED_FIFO at ``realtime_priority`` (0: do not ask), else niceness ``nice``, else unchanged."""
    reasons = []
    if realtime_priority > 0:
        try:
            os.sched_setscheduler(native_id, os.SCHED_FIFO, os.sched_param(realtime_priority))
            return ThreadScheduling(name, native_id, "SCHED_FIFO", realtime_priority, _thread_nice(native_id))
        except PermissionError:
            reasons.append("SCHED_FIFO not permitted")
        except OSError as exc:
            reasons.append(f"SCHED_FIFO failed: {exc.strerror or exc}")
    current = _thread_nice(native_id)
    if current is not None and nice < current:
        try:
            os.setpriority(os.PRIO_PROCESS, native_id, nice)
            current = nice
        except PermissionError:
            reasons.append(f"nice {nice} not permitted")
        except OSError as exc:
            reasons.append(f"nice {nice} failed: {exc.strerror or exc}")
    return ThreadScheduling(name, native_id, "SCHED_OTHER", 0, current, "; ".join(reasons))


def schedule_threads(threads: dict[str, int], *, realtime_priority: int, nice: int,
                     report: SchedulingReport | None = None) -> SchedulingReport:
    """Applies the policy to each ``name -> native thread id``; replaces earlier entries of a name."""
    report = report or SchedulingReport(realtime_priority, nice)
    for name, native_id in threads.items():
        if native_id is None:
            continue
        entry = schedule_thread(name, native_id, realtime_priority=realtime_priority, nice=nice)
        report.threads = [t for t in report.threads if t.name != name] + [entry]
        if entry.note:
            log.warning("thread %s: %s", name, entry.note)
    return report


AUTOGROUP_ENABLED_PATH = Path("/proc/sys/kernel/sched_autogroup_enabled")
AUTOGROUP_PATH = Path("/proc/self/autogroup")


class _NoAutogroup(Exception):
    """The process is in the kernel's default group, not in a session's own: the kernel then shows an
    empty /proc/self/autogroup (as in a container whose processes never started a session)."""


def _autogroup_nice(autogroup: Path) -> int:
    fields = autogroup.read_text().split()  # "/autogroup-45 nice 0"
    if not fields:
        raise _NoAutogroup
    return int(fields[-1])


def schedule_session(nice: int, *, leads_session: bool | None = None, autogroup: Path = AUTOGROUP_PATH,
                     enabled: Path = AUTOGROUP_ENABLED_PATH,
                     wait: Callable[[float], None] = time.sleep) -> SessionScheduling:
    """Asks for niceness ``nice`` (0: none) for this process's session, where the kernel schedules by
    session and this process leads its own: a shell's session (the daemon started from a terminal)
    is the shell's and its other jobs' too, and is left alone. A negative niceness needs the same
    permission as a thread's (CAP_SYS_NICE or RLIMIT_NICE)."""
    try:
        current = _autogroup_nice(autogroup)
        scheduled_by_session = enabled.read_text().strip() == "1"
    except _NoAutogroup:
        return SessionScheduling(nice, None, "this process is in the kernel's default group, not a session's own")
    except (OSError, ValueError):
        return SessionScheduling(nice, None, "the kernel does not schedule by session")
    if not scheduled_by_session:
        return SessionScheduling(nice, None, "scheduling by session (autogroup) is off")
    if nice == 0 or nice == current:
        return SessionScheduling(nice, current)
    if leads_session is None:
        leads_session = os.getsid(0) == os.getpid()
    if not leads_session:
        return SessionScheduling(nice, current, f"nice {nice} not asked: the session is its starter's")
    refusal = _ask_autogroup_nice(autogroup, nice)
    if isinstance(refusal, BlockingIOError):  # without CAP_SYS_ADMIN the kernel takes one change a second
        wait(1.1)
        refusal = _ask_autogroup_nice(autogroup, nice)
    if refusal is None:
        return SessionScheduling(nice, _autogroup_nice(autogroup))
    reason = "not permitted" if isinstance(refusal, PermissionError) else f"failed: {refusal.strerror or refusal}"
    return SessionScheduling(nice, current, f"nice {nice} {reason}")


def _ask_autogroup_nice(autogroup: Path, nice: int) -> OSError | None:
    try:
        autogroup.write_text(str(nice))
    except OSError as exc:
        return exc
    return None
