"""Killing the sim-rig process mid-episode is what losing the real devices is: the episode in
progress is aborted with a message saying what was lost, the saved episodes stay intact in both
datasets, and when the devices come back (a sim-rig started again) the leader and follower
reconnect by themselves, the cameras on the reconnect command, and recording goes on."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

from recording_helpers import REAL_TIME_PROCESSES, REPO, load_lerobot, record_frames, sim_config, wait_until

from app.recording.health import rig_rows
from app.recording.session import Session
from app.recording.session import SessionState as State
from sim_drivers import rig_publication as pub


def _health(session, config) -> dict[str, str]:
    return {row.name: row.status for row in rig_rows(session.rig, config)}


@REAL_TIME_PROCESSES
def test_killing_the_sim_rig_mid_episode_aborts_it_keeps_the_saved_ones_and_recovers(tmp_path):
    config = sim_config(tmp_path)
    session = Session(config)
    restarted = None
    try:
        session.open()
        session.start_loop()
        session.command("engage")
        wait_until(lambda: session.state == State.TELEOP, 30, what="engaged")
        session.command("start")
        record_frames(session, 20)
        session.command("save")
        wait_until(lambda: session.saved_count == 1 and session.state == State.TELEOP, 30, what="episode 1 saved")

        session.command("start")
        record_frames(session, 10)
        sim_rig = session.rig.sim_rig
        os.kill(sim_rig.pid, signal.SIGKILL)  # the simulated devices lose power all at once
        wait_until(lambda: session.episodes[-1].state == "aborted", 30, what="the abort")
        message = session.episodes[-1].message
        assert "episode aborted" in message
        assert "follower feedback lost" in message or "camera" in message, message
        wait_until(lambda: _health(session, config) == {"leader": "disconnected", "follower": "no feedback",
                                                       "camera front": "unplugged", "camera wrist": "unplugged"},
                   30, what="every device reported lost")
        assert session.state == State.TELEOP  # the session goes on, holding the follower

        # The devices return: a sim-rig started by hand on the same runtime directory.
        restarted = subprocess.Popen([sys.executable, "-m", "app", "sim-rig", "--spec",
                                      str(config.sim_rig.runtime_dir / pub.SPEC_FILE)],
                                     cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        # The follower comes back as a power-cycled Piper does, its motors disabled: the session stops
        # following and says so; a reset enables them.
        wait_until(lambda: _health(session, config)["leader"] == "connected"
                   and _health(session, config)["follower"] == "motors disabled", 60, what="leader and follower back")
        wait_until(lambda: session.state == State.IDLE, 10, what="the session to stop following")
        assert any("motors are disabled" in m for m in session.messages)
        session.command("reset")
        wait_until(lambda: _health(session, config)["follower"] == "connected", 30, what="the motors enabled")
        for camera in session.rig.cameras.values():  # what `c` / `ctl reconnect_cameras` does
            camera.connect()
        wait_until(lambda: all(_health(session, config)[f"camera {c}"] == "streaming" for c in ("front", "wrist")),
                   30, what="cameras streaming again")
        # Engage as an operator does after a reset: press again if the first press came while the
        # restarted arm's status frames still told of disabled motors (the session says why it refused).
        for _ in range(10):
            wait_until(lambda: (lambda st: not st.stale and st.all_enabled)(session.rig.follower.state()), 30,
                       what="fresh feedback from the enabled follower")
            session.command("engage")
            try:
                wait_until(lambda: session.state == State.TELEOP, 3, what="engaged")
                break
            except AssertionError:
                assert any("cannot engage" in m for m in list(session.messages)[-3:]), list(session.messages)[-6:]
        assert session.state == State.TELEOP, list(session.messages)[-6:]
        session.command("start")  # the first start after an abort records at once (no button press to ack)
        record_frames(session, 20)
        session.command("save")
        wait_until(lambda: session.saved_count == 2 and session.state == State.TELEOP, 30, what="episode 3 saved")
    finally:
        session.close(wait_for_copies=True)
        if restarted is not None:
            restarted.terminate()
            assert restarted.wait(30) == 0

    assert [e.state for e in session.episodes] == ["saved", "aborted", "saved"]
    for directory in (config.raw_dir, config.isr_dir):
        dataset = load_lerobot(directory)
        assert dataset.meta.total_episodes == 2 and len(dataset) == dataset.meta.total_frames
