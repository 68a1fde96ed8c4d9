"""Starting the recording daemon as a child process that outlives its starter.

The daemon gets its own session and process group, no terminal and its log in a file: closing the
terminal of the program that started it (the TUI), or killing that program, does not reach it.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

from app.frontends.control import socket_is_live

# Lines of the daemon's output that say why it could not run (the CLI's one-line errors).
ERROR_PREFIXES = ("config error:", "rig error:", "dataset error:", "error:")


def daemon_command(*, config_path: Path | None, root: Path, name: str, socket_path: Path,
                   episodes: int | None = None, launched_by: str = "cli") -> list[str]:
    cmd = [sys.executable, "-m", "app", "record", "--headless", "--root", str(root), "--name", name,
           "--socket", str(socket_path), "--launched-by", launched_by]
    if config_path is not None:
        cmd += ["--config", str(Path(config_path).resolve())]
    if episodes is not None:
        cmd += ["--episodes", str(episodes)]
    return cmd


class DaemonProcess:
    """A daemon started by this program, its output appended to ``log_path``."""

    def __init__(self, command: list[str], *, socket_path: Path, log_path: Path):
        self.command = command
        self.socket_path = Path(socket_path)
        self.log_path = Path(log_path)
        self.proc: subprocess.Popen | None = None
        self._log_offset = 0

    def start(self) -> "DaemonProcess":
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "ab") as log_file:
            self._log_offset = log_file.tell()
            env = dict(os.environ, PYTHONUNBUFFERED="1")
            self.proc = subprocess.Popen(self.command, stdin=subprocess.DEVNULL, stdout=log_file,
                                         stderr=subprocess.STDOUT, env=env, start_new_session=True)
        return self

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def poll(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def wait(self, timeout: float | None = None) -> int | None:
        if self.proc is None:
            return None
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def wait_for_socket(self, timeout: float) -> bool:
        """True once the daemon listens; False if it exited first or the time ran out."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.socket_path.exists() and socket_is_live(self.socket_path):
                return True
            if self.poll() is not None:
                return False
            time.sleep(0.05)
        return False

    def output(self) -> str:
        """What the daemon wrote since this start."""
        try:
            with open(self.log_path, "rb") as log_file:
                log_file.seek(self._log_offset)
                return log_file.read().decode(errors="replace")
        except OSError:
            return ""

    def failure_reason(self) -> str:
        """The daemon's own one-line error, else the last line it wrote, else its exit status."""
        lines = [line.strip() for line in self.output().splitlines() if line.strip()]
        for line in reversed(lines):
            if line.lower().startswith(ERROR_PREFIXES):
                return line
        code = self.poll()
        tail = lines[-1] if lines else "no output"
        return f"exited with status {code}: {tail}" if code is not None else tail

    def terminate(self, timeout: float = 5.0) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()
        if self.wait(timeout) is None:
            self.proc.kill()
            self.proc.wait()
