"""Durable files: the periodic writeback that leaves an episode's save little to flush."""

from __future__ import annotations

import os
import threading

from app.datasets.storage import PeriodicWriteback


def test_growing_files_are_written_back_each_round_and_missing_ones_skipped(tmp_path, monkeypatch):
    video = tmp_path / "front.mp4"
    video.write_bytes(b"\0" * 4096)
    flushed: list[int] = []
    rounds = threading.Semaphore(0)
    real_fdatasync = os.fdatasync

    def fdatasync(fd: int) -> None:
        real_fdatasync(fd)
        flushed.append(os.fstat(fd).st_ino)
        rounds.release()

    monkeypatch.setattr(os, "fdatasync", fdatasync)
    writeback = PeriodicWriteback(lambda: [tmp_path / "not-yet.mp4", video], interval_s=0.001).start()
    try:
        assert rounds.acquire(timeout=10) and rounds.acquire(timeout=10)  # two rounds, each flushing the video
    finally:
        writeback.stop()
    assert set(flushed) == {video.stat().st_ino}
    count = len(flushed)
    writeback.stop()  # stopping twice is harmless, and nothing is flushed after a stop
    assert len(flushed) == count


def test_a_failing_list_of_paths_skips_the_round():
    def paths():
        raise RuntimeError("the encoder is mid-restart")

    PeriodicWriteback(paths).write_back_now()  # no exception: the next round asks again
