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

from recording_helpers import (
    REAL_TIME_PROCESSES,
    REPO,
    DaemonRun,
    load_lerobot,
    sim_config,
    wait_until,
    write_sim_config,
)

from app.frontends.control import send_command
from app.frontends.daemon import Daemon


def _children(pid: int) -> dict[int, bytes]:
    """Direct children of ``pid`` and their command lines."""
    out = {}
    for task in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{task}/children") as f:
                children = [int(c) for c in f.read().split()]
        except OSError:
            continue
        for child in children:
            try:
                with open(f"/proc/{child}/cmdline", "rb") as f:
                    out[child] = f.read()
            except OSError:
                pass
    return out


def _ctl(socket_path, command):
    out = subprocess.run([sys.executable, "-m", "app", "ctl", command, "--socket", str(socket_path)],
                         cwd=REPO, capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


@REAL_TIME_PROCESSES
def test_daemon_socket_ctl_and_sigterm_saves(tmp_path):
    root = tmp_path / "data"
    config_path = write_sim_config(tmp_path / "rig.toml", root, f"daemon-can-{os.getpid()}")
    # Keep the synthetic operator still: only the control socket starts and stops episodes.
    text = re.sub(r"^idle_s = .*$", "idle_s = 1000.0", config_path.read_text(), flags=re.M)
    config_path.write_text(text)
    socket_path = tmp_path / f"daemon-can-{os.getpid()}.sock"

    run = DaemonRun(config_path)
    try:
        run.wait_for(r"engaged")
        # The copy worker is forked from the daemon itself (sharing its imports): no fork server.
        with open(f"/proc/{run.proc.pid}/cmdline", "rb") as f:
            own = f.read()
        children = _children(run.proc.pid)
        assert list(children.values()).count(own) == 1, children
        assert not any(b"forkserver" in cmdline for cmdline in children.values()), children
        mode = stat.S_IMODE(os.stat(socket_path).st_mode)
        assert mode == 0o600, oct(mode)
        # The log line comes from the tick that engaged; the status is the snapshot it publishes next.
        wait_until(lambda: send_command(socket_path, "status")["state"] == "teleop", 10, what="teleop in the status")
        status = _ctl(socket_path, "status")
        assert status["ok"] and status["state"] == "teleop" and status["activity"] == "idle"
        # It leads its own session (as when the TUI or systemd starts it): the session asks for its niceness.
        session = send_command(socket_path, "hello")["scheduling"]["session"]
        assert session["requested"] == -5, session
        if session["nice"] is not None:  # the kernel schedules by session
            assert session["nice"] == -5 or "not permitted" in session["note"], session
            with open(f"/proc/{run.proc.pid}/autogroup") as f:
                assert f.read().split()[-1] == str(session["nice"])

        assert _ctl(socket_path, "start")["accepted"] == "start"
        run.wait_for(r"recording episode 1")
        wait_until(lambda: send_command(socket_path, "status")["episodes"][-1]["frames"] >= 30, 20,
                   what="30 frames")
        assert send_command(socket_path, "status")["activity"] == "busy"
        _ctl(socket_path, "save")
        run.wait_for(r"saved as index 0")
        # The tick publishes its snapshot at the end of the tick that logged the save.
        wait_until(lambda: send_command(socket_path, "status")["saved_episodes"] == 1, 5, what="the saved count")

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


@REAL_TIME_PROCESSES
def test_hostile_clients_do_not_disturb_a_recording(tmp_path):
    """While an episode records: malformed requests, a 10 MB line, a subscriber that never reads and
    a hundred connections at once. Each gets its error or its disconnect; the episode is saved whole
    and the socket keeps serving."""
    import socket

    config = sim_config(tmp_path)
    daemon = Daemon(config, standardized_copies=False)  # nothing here looks at the copy
    daemon.server.max_pending_bytes = 256 * 1024  # the stuck reader is dropped within seconds
    thread = threading.Thread(target=daemon.run, daemon=True)
    thread.start()
    path = config.daemon.socket_path
    socks = []
    try:
        wait_until(lambda: daemon.session.state.value == "teleop", 90, what="engaged")
        hello = send_command(path, "hello")
        assert hello["protocol"] == 1 and hello["dataset"]["raw"] == str(config.raw_dir)
        assert hello["scheduling"]["threads"], hello["scheduling"]
        assert send_command(path, "start")["ok"]
        wait_until(lambda: daemon.session.episodes and daemon.session.episodes[-1].frames >= 10, 20,
                   what="recording")

        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
            sock.settimeout(5)
            sock.connect(str(path))
            sock.sendall(b'not json\n{"cmd": "fly"}\n[1,2]\n{"cmd": "set_task", "task": 3}\n')
            reader = sock.makefile("rb")
            replies = [json.loads(reader.readline()) for _ in range(4)]
        assert all(not r["ok"] for r in replies)
        assert "unknown command 'fly'" in replies[1]["error"]

        stuck = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        stuck.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stuck.connect(str(path))
        stuck.sendall(b'{"cmd": "subscribe", "rate_hz": 30}\n')
        socks.append(stuck)

        big = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        big.connect(str(path))
        socks.append(big)
        threading.Thread(target=lambda: _send_quietly(big, b"y" * (10 * 1024 * 1024)), daemon=True).start()

        for _ in range(100):
            extra = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            extra.connect(str(path))
            socks.append(extra)
        wait_until(lambda: daemon.server.refused_clients > 0, 10, what="connections refused beyond the limit")
        for extra in socks[2:]:
            extra.close()
        wait_until(lambda: daemon.server.dropped_clients >= 1, 60, what="the stuck subscriber dropped")

        frames = daemon.session.episodes[-1].frames
        wait_until(lambda: daemon.session.episodes[-1].frames >= frames + 30, 20, what="the recording going on")
        assert send_command(path, "save")["ok"]
        wait_until(lambda: daemon.session.episodes[-1].state == "saved", 30, what="the save")
        # The status is the snapshot the tick last published: it says so a tick or a few later.
        wait_until(lambda: send_command(path, "status")["saved_episodes"] == 1, 10, interval=0.1,
                   what="the status to count the saved episode")
    finally:
        for sock in socks:
            sock.close()
        daemon.request_stop("test")
        thread.join(120)
    assert not thread.is_alive()
    record = daemon.session.episodes[-1]
    assert record.state == "saved" and record.timing["ticks"] == record.frames


def _send_quietly(sock, data: bytes) -> None:
    try:
        sock.sendall(data)
    except OSError:
        pass  # closed by the daemon, as intended


def test_estop_over_the_socket_is_sent_before_the_reply(tmp_path):
    config = sim_config(tmp_path)
    daemon = Daemon(config, standardized_copies=False)  # nothing here looks at the copy
    thread = threading.Thread(target=daemon.run, daemon=True)
    thread.start()
    try:
        wait_until(lambda: daemon.session.state.value == "teleop", 90, what="engaged")
        from app.frontends.client import DaemonClient

        client = DaemonClient(config.daemon.socket_path).start()
        assert client.wait_until(lambda c: c.is_connected and c.snapshot is not None, 10)
        client.pop_events()
        reply = client.request("estop")
        assert reply["ok"] and reply["accepted"] == "estop"
        assert daemon.session.rig.follower.state().estopped or daemon.session.rig.follower.wait_for_state(
            lambda s: s.estopped, 2.0)
        assert client.wait_until(lambda c: c.snapshot.state == "estop", 5)
        estops = [e for e in client.pop_events() if e.kind == "estop"]
        assert estops and estops[0].data["sent_monotonic"] >= estops[0].data["requested_monotonic"]
        client.close()
    finally:
        daemon.request_stop("test")
        thread.join(120)


def test_sigterm_discards_when_configured(tmp_path):
    config = sim_config(tmp_path)
    config = replace(config, daemon=replace(config.daemon, on_sigterm="discard"))
    daemon = Daemon(config, standardized_copies=False)  # nothing here looks at the copy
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

