"""The recording process's session niceness: asked for only where the kernel schedules by session and
the process leads its own session, and reported as what it got."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from app.recording.scheduling import (
    AUTOGROUP_ENABLED_PATH,
    AUTOGROUP_PATH,
    SchedulingReport,
    SessionScheduling,
    ThreadScheduling,
    schedule_session,
)

REPO = Path(__file__).resolve().parents[1]


class FakeAutogroup:
    """/proc/self/autogroup as the kernel shows it; a write sets the niceness or raises `refuse`."""

    def __init__(self, nice: int = 0, refuse: OSError | None = None, own_group: bool = True):
        self.nice, self.refuse, self.own_group, self.writes = nice, refuse, own_group, []

    def read_text(self) -> str:
        # The kernel prints nothing for a process in its default group rather than a session's own.
        return f"/autogroup-12 nice {self.nice}\n" if self.own_group else ""

    def write_text(self, text: str) -> None:
        self.writes.append(text)
        if self.refuse is not None:
            raise self.refuse
        self.nice = int(text)


@pytest.fixture()
def autogroup_on(tmp_path):
    path = tmp_path / "sched_autogroup_enabled"
    path.write_text("1\n")
    return path


def test_a_session_leader_gets_the_niceness_asked_for(autogroup_on):
    group = FakeAutogroup()
    got = schedule_session(-5, leads_session=True, autogroup=group, enabled=autogroup_on)
    assert got == SessionScheduling(-5, -5) and group.writes == ["-5"]
    assert got.describe() == "session nice -5"


def test_a_shared_session_is_left_alone(autogroup_on):
    """A daemon started from a shell shares the shell's session: its niceness would be the shell's too."""
    group = FakeAutogroup()
    got = schedule_session(-5, leads_session=False, autogroup=group, enabled=autogroup_on)
    assert got.nice == 0 and group.writes == []
    assert got.describe() == "session nice 0 (nice -5 not asked: the session is its starter's)"


def test_zero_or_the_current_niceness_writes_nothing(autogroup_on):
    group = FakeAutogroup(nice=-5)
    assert schedule_session(-5, leads_session=True, autogroup=group, enabled=autogroup_on).nice == -5
    assert schedule_session(0, leads_session=True, autogroup=group, enabled=autogroup_on).nice == -5
    assert group.writes == []


@pytest.mark.parametrize(("refusal", "note"), [
    (PermissionError(1, "Operation not permitted"), "nice -5 not permitted"),
    (BlockingIOError(11, "Resource temporarily unavailable"), "nice -5 failed: Resource temporarily unavailable"),
])
def test_a_refused_niceness_is_reported_with_the_one_the_session_has(autogroup_on, refusal, note):
    waits = []
    group = FakeAutogroup(refuse=refusal)
    got = schedule_session(-5, leads_session=True, autogroup=group, enabled=autogroup_on, wait=waits.append)
    assert got == SessionScheduling(-5, 0, note)
    # The kernel's once-a-second limit on changes is waited out once; a refusal is final.
    assert len(group.writes) == (2 if isinstance(refusal, BlockingIOError) else 1)
    assert waits == ([1.1] if isinstance(refusal, BlockingIOError) else [])


def test_kernels_that_do_not_schedule_by_session(tmp_path, autogroup_on):
    missing = schedule_session(-5, leads_session=True, autogroup=tmp_path / "absent", enabled=autogroup_on)
    assert missing.nice is None and missing.describe() == "session: the kernel does not schedule by session"
    off = tmp_path / "off"
    off.write_text("0\n")
    group = FakeAutogroup()
    got = schedule_session(-5, leads_session=True, autogroup=group, enabled=off)
    assert got.nice is None and "off" in got.note and group.writes == []


def test_a_process_in_the_kernels_default_group_asks_for_nothing(autogroup_on):
    """A process whose session never got a group of its own (a container's, started without a new
    session) reads an empty autogroup file: there is no session niceness to set or report."""
    group = FakeAutogroup(own_group=False)
    got = schedule_session(-5, leads_session=True, autogroup=group, enabled=autogroup_on)
    assert got.nice is None and group.writes == []
    assert got.describe() == "session: this process is in the kernel's default group, not a session's own"


def test_the_report_names_the_threads_and_the_session():
    report = SchedulingReport(40, -5, [ThreadScheduling("control-tick", 1, "SCHED_FIFO", 40, 0)],
                              SessionScheduling(-5, -5))
    assert report.summary() == "SCHED_FIFO priority 40; session nice -5"
    assert report.to_wire()["session"] == {"requested": -5, "nice": -5, "note": ""}
    assert SchedulingReport(40, -5).to_wire()["session"] is None


def test_on_this_kernel_a_new_session_gets_its_niceness_and_a_shared_one_keeps_its_own():
    """The real /proc files: a child leading a new session raises its session's niceness (no privilege
    needed) and reads it back; this process, which does not lead its session, asks for nothing."""
    if not AUTOGROUP_PATH.exists() or AUTOGROUP_ENABLED_PATH.read_text().strip() != "1":
        pytest.skip("this kernel does not schedule by session (autogroup)")
    script = ("import json, os\n"
              "from app.recording.scheduling import schedule_session\n"
              "os.setsid()\n"
              "got = schedule_session(3)\n"
              "print(json.dumps([got.nice, got.note, open('/proc/self/autogroup').read().split()[-1]]))\n")
    out = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout) == [3, "", "3"]
    if os.getsid(0) != os.getpid():
        before = AUTOGROUP_PATH.read_text()
        # In a container whose processes never started a session, this one is in the default group.
        expected = "not asked" if before.strip() else "the kernel's default group"
        assert expected in schedule_session(3).note
        assert AUTOGROUP_PATH.read_text() == before
