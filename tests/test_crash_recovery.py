"""A kill -9 at any moment costs at most the episode in progress; a full disk loses no saved
episode. The daemon runs as a real child process (with its standardized-copy worker) and is
SIGKILLed, process group and all, while recording, while saving and while the standardized
copy is being written; the next start-up repairs and completes what was pending."""

from __future__ import annotations

import os
import random
import subprocess
import time

import pytest
from recording_helpers import DaemonRun, load_lerobot, sim_config, wait_until, write_sim_config


@pytest.mark.parametrize("seed", [7])
def test_sigkill_at_random_moments_loses_nothing_completed(tmp_path, seed):
    rng = random.Random(seed)
    root = tmp_path / "data"
    config_path = write_sim_config(tmp_path / "rig.toml", root, f"crash-can-{os.getpid()}")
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
    # --episodes 0 exits as soon as that is done. (Resuming a dataset is covered by the
    # end-to-end recording tests.)
    final = DaemonRun(config_path, "--episodes", "0")
    assert final.wait(180) == 0, "".join(final.lines[-40:])
    raw, isr = load_lerobot(raw_dir), load_lerobot(isr_dir)
    assert raw.meta.total_episodes >= completed, "a completed episode was lost"
    assert isr.meta.total_episodes == raw.meta.total_episodes, "a standardized copy is missing"
    assert len(raw) == raw.meta.total_frames and len(isr) == isr.meta.total_frames
    last = raw[len(raw) - 1]
    assert int(last["episode_index"]) == raw.meta.total_episodes - 1


@pytest.fixture()
def small_tmpfs(tmp_path):
    mount_point = tmp_path / "small"
    mount_point.mkdir()
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1500k", "tmpfs", str(mount_point)],
                            capture_output=True, text=True)
    if result.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({result.stderr.strip() or 'mount failed'}); "
                    "the ENOSPC path is covered by the dataset-layer tests")
    try:
        yield mount_point
    finally:
        subprocess.run(["umount", "-l", str(mount_point)], capture_output=True)


def test_full_disk_gives_a_clear_error_and_keeps_saved_episodes(small_tmpfs):
    from app.recording.session import Session, SessionState

    config = sim_config(small_tmpfs)
    session = Session(config, standardized_copies=False)  # the raw dataset is what fills the disk here
    saved_before_failure = 0
    failure = None
    try:
        session.open()
        session.start_loop()
        session.command("engage")
        wait_until(lambda: session.state == SessionState.TELEOP, 20, what="engaged")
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
        wait_until(lambda: session.state == SessionState.TELEOP, 10, what="back to teleop")
    finally:
        session.close(wait_for_copies=True)
    assert failure is not None, "the disk never filled up"
    assert "disk" in failure.lower() and "full" in failure.lower(), failure
    assert saved_before_failure >= 1
    # Every episode saved before the disk filled up is intact and loads after the start-up repair.
    from app.datasets.repair import repair_dataset

    repair_dataset(config.raw_dir)
    raw = load_lerobot(config.raw_dir)
    assert raw.meta.total_episodes == saved_before_failure
    assert len(raw) == raw.meta.total_frames
