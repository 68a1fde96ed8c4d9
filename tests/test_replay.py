"""Replay: the follower is driven through a recorded episode's actions at the dataset's fps,
after the engage ramp and through the same limits; --dry-run checks without moving."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from recording_helpers import sim_config

from app.recording.replay import ReplayError, load_plan, play, run_replay
from app.recording.rig import Rig


@pytest.fixture(scope="module")
def recorded(synthetic_recording):
    """The simulated rig's config pointed at a recording (raw and standardized copies) to replay."""
    return sim_config(synthetic_recording.parent, name=synthetic_recording.name)


def test_dry_run_prints_duration_and_peak_speed_at_each_pace(recorded, capsys):
    config = recorded
    where = dict(root=config.dataset.root, name=config.dataset.name, episode=0, dry_run=True)
    assert run_replay(config, **where) == 0
    raw_out = capsys.readouterr().out
    assert "played at the recorded pace (capture_time_ns[:, 0])" in raw_out and "dry run: nothing moved" in raw_out
    assert "peak joint speed" in raw_out and "x the recorded" not in raw_out
    # The standardized copy at its recorded pace takes as long as the operator did ...
    assert run_replay(config, copy="isr", **where) == 0
    assert "x the recorded" not in capsys.readouterr().out
    # ... and at the dataset's pace much less.
    assert run_replay(config, copy="isr", pace="dataset", **where) == 0
    assert "x the recorded" in capsys.readouterr().out


def test_the_standardized_copy_keeps_the_recorded_timing(recorded):
    config = recorded
    raw = load_plan(config, config.raw_dir, 0)
    isr = load_plan(config, config.isr_dir, 0)
    fast = load_plan(config, config.isr_dir, 0, pace="dataset")
    assert len(isr.actions) < len(raw.actions)
    assert isr.duration_s == pytest.approx(raw.duration_s)  # first and last frame are kept
    assert fast.duration_s == pytest.approx((len(isr.actions) - 1) / fast.fps)
    assert fast.speed_up > 2 and fast.peak_joint_speed_rad_s > isr.peak_joint_speed_rad_s
    # The plan passes through every kept action at its time, and in between never leaves the range
    # of the two neighbouring actions (no overshoot: a pause stays a pause, a limit is not crossed).
    np.testing.assert_allclose(isr.target(isr.times_s), isr.actions, atol=1e-12)
    middle = isr.target((isr.times_s[:-1] + isr.times_s[1:]) / 2)
    low = np.minimum(isr.actions[:-1], isr.actions[1:]) - 1e-12
    high = np.maximum(isr.actions[:-1], isr.actions[1:]) + 1e-12
    assert np.all((middle >= low) & (middle <= high))


def test_faster_than_recorded_on_the_real_rig_asks_first(recorded, capsys):
    config = replace(recorded, simulated=False)
    where = dict(root=config.dataset.root, name=config.dataset.name, episode=0, copy="isr", pace="dataset")
    asked = []
    code = run_replay(config, ask=lambda prompt: asked.append(prompt) or "no", **where)
    assert code == 1 and "faster than the operator moved" in asked[0]
    assert "not moved" in capsys.readouterr().out


def test_errors_are_clear(recorded, tmp_path, capsys):
    config = recorded
    assert run_replay(config, root=config.dataset.root, name=config.dataset.name, episode=99, dry_run=True) == 1
    assert "episode 99 not found" in capsys.readouterr().out
    assert run_replay(config, root=tmp_path, name="nothing", episode=0, dry_run=True) == 1
    assert "not a LeRobot dataset" in capsys.readouterr().out
    info_path = config.raw_dir / "meta" / "info.json"
    foreign = tmp_path / "foreign" / "raw"
    (foreign / "meta").mkdir(parents=True)
    info = json.loads(info_path.read_text())
    info["features"]["action"]["names"] = ["a", "b", "c", "d", "e", "f", "g"]
    (foreign / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(ReplayError, match="not this robot's"):
        load_plan(config, foreign, 0)


@pytest.mark.parametrize("copy", ["raw", "isr"])
def test_replay_follows_the_recorded_motion_within_limits(recorded, copy):
    config = recorded
    # The hurried operator's episode (index 2): the shortest, as the replay runs in real time.
    plan = load_plan(config, config.raw_dir if copy == "raw" else config.isr_dir, 2)
    assert plan.actions.shape[1] == 7
    rig = Rig(config)
    sent = []
    try:
        rig.connect(follower_only=True)
        original = rig.follower.command

        def recording_command(joints, gripper):
            sent.append(np.asarray(joints, dtype=float).copy())
            return original(joints, gripper)

        rig.follower.command = recording_command
        result = play(config, plan, rig)
    finally:
        rig.disconnect()
    assert result["frames"] == len(plan.actions)
    assert result["ticks"] == int(np.ceil(plan.duration_s * config.fps)) + 1  # the control rate, not the frames
    steps = np.abs(np.diff(np.asarray(sent), axis=0))
    assert np.all(steps <= np.asarray(config.safety.max_step_rad) + 1e-9)  # never jumps
    # The last command is the last recorded action (the recording itself respected the limits).
    assert np.allclose(sent[-1], plan.actions[-1, :6], atol=1e-6)
    assert result["final_tracking_error_rad"] < 0.1
