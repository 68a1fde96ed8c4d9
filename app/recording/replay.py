"""`isr-teleop replay`: drive the follower through a recorded episode's actions.

The actions are played at the dataset's fps through the same safety filter as teleoperation
(joint limits, per-tick step limit), after the same engage ramp from wherever the follower
stands to the episode's first action. ``--dry-run`` loads and checks everything, and prints
what would happen, without moving anything.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.config import RigConfig
from app.datasets.features import JOINT_NAMES as ACTION_NAMES
from app.recording.mapping import EngageRamp, SafetyFilter
from app.recording.rig import Rig

log = logging.getLogger(__name__)


class ReplayError(RuntimeError):
    """The episode cannot be replayed (missing, malformed, or not this robot's actions)."""


@dataclass(frozen=True)
class ReplayPlan:
    dataset_dir: Path
    episode: int
    fps: int
    actions: np.ndarray  # (N, 7): joint_1..joint_6 (rad), gripper (m)
    out_of_limits: int  # actions outside the configured limits (they will be clamped)
    rate_limited_steps: int  # steps larger than the per-tick limit (they will be spread out)

    @property
    def duration_s(self) -> float:
        return len(self.actions) / self.fps


def load_plan(config: RigConfig, dataset_dir: Path, episode: int) -> ReplayPlan:
    import pandas as pd

    info_path = dataset_dir / "meta" / "info.json"
    try:
        info = json.loads(info_path.read_text())
    except FileNotFoundError:
        raise ReplayError(f"{dataset_dir} is not a LeRobot dataset (no meta/info.json)") from None
    action = info.get("features", {}).get("action")
    if action is None:
        raise ReplayError(f"{dataset_dir} has no 'action' feature")
    names = list(action.get("names") or [])
    if names != list(ACTION_NAMES):
        raise ReplayError(f"{dataset_dir}: action names {names} are not this robot's {list(ACTION_NAMES)}")
    frames = []
    for path in sorted((dataset_dir / "data").rglob("*.parquet")):
        table = pd.read_parquet(path, columns=["episode_index", "frame_index", "action"])
        frames.append(table[table["episode_index"] == episode])
    rows = pd.concat(frames) if frames else None
    if rows is None or rows.empty:
        available = info.get("total_episodes", 0)
        raise ReplayError(f"episode {episode} not found in {dataset_dir} ({available} episodes)")
    rows = rows.sort_values("frame_index")
    actions = np.stack(rows["action"].to_numpy()).astype(np.float64)
    if not np.all(np.isfinite(actions)):
        bad = int(np.argwhere(~np.isfinite(actions))[0][0])
        raise ReplayError(f"episode {episode}: action of frame {bad} is not finite")
    safety = SafetyFilter(config.safety, config.gripper)
    joints = actions[:, :6]
    out_of_limits = int(np.count_nonzero(np.any((joints < safety.lo) | (joints > safety.hi), axis=1)))
    steps = np.abs(np.diff(joints, axis=0))
    rate_limited = int(np.count_nonzero(np.any(steps > safety.max_step, axis=1)))
    return ReplayPlan(dataset_dir, episode, int(info["fps"]), actions, out_of_limits, rate_limited)


def play(config: RigConfig, plan: ReplayPlan, rig: Rig, *, clock=time.monotonic) -> dict:
    """Engage ramp to the first action, then one action per 1/fps with absolute deadlines."""
    safety = SafetyFilter(config.safety, config.gripper)
    follower = rig.follower
    state = follower.state()
    if state.stale:
        raise ReplayError(f"follower feedback is stale ({state.stale_reason}); not moving")
    command = np.clip(np.asarray(state.joints_rad, dtype=np.float64), safety.lo, safety.hi)
    gripper = float(state.gripper_m)
    period = 1.0 / plan.fps
    ramp = EngageRamp(command, gripper, config.safety.engage_ramp_s, clock())
    first = plan.actions[0]
    deadline = clock()
    # Engage: until the ramp is over and the follower's command sits on the first action.
    while True:
        now = clock()
        target, target_gripper = ramp.target(first[:6], first[6], now)
        command, gripper, _ = safety.apply(target, target_gripper, command, gripper)
        follower.command(command, gripper)
        if ramp.finished(now) and np.max(np.abs(command - np.clip(first[:6], safety.lo, safety.hi))) < 1e-9:
            break
        deadline += period
        time.sleep(max(0.0, deadline - clock()))
    errors = []
    for action in plan.actions:
        command, gripper, _ = safety.apply(action[:6], action[6], command, gripper)
        follower.command(command, gripper)
        deadline += period
        time.sleep(max(0.0, deadline - clock()))
        state = follower.state()
        if state.stale:
            raise ReplayError(f"follower feedback lost during replay ({state.stale_reason}); stopped")
        errors.append(float(np.max(np.abs(np.asarray(state.joints_rad) - command))))
    return {"frames": len(plan.actions), "max_tracking_error_rad": max(errors) if errors else 0.0,
            "final_tracking_error_rad": errors[-1] if errors else 0.0}


def run_replay(config: RigConfig, *, root: Path, name: str, episode: int, copy: str = "raw",
               dry_run: bool = False) -> int:
    dataset_dir = Path(root).expanduser() / name / copy
    try:
        plan = load_plan(config, dataset_dir, episode)
    except ReplayError as exc:
        print(f"error: {exc}")
        return 1
    print(f"episode {episode} of {dataset_dir}: {len(plan.actions)} actions at {plan.fps} fps "
          f"({plan.duration_s:.1f} s)")
    print(f"  actions outside the joint limits (clamped): {plan.out_of_limits}")
    print(f"  steps above the per-tick limit (spread over several ticks): {plan.rate_limited_steps}")
    if copy == "isr":
        print("  note: the standardized copy keeps a subset of frames re-timed to 1/fps, so it plays "
              "faster than it was recorded; the step limit keeps the motion bounded")
    if dry_run:
        print("dry run: nothing moved")
        return 0
    rig = Rig(config)
    try:
        rig.connect(follower_only=True)
        result = play(config, plan, rig)
    except ReplayError as exc:
        print(f"error: {exc}")
        return 1
    finally:
        rig.disconnect()
    print(f"replayed {result['frames']} actions; max tracking error {result['max_tracking_error_rad']:.4f} rad")
    return 0
