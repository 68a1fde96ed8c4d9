"""CPU scheduling of the recording process's time-critical threads, and a report of what it got.

The control tick and the device I/O threads (leader poll, CAN receive, camera capture) are short
and periodic; everything else in the process (the dataset writer's encoder, the control socket)
may wait. Linux schedules threads individually, so the critical ones ask for SCHED_FIFO at the
configured priority; where that is not permitted (no CAP_SYS_NICE, RLIMIT_RTPRIO 0) they ask for
a negative niceness instead, and where that is refused too they keep the default. Children (the
standardized-copy worker) are unaffected: policies are set per thread, after they are spawned.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ThreadScheduling:
    name: str
    native_id: int
    policy: str  # "SCHED_FIFO" | "SCHED_OTHER"
    priority: int  # SCHED_FIFO priority, 0 for SCHED_OTHER
    nice: int | None
    note: str = ""


@dataclass
class SchedulingReport:
    """What the process asked for and what each critical thread got."""

    requested_priority: int
    requested_nice: int
    threads: list[ThreadScheduling] = field(default_factory=list)

    def summary(self) -> str:
        if not self.threads:
            return "default scheduling (no critical thread registered)"
        kinds = sorted({self._describe(t) for t in self.threads})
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
