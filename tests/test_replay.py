"""Replay: the follower is driven through a recorded episode's actions at the dataset's fps,
after the engage ramp and through the same limits; --dry-run checks without moving."""

from __future__ import annotations

import json

import numpy as np
import pytest
from recording_helpers import sim_config

from app.recording.replay import ReplayError, load_plan, play, run_replay
from app.recording.rig import Rig


@pytest.fixture(scope="module")
def recorded(synthetic_recording):
    """The simulated rig's config pointed at a recording (raw and standardized copies) to replay."""
    return sim_config(synthetic_recording.parent, name=synthetic_recording.name)


def test_dry_run_checks_and_prints(recorded, capsys):
    config = recorded
    code = run_replay(config, root=config.dataset.root, name=config.dataset.name, episode=0, dry_run=True)
    out = capsys.readouterr().out
    assert code == 0
    assert "actions at 30 fps" in out and "dry run: nothing moved" in out
    assert run_replay(config, root=config.dataset.root, name=config.dataset.name, episode=0, copy="isr",
                      dry_run=True) == 0
    assert "plays faster than it was recorded" in capsys.readouterr().out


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


def test_replay_follows_the_recorded_actions_within_limits(recorded):
    config = recorded
    plan = load_plan(config, config.raw_dir, 0)
    assert plan.actions.shape[1] == 7 and len(plan.actions) > 30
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
    steps = np.abs(np.diff(np.asarray(sent), axis=0))
    assert np.all(steps <= np.asarray(config.safety.max_step_rad) + 1e-9)  # never jumps
    # The last command is the last recorded action (the recording itself respected the limits).
    assert np.allclose(sent[-1], plan.actions[-1, :6], atol=1e-6)
    assert result["final_tracking_error_rad"] < 0.1
