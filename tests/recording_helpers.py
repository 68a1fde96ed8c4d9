"""Shared helpers of the end-to-end recording tests: configs on tmp roots, waiting on the
session without fixed sleeps, reading the datasets back."""

from __future__ import annotations

import itertools
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from app.config import load_config, with_overrides

REPO = Path(__file__).resolve().parents[1]

_channels = itertools.count()


def sim_config(root: Path, *, name: str = "ds", operator_idle_s: float = 1000.0, time_scale: float = 1.0,
               camera_size: tuple[int, int] = (320, 240), **dataset_overrides):
    """The simulated rig on its own CAN channel, socket and sim-rig runtime directory. A large
    ``operator_idle_s`` keeps the synthetic operator at rest, so only the test's commands start
    and stop episodes. Cameras are ``camera_size`` (width, height): smaller than the rig's, so
    rendering and encoding cost a quarter as much (the frame stamps need at least 256 pixels of
    width)."""
    config = with_overrides(load_config(), root=root, name=name)
    number = next(_channels)
    channel = f"test-can-{os.getpid()}-{number}"
    width, height = camera_size
    return replace(
        config,
        cameras=tuple(replace(c, width=width, height=height) for c in config.cameras),
        follower=replace(config.follower, channel=channel),
        sim_rig=replace(config.sim_rig, runtime_dir=root / f"sim-{number}"),
        operator=replace(config.operator, idle_s=operator_idle_s, time_scale=time_scale),
        daemon=replace(config.daemon, socket_path=root / f"ctl-{channel}.sock"),
        dataset=replace(config.dataset, **dataset_overrides),
        safety=replace(config.safety, engage_ramp_s=0.5),
    )


# Tests that run whole processes of the product in real time (the daemon, the sim-rig, the TUI in a
# terminal, Ray) on a shared 2-core machine: there a starved device can time out and abort an episode
# the test needed. Such a test is run once more when it fails; failing twice is a failure.
REAL_TIME_PROCESSES = pytest.mark.flaky(reruns=1, reruns_delay=2)


def wait_until(predicate, timeout: float = 30.0, interval: float = 0.02, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(interval)


def record_frames(session, frames: int, timeout: float = 30.0) -> None:
    """Lets the running session record at least ``frames`` frames of the current episode."""
    try:
        wait_until(lambda: session._episode is not None and session._episode.frames >= frames, timeout,
                   what=f"{frames} recorded frames")
    except AssertionError as exc:  # say where the session stands and what it said
        raise AssertionError(f"{exc}; state {session.state.value}, last messages: {list(session.messages)[-6:]}") from None


def data_frame(dataset_dir: Path):
    import pandas as pd

    files = sorted((dataset_dir / "data").rglob("*.parquet"))
    return pd.concat([pd.read_parquet(f) for f in files], ignore_index=True).sort_values(["episode_index",
                                                                                         "frame_index"])


def load_lerobot(dataset_dir: Path):
    os.environ["HF_HUB_OFFLINE"] = "1"
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(f"local/{dataset_dir.parent.name}_{dataset_dir.name}", root=dataset_dir)


def video_stamps(dataset_dir: Path, episode_index: int, key: str) -> list[int]:
    """Frame stamps decoded from one episode's video window."""
    from app.datasets.layout import episode_row, iter_video_frames, read_info, video_file_path, video_window
    from sim_drivers.camera import decode_frame_index

    info = read_info(dataset_dir)
    row = episode_row(dataset_dir, episode_index)
    start, end = video_window(row, key)
    path = video_file_path(dataset_dir, info, row, key)
    return [decode_frame_index(np.asarray(img)) for img in iter_video_frames(path, start, end, info["fps"])]


def write_sim_config(path: Path, root: Path, channel: str) -> Path:
    """config/sim.toml on its own CAN channel, socket and sim-rig directory, datasets under
    ``root``/crash, the synthetic operator recording short episodes on its own (idle 1 s, 6x speed:
    its moves then go as fast as its joint speed limit lets them: a few seconds an episode),
    both cameras at 320x240 (a quarter of the rendering and encoding)."""
    text = (REPO / "config" / "sim.toml").read_text()  # this tree's, which its daemon (cwd REPO) runs with
    replacements = {
        r'^channel = .*$': f'channel = "{channel}"',
        r'^idle_s = .*$': "idle_s = 1.0",
        r'^time_scale = .*$': "time_scale = 6.0",
        r'^engage_ramp_s = .*$': "engage_ramp_s = 0.5",
        r'^root = .*$': f'root = "{root}"',
        r'^name = "sim_demo".*$': 'name = "crash"',
        r'^socket_path = .*$': f'socket_path = "{path.parent / (channel + ".sock")}"',
        r'^runtime_dir = .*$': f'runtime_dir = "{path.parent / "sim"}"',
    }
    for pattern, value in replacements.items():
        text, n = re.subn(pattern, value, text, count=1, flags=re.M)
        assert n == 1, pattern
    for pattern, value in {r"^width = 640$": "width = 320", r"^height = 480$": "height = 240"}.items():
        text, n = re.subn(pattern, value, text, flags=re.M)
        assert n == 2, pattern  # both cameras
    path.write_text(text)
    return path


class DaemonRun:
    """The headless daemon as a child process in its own process group, its log followed live."""

    def __init__(self, config_path: Path, *extra: str):
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "app", "record", "--headless", "--config", str(config_path), *extra],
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


class TerminalProcess:
    """A program on a pseudo-terminal of ``cols`` x ``rows``, as in a terminal window; its output is
    drained (a full terminal would block it). Used for the TUI by tests and the recording benchmark."""

    def __init__(self, argv: list[str], *, cwd: Path, cols: int = 150, rows: int = 46, env: dict | None = None):
        import fcntl
        import pty
        import struct
        import termios

        master, slave = pty.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", rows, cols, 0, 0))
        env = dict(env or os.environ, TERM="xterm-256color", COLUMNS=str(cols), LINES=str(rows))
        self.proc = subprocess.Popen(argv, cwd=cwd, stdin=slave, stdout=slave, stderr=slave, env=env,
                                     start_new_session=True)
        os.close(slave)
        self.master = master
        self.output = bytearray()
        self._reader = threading.Thread(target=self._drain, daemon=True)
        self._reader.start()

    def _drain(self) -> None:
        while True:
            try:
                data = os.read(self.master, 65536)
            except OSError:
                return
            if not data:
                return
            self.output += data

    def press(self, keys: bytes) -> None:
        os.write(self.master, keys)

    def kill_with_its_terminal(self) -> None:
        """SIGKILL to the program's process group, then its terminal closes."""
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait(10)
        os.close(self.master)
