"""Camera frames through shared memory: the reader gets each new frame once with its number and
capture time, counts the frames it never saw, and ends its stream as a camera on a cable would —
unplugged (closed ring), writer gone (killed process), stalled (timeout) — with a message naming
the ring; `Camera` on top reports it and reconnects once the ring streams again."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import threading
import time
from multiprocessing import shared_memory

import numpy as np
import pytest
from recording_helpers import wait_until

from drivers.cameras import Camera, CameraConfig, CameraError
from drivers.cameras import shm_layout as ring
from drivers.cameras.shared_memory import SharedMemoryFrameSource, SharedMemoryFrameWriter

W, H = 64, 48
_names = itertools.count()


@pytest.fixture()
def name():
    return f"isr-test-{os.getpid()}-{next(_names)}"


@pytest.fixture()
def writer(name):
    w = SharedMemoryFrameWriter(name, W, H, fps=30.0)
    yield w
    w.close()


def _image(value: int) -> np.ndarray:
    return np.full((H, W, 3), value % 256, dtype=np.uint8)


def test_each_new_frame_is_read_once_with_its_number_and_capture_time(writer, name):
    source = SharedMemoryFrameSource(name, W, H, camera_name="front")
    assert source.open() == 30.0
    assert source.device_info["writer_pid"] == str(os.getpid())
    try:
        for number in range(3):
            writer.publish(_image(number), number, capture_ns=1_000_000 * number)
            frame = source.read_frame()
            assert frame.frame_number == number and frame.device_timestamp_ms == number
            assert frame.timestamp_domain == "system_monotonic" and np.all(frame.image == number)
        # The reader was busy while frames 3 and 4 went by, and the camera itself never made frame 5.
        for number in (3, 4, 6):
            writer.publish(_image(number), number, capture_ns=0)
        frame = source.read_frame()
        assert frame.frame_number == 6 and source.frames_skipped == 3 and source.frames_repeated == 0
        writer.publish(_image(7), 7, capture_ns=0)
        assert source.read() is not None  # read() gives the pixels alone
    finally:
        source.close()


def test_an_unplugged_camera_ends_the_stream_and_opens_again_once_plugged_in(writer, name):
    source = SharedMemoryFrameSource(name, W, H)
    source.open()
    writer.set_closed(True)
    assert source.read_frame() is None  # end of stream
    with pytest.raises(CameraError, match="is closed: the camera is unplugged"):
        source.open()
    writer.set_closed(False)
    source.open()
    writer.publish(_image(1), 0, capture_ns=0)
    assert source.read_frame().frame_number == 0
    source.close()
    assert source.read_frame() is None  # closed by its owner


def test_open_names_what_is_wrong_with_the_ring(writer, name):
    with pytest.raises(CameraError, match=r"camera 'wrist': shared memory 'isr-nothing-here' does not exist .*sim-rig"):
        SharedMemoryFrameSource("isr-nothing-here", W, H, camera_name="wrist").open()
    with pytest.raises(CameraError, match=f"holds {W}x{H}x3 frames; this camera expects 640x480 RGB"):
        SharedMemoryFrameSource(name, 640, 480).open()


def test_a_ring_left_by_a_dead_writer_is_refused_and_replaced(name):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    left_over = SharedMemoryFrameWriter(name, W, H, fps=30.0)
    ring.write_header(left_over._buffer, left_over.layout, fps=30.0, writer_pid=dead.pid)  # as if it wrote it
    try:
        with pytest.raises(CameraError, match=f"is left over: the process that wrote it \\(pid {dead.pid}\\) is gone"):
            SharedMemoryFrameSource(name, W, H).open()
        replacement = SharedMemoryFrameWriter(name, W, H, fps=30.0)  # takes the dead writer's place
        source = SharedMemoryFrameSource(name, W, H)
        source.open()
        replacement.publish(_image(9), 0, 0)
        assert np.all(source.read_frame().image == 9)
        source.close()
        replacement.close()
    finally:
        left_over.close()
    assert not os.path.exists(f"/dev/shm/{name}")


def test_a_live_writer_keeps_its_ring(writer, name):
    child = subprocess.run([sys.executable, "-c",
                            "import sys; from drivers.cameras.shared_memory import SharedMemoryFrameWriter as W\n"
                            f"W({name!r}, {W}, {H}, fps=30.0)"], capture_output=True, text=True, timeout=60)
    assert child.returncode != 0 and f"is being written by process {os.getpid()}" in child.stderr


def test_a_killed_writer_ends_the_stream_and_so_does_a_stall_when_a_timeout_is_set(name, writer):
    script = ("import sys, time\n"
              "from drivers.cameras.shared_memory import SharedMemoryFrameWriter\n"
              "import numpy as np\n"
              f"w = SharedMemoryFrameWriter({name + 'k'!r}, {W}, {H}, fps=30.0)\n"
              f"w.publish(np.zeros(({H}, {W}, 3), np.uint8), 0, 0)\n"
              "print('ready', flush=True)\n"
              "time.sleep(60)\n")
    child = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        source = SharedMemoryFrameSource(name + "k", W, H)  # no timeout: only the writer's end ends it
        source.open()
        child.kill()
        child.wait()
        with pytest.raises(CameraError, match=f"the process writing its frames \\(pid {child.pid}\\) is gone"):
            source.read_frame()
        source.close()
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        try:
            shared_memory.SharedMemory(name=name + "k").unlink()
        except FileNotFoundError:
            pass

    stalled = SharedMemoryFrameSource(name, W, H, frame_timeout_s=0.2)
    stalled.open()
    with pytest.raises(CameraError, match="no frame in shared memory .* for 0.2 s"):
        stalled.read_frame()
    stalled.close()


def test_camera_on_a_shared_memory_ring_reports_an_unplug_and_reconnects(writer, name):
    stop = threading.Event()

    def publish():
        for number in itertools.count():
            if stop.wait(0.01):
                return
            if not writer.closed:
                writer.publish(_image(number), number, time.monotonic_ns())

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    camera = Camera(CameraConfig(name="front", backend="sim", width=W, height=H, fps=30.0),
                    source=SharedMemoryFrameSource(name, W, H, camera_name="front"))
    try:
        camera.connect()
        first = camera.wait_for_frame(timeout=5.0)
        assert first is not None and first.device_frame_number is not None
        writer.set_closed(True)
        wait_until(lambda: camera.stats().status == "unplugged", 5, what="the unplug")
        writer.set_closed(False)
        camera.connect()
        wait_until(lambda: camera.stats().status == "streaming", 5, what="streaming again")
    finally:
        stop.set()
        thread.join(2)
        camera.disconnect()
