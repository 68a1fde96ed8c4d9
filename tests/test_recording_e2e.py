"""End to end on the simulated rig: record, save, discard, re-record, resume; both datasets
load with LeRobot; the standardized copy's frames come from the right source frames."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from recording_helpers import (
    REAL_TIME_PROCESSES,
    data_frame,
    load_lerobot,
    record_frames,
    sim_config,
    video_stamps,
    wait_until,
)

from app.datasets.errors import DatasetMismatchError
from app.datasets.frame_histograms import HISTOGRAMS_DIR, logged_episodes
from app.recording.session import Session, SessionState
from app.standardize.copy import read_isr_meta


def _run(session: Session):
    session.open()
    session.start_loop()
    session.command("engage")
    wait_until(lambda: session.state == SessionState.TELEOP, 20, what="engaged")


def _saved(session: Session, n: int):
    wait_until(lambda: session.saved_count >= n and session.state == SessionState.TELEOP, 30,
               what=f"{n} saved episodes")


@REAL_TIME_PROCESSES
def test_record_save_discard_rerecord_resume(tmp_path):
    config = sim_config(tmp_path)
    session = Session(config)
    try:
        _run(session)
        session.command("start")
        record_frames(session, 40)
        session.command("save")
        _saved(session, 1)

        session.command("start")
        record_frames(session, 20)
        session.command("discard")  # ← discard and re-record
        wait_until(lambda: session.state == SessionState.TELEOP and session.episodes[-1].state == "discarded", 10,
                   what="discard")
        session.command("start")
        record_frames(session, 30)
        session.command("save")
        _saved(session, 2)
    finally:
        session.close(wait_for_copies=True)

    records = [e for e in session.episodes if e.state == "saved"]
    assert [e.episode_index for e in records] == [0, 1]
    assert [e.state for e in session.episodes] == ["saved", "discarded", "saved"]
    assert all(e.isr_frames is not None and 2 <= e.isr_frames <= e.frames for e in records)
    # save pressed -> copy committed, on the machine's one monotonic clock: after the raw save
    assert all(e.save_latency_s < e.copy_latency_s < 60 for e in records)
    # each copy's frames were selected from the recorder's columns while the raw save ran
    assert all(e.copy_selected_early for e in records)
    assert session.ready

    raw = load_lerobot(config.raw_dir)
    isr = load_lerobot(config.isr_dir)
    assert raw.meta.total_episodes == 2 and isr.meta.total_episodes == 2
    assert raw.meta.total_frames == sum(e.frames for e in records)
    assert raw.meta.fps == isr.meta.fps == 30
    frame = raw[0]
    assert frame["observation.state"].shape == (7,) and frame["action"].shape == (7,)
    assert frame["observation.images.front"].shape == (3, 240, 320)
    assert set(isr.meta.features) == set(raw.meta.features) | {"source_frame_index"}

    isr_meta = json.loads((config.isr_dir / "meta" / "isr.json").read_text())
    for record in records:
        entry = isr_meta["episodes"][str(record.episode_index)]
        assert entry["total"] == record.frames and entry["kept"] == record.isr_frames
        assert entry["keyframes"] == "constrained" and entry["params"]["d_target"] == 0.05
        assert entry["video"] == "remux"  # the raw videos are all-intra ([dataset] gop = 1)
    timing = json.loads((config.raw_dir / "meta" / "recording.json").read_text())["episodes"]
    assert timing["0"]["ticks"] == records[0].frames and timing["0"]["save_latency_s"] < 1.0

    # Resume: a new session appends to both datasets.
    session = Session(config)
    try:
        _run(session)
        session.command("start")
        record_frames(session, 25)
        session.command("save")
        _saved(session, 1)
    finally:
        session.close(wait_for_copies=True)
    assert session.episodes[0].episode_index == 2
    assert load_lerobot(config.raw_dir).meta.total_episodes == 3
    assert load_lerobot(config.isr_dir).meta.total_episodes == 3


def test_isr_copy_frames_come_from_their_source_frames(tmp_path):
    # The operator moves (so ISR drops frames unevenly); time runs 3x so the episode is short.
    config = sim_config(tmp_path, operator_idle_s=1.0, time_scale=3.0)
    session = Session(config)
    try:
        session.open()
        session.start_loop()
        session.command("engage")
        # The synthetic operator presses the right button to start and to stop.
        wait_until(lambda: session.saved_count >= 1, 90, what="an operator-driven episode")
    finally:
        session.close(save_in_progress=False, wait_for_copies=True)
    raw, isr = data_frame(config.raw_dir), data_frame(config.isr_dir)
    raw0, isr0 = raw[raw.episode_index == 0], isr[isr.episode_index == 0]
    source = np.stack(isr0["source_frame_index"].to_numpy()).reshape(-1).astype(int)
    assert source[0] == 0 and source[-1] == len(raw0) - 1 and np.all(np.diff(source) > 0)
    assert len(source) < len(raw0)  # ISR dropped frames
    assert np.array_equal(isr0["frame_index"].to_numpy(), np.arange(len(isr0)))  # re-timed to i/fps
    # Every feature of a kept frame equals the raw row it came from.
    for key in ("observation.state", "action", "observation.ee_pos", "capture_time_ns"):
        kept = np.stack(isr0[key].to_numpy())
        assert np.array_equal(kept, np.stack(raw0[key].to_numpy())[source]), key
    # Images: the stamp decoded from each isr video frame equals the raw video frame's stamp.
    for key in ("observation.images.front", "observation.images.wrist"):
        raw_stamps = video_stamps(config.raw_dir, 0, key)
        isr_stamps = video_stamps(config.isr_dir, 0, key)
        assert len(raw_stamps) == len(raw0) and len(isr_stamps) == len(isr0)
        assert isr_stamps == [raw_stamps[i] for i in source]
    # The copy's image stats came from the histograms logged while recording, removed once it was done.
    assert read_isr_meta(config.isr_dir)["episodes"]["0"]["image_stats"] == "recorded frames"
    assert logged_episodes(config.raw_dir) == [] and not (config.raw_dir / HISTOGRAMS_DIR).exists()


def test_resume_refuses_a_different_rig(tmp_path):
    from synthetic_datasets import build_synthetic_source

    config = sim_config(tmp_path)
    width, height = config.cameras[0].width, config.cameras[0].height
    build_synthetic_source(config.raw_dir, 1, width=width, height=height, duration_scale=0.05, preset="ultrafast")
    other = replace(config, fps=15, cameras=tuple(replace(c, fps=30) for c in config.cameras))
    with pytest.raises(DatasetMismatchError, match="fps: dataset has 30, writer uses 15"):
        Session(other).open_writers()
    one_camera = replace(config, cameras=config.cameras[:1])
    with pytest.raises(DatasetMismatchError, match="observation.images.wrist"):
        Session(one_camera).open_writers()


def test_a_follower_fault_aborts_the_episode_naming_motor_and_fault_and_holds_until_reset(tmp_path):
    config = sim_config(tmp_path)
    session = Session(config, standardized_copies=False)
    try:
        _run(session)
        session.command("start")
        record_frames(session, 10)
        arm = session.rig.sim_rig.client  # the simulated arm, in the sim-rig process
        arm.inject("follower", "motor_fault", motor=3, fault="collision protection")
        wait_until(lambda: session.state == SessionState.FAULT, 10, what="the fault state")
        record = session.episodes[-1]
        assert record.state == "aborted" and "motor 3: collision protection" in record.message
        assert any("motor 3: collision protection" in m and "reset" in m for m in session.messages)
        snapshot = session.snapshot()
        assert snapshot.follower_faults == ("motor 3: collision protection",)
        assert any(a.startswith("FOLLOWER FAULT") for a in snapshot.alerts)
        held = session.last_command.copy()
        session.command("start")  # refused while the fault is active
        wait_until(lambda: any("ignored: the follower reports a fault" in m for m in session.messages), 5,
                   what="the refusal")
        assert np.array_equal(session.last_command, held) and len(session.episodes) == 1

        session.command("reset")  # the fault persists: still held
        wait_until(lambda: any("still reports a fault" in m for m in session.messages), 10, what="the persisting fault")
        assert session.state == SessionState.FAULT
        arm.inject("follower", "clear")  # the cause is gone once the arm reports so
        wait_until(lambda: not session.rig.follower.state().has_fault, 5, what="the arm's report without the fault")
        session.command("reset")
        wait_until(lambda: session.state == SessionState.IDLE, 10, what="the recovery")
        session.command("engage")
        wait_until(lambda: session.state == SessionState.TELEOP, 20, what="engaged again")
    finally:
        session.close(wait_for_copies=False)
