"""A kill -9 at any moment costs at most the episode in progress; a full disk loses no saved
episode. The daemon runs as a real child process (with its standardized-copy worker) and is
SIGKILLed, process group and all, while recording, while saving and while the standardized
copy is being written; the next start-up repairs and completes what was pending."""

from __future__ import annotations

import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from app.config import CONFIG_DIR
from recording_helpers import load_lerobot, sim_config, wait_until

REPO = Path(__file__).resolve().parents[1]


def _write_config(path: Path, root: Path, channel: str) -> Path:
    text = (CONFIG_DIR / "sim.toml").read_text()
    replacements = {
        r'^channel = .*$': f'channel = "{channel}"',
        r'^idle_s = .*$': "idle_s = 1.0",
        r'^time_scale = .*$': "time_scale = 3.0",
        r'^engage_ramp_s = .*$': "engage_ramp_s = 0.5",
        r'^root = .*$': f'root = "{root}"',
        r'^name = "sim_demo".*$': 'name = "crash"',
        r'^socket_path = .*$': f'socket_path = "{path.parent / (channel + ".sock")}"',
    }
    for pattern, value in replacements.items():
        text, n = re.subn(pattern, value, text, count=1, flags=re.M)
        assert n == 1, pattern
    path.write_text(text)
    return path


class DaemonRun:
    """The headless daemon as a child process in its own process group, its log followed live."""

    def __init__(self, config_path: Path, *extra: str):
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "record", "--headless", "--config", str(config_path), *extra],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
            start_new_session=True)
        self.lines: list[str] = []
        self._changed = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stdout:
            with self._changed:
                self.lines.append(line)
                self._changed.notify_all()
        with self._changed:
            self._changed.notify_all()

    def wait_for(self, pattern: str, timeout: float = 120.0) -> str:
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout
        seen = 0
        with self._changed:
            while True:
                for line in self.lines[seen:]:
                    if regex.search(line):
                        return line
                seen = len(self.lines)
                remaining = deadline - time.monotonic()
                if remaining <= 0 or (self.proc.poll() is not None and not self._reader.is_alive()):
                    raise AssertionError(f"no log line matching {pattern!r}:\n" + "".join(self.lines[-30:]))
                self._changed.wait(min(remaining, 0.5))

    def saved_indices(self) -> list[int]:
        return [int(m.group(1)) for line in self.lines if (m := re.search(r"saved as index (\d+)", line))]

    def kill(self):
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)
        self._reader.join(5)

    def wait(self, timeout: float = 120.0) -> int:
        code = self.proc.wait(timeout)
        self._reader.join(5)
        return code


@pytest.mark.parametrize("seed", [7])
def test_sigkill_at_random_moments_loses_nothing_completed(tmp_path, seed):
    rng = random.Random(seed)
    root = tmp_path / "data"
    config_path = _write_config(tmp_path / "rig.toml", root, f"crash-can-{os.getpid()}")
    raw_dir, isr_dir = root / "crash" / "raw", root / "crash" / "isr"
    completed = 0  # episodes a run reported saved before it was killed

    phases = [
        # (what the daemon is doing when it dies, the log line that marks it, extra delay range)
        ("recording", r"recording episode 2\b", (0.3, 1.5)),
        ("saving", r"episode \d+: saving", (0.0, 0.15)),
        ("standardizing", r"saved as index \d+", (0.0, 0.6)),
    ]
    for phase, marker, (lo, hi) in phases:
        run = DaemonRun(config_path)
        try:
            run.wait_for(marker)
            time.sleep(rng.uniform(lo, hi))
        finally:
            run.kill()
        newly_saved = run.saved_indices()
        completed = max([completed, *[i + 1 for i in newly_saved]])
        assert not any("Traceback" in line for line in run.lines), "".join(run.lines[-40:])

    # Start-up repairs the half-written episode and completes pending standardized copies;
    # --episodes 0 exits as soon as that is done.
    final = DaemonRun(config_path, "--episodes", "0")
    assert final.wait() == 0, "".join(final.lines[-40:])
    raw, isr = load_lerobot(raw_dir), load_lerobot(isr_dir)
    assert raw.meta.total_episodes >= completed, "a completed episode was lost"
    assert isr.meta.total_episodes == raw.meta.total_episodes, "a standardized copy is missing"
    assert len(raw) == raw.meta.total_frames and len(isr) == isr.meta.total_frames
    last = raw[len(raw) - 1]
    assert int(last["episode_index"]) == raw.meta.total_episodes - 1
    # Both datasets resume cleanly after the repair.
    again = DaemonRun(config_path, "--episodes", "1")
    assert again.wait(180) == 0, "".join(again.lines[-40:])
    assert load_lerobot(raw_dir).meta.total_episodes == raw.meta.total_episodes + 1
    assert load_lerobot(isr_dir).meta.total_episodes == raw.meta.total_episodes + 1


@pytest.fixture()
def small_tmpfs(tmp_path):
    mount_point = tmp_path / "small"
    mount_point.mkdir()
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mount_point)],
                            capture_output=True, text=True)
    if result.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({result.stderr.strip() or 'mount failed'}); "
                    "the ENOSPC path is covered by the dataset-layer tests")
    try:
        yield mount_point
    finally:
        subprocess.run(["umount", "-l", str(mount_point)], capture_output=True)


def test_full_disk_gives_a_clear_error_and_keeps_saved_episodes(small_tmpfs):
    from app.session import Session, State

    config = sim_config(small_tmpfs)
    session = Session(config)
    saved_before_failure = 0
    failure = None
    try:
        session.open()
        session.start_loop()
        session.command("engage")
        wait_until(lambda: session.state == State.TELEOP, 20, what="engaged")
        for _ in range(30):
            session.command("start")
            wait_until(lambda: session.episodes and session.episodes[-1].state == "recording", 10,
                       what="recording")
            wait_until(lambda: session.episodes[-1].frames >= 45 or session.episodes[-1].state != "recording",
                       30, what="45 frames")
            session.command("save")
            wait_until(lambda: session.episodes[-1].state in ("saved", "failed", "aborted"), 30,
                       what="save outcome")
            if session.episodes[-1].state == "aborted":
                continue
            if session.episodes[-1].state == "failed":
                failure = session.episodes[-1].message
                break
            saved_before_failure += 1
        # The application keeps running after the failed save.
        wait_until(lambda: session.state == State.TELEOP, 10, what="back to teleop")
    finally:
        session.close(wait_for_copies=True)
    assert failure is not None, "the disk never filled up"
    assert "disk" in failure.lower() and "full" in failure.lower(), failure
    assert saved_before_failure >= 1
    # Every episode saved before the disk filled up is intact and loads after the start-up repair.
    from app.datasets import repair_dataset

    repair_dataset(config.raw_dir)
    raw = load_lerobot(config.raw_dir)
    assert raw.meta.total_episodes == saved_before_failure
    assert len(raw) == raw.meta.total_frames
