"""The headless daemon as an operator runs it: control socket (owner-only), `isr-teleop ctl`,
SIGTERM saving the episode in progress, `--episodes K`, and the discard-on-SIGTERM option."""

from __future__ import annotations

import json
import os
import re
import signal
import stat
import subprocess
import sys
import threading
from dataclasses import replace

from app.control import send_command
from app.daemon import Daemon
from recording_helpers import load_lerobot, sim_config, wait_until
from test_crash_recovery import REPO, DaemonRun, _write_config


def _ctl(socket_path, command):
    out = subprocess.run([sys.executable, "-m", "app.cli", "ctl", command, "--socket", str(socket_path)],
                         cwd=REPO, capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_daemon_socket_ctl_and_sigterm_saves(tmp_path):
    root = tmp_path / "data"
    config_path = _write_config(tmp_path / "rig.toml", root, f"daemon-can-{os.getpid()}")
    # Keep the synthetic operator still: only the control socket starts and stops episodes.
    text = re.sub(r"^idle_s = .*$", "idle_s = 1000.0", config_path.read_text(), flags=re.M)
    config_path.write_text(text)
    socket_path = tmp_path / f"daemon-can-{os.getpid()}.sock"

    run = DaemonRun(config_path)
    try:
        run.wait_for(r"engaged")
        mode = stat.S_IMODE(os.stat(socket_path).st_mode)
        assert mode == 0o600, oct(mode)
        status = _ctl(socket_path, "status")
        assert status["ok"] and status["state"] == "teleop" and status["activity"] == "idle"

        assert _ctl(socket_path, "start")["accepted"] == "start"
        run.wait_for(r"recording episode 1")
        wait_until(lambda: send_command(socket_path, "status")["episodes"][-1]["frames"] >= 30, 20,
                   what="30 frames")
        assert send_command(socket_path, "status")["activity"] == "busy"
        _ctl(socket_path, "save")
        run.wait_for(r"saved as index 0")

        reply = send_command(socket_path, "status")
        assert reply["saved_episodes"] == 1
        bad = send_command(socket_path, "status")  # the socket survives malformed requests below
        assert bad["ok"]

        _ctl(socket_path, "start")
        run.wait_for(r"recording episode 2")
        wait_until(lambda: send_command(socket_path, "status")["episodes"][-1]["frames"] >= 20, 20,
                   what="20 frames")
        os.killpg(run.proc.pid, signal.SIGTERM)  # systemd stops the unit's whole process group
        assert run.wait(120) == 0, "".join(run.lines[-30:])
    finally:
        if run.proc.poll() is None:
            run.kill()
    log = "".join(run.lines)
    assert "stopping (SIGTERM): saving the episode in progress" in log
    assert "saved as index 1" in log
    assert not socket_path.exists()
    assert load_lerobot(root / "crash" / "raw").meta.total_episodes == 2
    assert load_lerobot(root / "crash" / "isr").meta.total_episodes == 2  # copies finished before exit


def test_malformed_socket_requests_get_errors(tmp_path):
    import socket

    config = sim_config(tmp_path)
    daemon = Daemon(config)
    thread = threading.Thread(target=daemon.run, daemon=True)
    thread.start()
    try:
        wait_until(lambda: config.daemon.socket_path.exists(), 60, what="socket")
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
            sock.connect(str(config.daemon.socket_path))
            sock.sendall(b"not json\n{\"cmd\": \"fly\"}\n[1,2]\n")
            data = b""
            while data.count(b"\n") < 3:
                data += sock.recv(4096)
        replies = [json.loads(line) for line in data.splitlines()]
        assert all(not r["ok"] for r in replies)
        assert "unknown command 'fly'" in replies[1]["error"]
    finally:
        daemon.request_stop("test")
        thread.join(120)
    assert not thread.is_alive()


def test_sigterm_discards_when_configured(tmp_path):
    config = sim_config(tmp_path)
    config = replace(config, daemon=replace(config.daemon, on_sigterm="discard"))
    daemon = Daemon(config)
    thread = threading.Thread(target=daemon.run, daemon=True)
    thread.start()
    try:
        wait_until(lambda: daemon.session.state.value == "teleop", 60, what="engaged")
        daemon.session.command("start")
        wait_until(lambda: daemon.session.episodes and daemon.session.episodes[-1].frames >= 20, 20,
                   what="frames")
    finally:
        daemon.request_stop("SIGTERM")  # what the signal handler does in the main thread
        thread.join(120)
    assert daemon.session.episodes[-1].state == "discarded"
    assert not (config.raw_dir / "meta" / "episodes").exists()
