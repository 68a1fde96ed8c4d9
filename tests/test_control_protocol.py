"""The control socket under bad input: every malformed or hostile client gets a clear error or a
disconnect, and the other clients (and the daemon behind the socket) go on being served."""

from __future__ import annotations

import json
import socket
import time

import pytest
from fake_daemon import FakeDaemon

from app.frontends.client import DaemonClient
from app.frontends.control import MAX_LINE_BYTES, ControlError, send_command
from app.recording.commands import COMMANDS, SESSION_COMMANDS, CommandError, parse_request


def _connect(path) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(5.0)
    sock.connect(str(path))
    return sock


def _read_lines(sock: socket.socket, count: int) -> list[dict]:
    """The next ``count`` lines (fewer if the connection closes)."""
    reader = sock.makefile("rb")
    out = []
    while len(out) < count:
        try:
            line = reader.readline()
        except ConnectionResetError:  # closed by the server with our request unread: nothing more
            break
        if not line:
            break
        out.append(json.loads(line))
    return out


def _replies(sock: socket.socket, count: int) -> list[dict]:
    return [m for m in _read_lines(sock, count) if m.get("type") == "reply"]


def _closed(sock: socket.socket) -> bool:
    try:
        return sock.recv(1) == b""
    except ConnectionResetError:  # closed with our unread request still in its buffer
        return True


@pytest.fixture()
def daemon(tmp_path):
    with FakeDaemon(tmp_path / "ctl.sock", "recording") as fake:
        yield fake


def test_malformed_json_unknown_commands_and_wrong_arguments_get_errors_and_the_connection_stays(daemon):
    with _connect(daemon.socket_path) as sock:
        sock.sendall(b"not json\n"
                     b'{"cmd": "fly"}\n'
                     b"[1, 2]\n"
                     b'{"cmd": 7}\n'
                     b'{"cmd": "set_task", "task": 5}\n'
                     b'{"cmd": "set_task"}\n'
                     b'{"cmd": "shutdown", "mode": "maybe"}\n'
                     b'{"cmd": "subscribe", "rate_hz": "fast"}\n'
                     b'{"cmd": "subscribe", "rate_hz": 1000}\n'
                     b'{"cmd": "save", "now": true}\n'
                     b"\xff\xfe\n"
                     b'{"cmd": "status", "id": "last"}\n')
        replies = _replies(sock, 12)
    errors = [r.get("error", "") for r in replies[:11]]
    assert all(not r["ok"] for r in replies[:11])
    assert "not valid JSON" in errors[0]
    assert "unknown command 'fly'; allowed: hello, status" in errors[1]
    assert "expected a JSON object" in errors[2]
    assert 'expected "cmd" to name a command' in errors[3]
    assert "argument 'task' must be a string, got 5" in errors[4]
    assert "argument 'task' is required" in errors[5]
    assert "must be one of save, discard, got 'maybe'" in errors[6]
    assert "argument 'rate_hz' must be a number" in errors[7]
    assert "must be <= 30.0" in errors[8]
    assert "unknown argument(s) 'now'" in errors[9]
    assert "not valid JSON" in errors[10]
    assert replies[11]["ok"] and replies[11]["id"] == "last" and replies[11]["state"] == "recording"
    # None of it reached the daemon's commands.
    assert daemon.backend.command_names == []


def test_a_10_mb_line_is_refused_and_disconnected_while_others_are_served(daemon):
    import threading

    with _connect(daemon.socket_path) as sock:
        def send_it():
            try:
                sock.sendall(b"x" * (10 * 1024 * 1024))
            except OSError:
                pass  # the daemon closed the connection before all of it was sent

        sender = threading.Thread(target=send_it)
        sender.start()
        reply = _read_lines(sock, 1)
        assert not reply[0]["ok"] and f"longer than {MAX_LINE_BYTES} bytes" in reply[0]["error"]
        assert _closed(sock)
        sender.join(10)
    assert send_command(daemon.socket_path, "status")["ok"]


