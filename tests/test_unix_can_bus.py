"""The unix_can python-can interface and its hub: frames reach every other node in order, a lost
bus is reported once and comes back by itself, a misbehaving node harms nobody else, and every
refusal says what is wrong."""

from __future__ import annotations

import socket
import threading

import can
import pytest
from recording_helpers import wait_until

from drivers.unix_can import UnixCanBus, UnixCanHub, UnixCanHubError, ensure_registered, framing


@pytest.fixture()
def path(tmp_path):
    return tmp_path / "can.sock"


@pytest.fixture()
def hub(path):
    with UnixCanHub(path) as served:
        yield served


def _bus(path, **kwargs) -> can.BusABC:
    ensure_registered()
    return can.Bus(interface="unix_can", channel=str(path), **kwargs)


def _frame(i: int) -> can.Message:
    return can.Message(arbitration_id=0x100 + i % 0x100, data=i.to_bytes(4, "little"), is_extended_id=False)


def _drain(bus, count: int, timeout: float = 5.0) -> list[can.Message]:
    got = []
    while len(got) < count:
        msg = bus.recv(timeout)
        assert msg is not None, f"only {len(got)} of {count} frames arrived"
        got.append(msg)
    return got


def test_frames_reach_every_other_node_in_order(hub, path):
    with _bus(path) as a, _bus(path, bitrate=1_000_000) as b, _bus(path) as c:
        wait_until(lambda: hub.stats().nodes == 3, 5, what="three nodes")
        for i in range(200):
            a.send(_frame(i))
        for node in (b, c):
            got = _drain(node, 200)
            assert [int.from_bytes(m.data, "little") for m in got] == list(range(200))
            assert all(m.channel == str(path) for m in got)
        assert a.recv(0.05) is None  # a node does not hear itself unless asked
    assert hub.stats().frames_relayed == 200


def test_own_messages_when_asked_and_a_notifier_delivers_to_listeners(hub, path):
    received = []
    arrived = threading.Event()

    class Collect(can.Listener):
        def on_message_received(self, msg):
            received.append(msg)
            if len(received) == 10:
                arrived.set()

    with _bus(path, receive_own_messages=True) as a, _bus(path) as b:
        notifier = can.Notifier(b, [Collect()], timeout=0.1)
        try:
            wait_until(lambda: hub.stats().nodes == 2, 5, what="two nodes")
            for i in range(10):
                a.send(_frame(i))
            assert arrived.wait(5)
        finally:
            notifier.stop()
        own = _drain(a, 10)
        assert [m.arbitration_id for m in own] == [m.arbitration_id for m in received]


def test_no_bus_and_a_wrong_bit_rate_are_refused_with_the_reason(path):
    with pytest.raises(can.CanInitializationError, match=r"no CAN bus is served at .*no such socket.*sim-rig"):
        _bus(path)
    with UnixCanHub(path, bitrate=1_000_000):
        with pytest.raises(can.CanInitializationError, match="runs at 1000000 bit/s, this node at 500000"):
            _bus(path, bitrate=500_000)
    with pytest.raises(can.CanInitializationError, match="its process has stopped"):
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        listener.bind(str(path))  # a socket file nobody listens on, as a killed process leaves it
        listener.close()
        _bus(path)


def test_a_lost_bus_is_reported_once_then_silent_then_back_by_itself(path):
    hub = UnixCanHub(path).start()
    a = b = None
    try:
        a, b = _bus(path, reconnect_interval_s=0.05), _bus(path, reconnect_interval_s=0.05)
        wait_until(lambda: hub.stats().nodes == 2, 5, what="two nodes")
        hub.stop()  # the sim-rig process went away
        with pytest.raises(can.CanOperationError, match="closed the connection"):
            b.recv(5.0)
        assert b.recv(0.1) is None and b.state == can.BusState.ERROR  # silent from now on, no error storm
        with pytest.raises(can.CanOperationError, match="closed the connection"):
            a.recv(5.0)
        with pytest.raises(can.CanOperationError, match="not connected to the CAN bus"):
            a.send(_frame(1))

        hub = UnixCanHub(path).start()  # it is back, at the same path
        wait_until(lambda: (a.recv(0.02), b.recv(0.02), hub.stats().nodes == 2)[2], 10, what="both reconnected")
        a.send(_frame(7))
        assert int.from_bytes(_drain(b, 1)[0].data, "little") == 7
        assert a.reconnects == b.reconnects == 1 and b.state == can.BusState.ACTIVE
    finally:
        for bus in (a, b):
            if bus is not None:
                bus.shutdown()
        hub.stop()


def _raw_node(path) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.connect(str(path))
    assert framing.decode_greeting(sock.recv(framing.GREETING_SIZE)) == 1_000_000
    return sock


def test_a_node_writing_garbage_is_disconnected_and_the_others_go_on(hub, path):
    with _bus(path) as a, _bus(path) as b:
        bad = _raw_node(path)
        wait_until(lambda: hub.stats().nodes == 3, 5, what="three nodes")
        bad.sendall(b"\xff" * 64)
        assert bad.recv(100) == b""  # the hub hung up on it
        bad.close()
        a.send(_frame(3))
        assert int.from_bytes(_drain(b, 1)[0].data, "little") == 3
        assert hub.stats().nodes_dropped == 1 and hub.stats().nodes == 2


def test_a_node_that_stops_reading_loses_frames_and_nobody_else_does(path):
    with UnixCanHub(path, max_backlog_bytes=64 * 1024) as hub, _bus(path) as a, _bus(path) as b:
        stuck = _raw_node(path)  # connected, never reads
        wait_until(lambda: hub.stats().nodes == 3, 5, what="three nodes")
        total = 0
        while hub.stats().frames_dropped == 0:
            assert total < 200_000, "the stuck node's backlog never filled"
            for _ in range(500):
                a.send(_frame(total))
                total += 1
            got = _drain(b, 500)
            assert int.from_bytes(got[-1].data, "little") == total - 1
        stuck.close()


def test_a_full_transmit_path_times_out_with_a_clear_error(path):
    # A "bus" that accepts and greets but never reads: the node's socket buffer fills.
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(str(path))
    server.listen(1)
    accepted = []

    def accept():
        conn, _ = server.accept()
        conn.sendall(framing.encode_greeting(1_000_000))
        accepted.append(conn)

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    try:
        with _bus(path) as a:
            with pytest.raises(can.CanOperationError, match="transmit buffer full"):
                for i in range(1_000_000):
                    a.send(_frame(i), timeout=0.01)
    finally:
        thread.join(5)
        for conn in accepted:
            conn.close()
        server.close()


def test_the_hub_refuses_a_path_already_served_and_one_too_long(hub, path, tmp_path):
    with pytest.raises(UnixCanHubError, match="already served"):
        UnixCanHub(path).start()
    with pytest.raises(UnixCanHubError, match="longer than 107 bytes"):
        UnixCanHub(tmp_path / ("x" * 120)).start()


def test_the_interface_is_known_to_python_can_by_name():
    ensure_registered()
    ensure_registered()  # idempotent
    assert "unix_can" in can.VALID_INTERFACES
    assert can.interfaces.BACKENDS["unix_can"] == ("drivers.unix_can.bus", UnixCanBus.__name__)
