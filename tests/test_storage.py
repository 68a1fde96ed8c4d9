"""Durable files: the periodic writeback that leaves an episode's save little to flush."""

from __future__ import annotations

import errno
import os
import sys
import threading

import pytest

from app.datasets import storage
from app.datasets.storage import PeriodicWriteback


def test_growing_files_are_written_back_each_round_and_missing_ones_skipped(tmp_path, monkeypatch):
    video = tmp_path / "front.mp4"
    video.write_bytes(b"\0" * 4096)
    started: list[int] = []
    rounds = threading.Semaphore(0)
    real_start_writeback = storage.start_writeback

    def start_writeback(fd: int) -> None:
        real_start_writeback(fd)
        started.append(os.fstat(fd).st_ino)
        rounds.release()

    monkeypatch.setattr(storage, "start_writeback", start_writeback)
    writeback = PeriodicWriteback(lambda: [tmp_path / "not-yet.mp4", video], interval_s=0.001).start()
    try:
        assert rounds.acquire(timeout=10) and rounds.acquire(timeout=10)  # two rounds, each for the video
    finally:
        writeback.stop()
    assert set(started) == {video.stat().st_ino}
    count = len(started)
    writeback.stop()  # stopping twice is harmless, and nothing is written back after a stop
    assert len(started) == count


def test_a_failing_list_of_paths_skips_the_round():
    def paths():
        raise RuntimeError("the encoder is mid-restart")

    PeriodicWriteback(paths).write_back_now()  # no exception: the next round asks again


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="sync_file_range is Linux's")
def test_starting_the_writeback_is_the_kernel_call_and_reports_its_errors(tmp_path):
    assert storage.writeback_supported()
    with open(tmp_path / "front.mp4", "wb") as f:
        f.write(b"\1" * 1_000_000)
        f.flush()
        storage.start_writeback(f.fileno())  # dirty pages: accepted, nothing waited on
    with pytest.raises(OSError) as raised:
        storage.start_writeback(-1)
    assert raised.value.errno == errno.EBADF