def test_a_subscriber_that_never_reads_is_dropped_and_others_keep_their_stream(tmp_path):
    with FakeDaemon(tmp_path / "ctl.sock", "recording") as daemon:
        daemon.server.max_pending_bytes = 64 * 1024  # the bound, small so the test is quick
        stuck = _connect(daemon.socket_path)
        stuck.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stuck.sendall(b'{"cmd": "subscribe", "rate_hz": 30}\n')
        client = DaemonClient(daemon.socket_path, rate_hz=30).start()
        try:
            assert client.wait_until(lambda c: c.snapshot is not None, 10)
            deadline = time.monotonic() + 30
            while daemon.server.dropped_clients == 0:
                assert time.monotonic() < deadline, "the stuck client was never dropped"
                time.sleep(0.05)
            # The attached client was never dropped and still receives fresh snapshots.
            before = client.snapshot
            assert client.wait_until(lambda c: c.snapshot is not before, 5)
            assert client.connections == 1 and client.is_connected
        finally:
            client.close()
            stuck.close()


def test_a_hundred_clients_at_once_are_served_or_refused_and_the_socket_goes_on(daemon):
    socks = []
    try:
        for _ in range(100):
            socks.append(_connect(daemon.socket_path))
        for sock in socks:
            try:
                sock.sendall(b'{"cmd": "status"}\n')
            except (BrokenPipeError, ConnectionResetError):
                pass  # a refused one the server has already closed; its refusal is still there to read
        answers = []
        for sock in socks:
            message = _read_lines(sock, 1)
            answers.append(message[0] if message else {"ok": False, "error": "closed"})
        served = [a for a in answers if a["ok"]]
        refused = [a for a in answers if not a["ok"]]
        assert len(served) == daemon.server.max_clients
        assert all("too many clients" in a["error"] for a in refused)
    finally:
        for sock in socks:
            sock.close()
    deadline = time.monotonic() + 5
    while daemon.server.client_count:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    assert send_command(daemon.socket_path, "status")["ok"]


def test_a_request_flood_is_throttled_without_starving_other_clients(daemon):
    with _connect(daemon.socket_path) as flooder:
        flooder.sendall(b'{"cmd": "hello"}\n' * 5000)
        started = time.monotonic()
        assert send_command(daemon.socket_path, "status")["ok"]
        assert time.monotonic() - started < 5.0


def test_events_arrive_once_in_order_and_a_reconnect_gets_only_what_it_missed(tmp_path):
    path = tmp_path / "ctl.sock"
    daemon = FakeDaemon(path).__enter__()
    client = DaemonClient(path).start()
    try:
        assert client.wait_until(lambda c: c.is_connected and c.snapshot is not None, 10)
        for i in range(5):
            daemon.backend.events.append("message", f"m{i}")
        assert client.wait_until(lambda c: c._last_seq == daemon.backend.events.last_seq, 5)
        first = [e.text for e in client.pop_events()]
        assert first[-5:] == ["m0", "m1", "m2", "m3", "m4"]
        seqs = [int(s) for s in range(1, daemon.backend.events.last_seq + 1)]
        assert len(first) == len(seqs)

        # The daemon's socket goes away and comes back with the same run: the client asks only for
        # the events after the last one it handed over.
        events = daemon.backend.events
        daemon.__exit__()
        assert client.wait_until(lambda c: c.status == "disconnected", 10)
        daemon = FakeDaemon(path)
        daemon.backend.events = events
        daemon.server.backend = daemon.backend
        events.append("message", "while away")
        daemon.__enter__()
        assert client.wait_until(lambda c: c.connections == 2 and c._last_seq == events.last_seq, 10)
        assert [e.text for e in client.pop_events()] == ["while away"]
    finally:
        client.close()
        daemon.__exit__()


def test_a_subscriber_told_how_many_events_it_missed_beyond_the_log(tmp_path):
    from app.recording.snapshot import EventLog

    log = EventLog(capacity=3)
    for i in range(10):
        log.append("message", str(i))
    events, missed = log.since(2)
    assert [e.text for e in events] == ["7", "8", "9"] and missed == 5
    assert log.since(10) == ([], 0)


def test_command_table_is_the_one_definition():
    assert set(SESSION_COMMANDS) <= set(COMMANDS)
    assert {"hello", "status", "subscribe", "set_task", "reconnect_cameras", "shutdown"} <= set(COMMANDS)
    spec, args = parse_request({"cmd": "subscribe", "id": 3})
    assert args == {"rate_hz": 15.0, "since": None}
    with pytest.raises(CommandError):
        parse_request({"cmd": "subscribe", "rate_hz": True})  # a bool is not a number
    with pytest.raises(ControlError, match="unknown command"):
        send_command("/nonexistent.sock", "fly")
