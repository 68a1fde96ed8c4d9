"""`isr-teleop replay`: drive the follower through a recorded episode's actions.

The actions are played at the pace they were recorded: each action at its capture time (the raw
copy's every tick; the standardized copy's kept frames, which are further apart where ISR thinned
out slow stretches). ``--pace dataset`` plays them at the dataset's ``frame_index / fps`` instead —
for the standardized copy that is much faster than the operator moved, which is what a policy
trained on it would be asked to do. Either way the follower is commanded at the control rate,
between actions by a smooth (monotone cubic) interpolation in joint space, through the same safety filter as
teleoperation (joint limits, per-tick step limit), after the same engage ramp from wherever it
stands. Before moving, the duration and the peak joint speed are printed; on the real rig a pace
faster than the recorded one needs a confirmation. ``--dry-run`` loads, checks and prints without
moving anything.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.config import RigConfig
from app.datasets.features import ACTION_KEY
from app.datasets.features import JOINT_NAMES as ACTION_NAMES
from app.datasets.reader import read_episode
from app.recording.mapping import EngageRamp, SafetyFilter
from app.recording.rig import Rig
from app.standardize.signals import episode_times

log = logging.getLogger(__name__)

PACES = ("recorded", "dataset")


class ReplayError(RuntimeError):
    """The episode cannot be replayed (missing, malformed, or not this robot's actions)."""


@dataclass(frozen=True)
class ReplayPlan:
    dataset_dir: Path
    episode: int
    fps: int  # the dataset's
    actions: np.ndarray  # (N, 7): joint_1..joint_6 (rad), gripper (m)
    times_s: np.ndarray  # (N,): when each action is played, from the first
    pace: str  # recorded | dataset
    time_source: str  # what the times come from
    recorded_duration_s: float  # how long the operator took for these actions
    out_of_limits: int  # actions outside the configured limits (they will be clamped)
    rate_limited_steps: int  # control ticks whose step exceeds the per-tick limit (spread out)
    peak_joint_speed_rad_s: float  # fastest joint between two actions at this pace

    @property
    def duration_s(self) -> float:
        return float(self.times_s[-1]) if len(self.times_s) else 0.0

    @property
    def speed_up(self) -> float:
        """How much faster than recorded this pace plays (1: as recorded)."""
        return self.recorded_duration_s / self.duration_s if self.duration_s > 0 else 1.0

    def target(self, t):
        """The action at time(s) ``t`` (s from the first): a monotone cubic through the actions in
        joint space (see :func:`monotone_cubic`)."""
        return monotone_cubic(self.times_s, self.actions, t)


def monotone_cubic(times: np.ndarray, values: np.ndarray, t) -> np.ndarray:
    """Piecewise-cubic Hermite interpolation of ``values`` (N, D) at ``times`` (N,), evaluated at ``t``
    (a scalar or an array; clamped to the ends), with Fritsch–Carlson tangents.

    Why not linear: the standardized copy keeps frames a third of a second apart where the motion was
    slow; straight segments between them change the joint velocity abruptly at every kept frame, which
    a servo cannot follow. The cubic keeps velocity continuous and never overshoots the recorded values
    (monotone between neighbours), so a pause stays a pause and a limit is not crossed."""
    times = np.asarray(times, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    scalar = np.ndim(t) == 0
    t = np.clip(np.atleast_1d(np.asarray(t, dtype=np.float64)), times[0], times[-1])
    if len(times) == 1:
        out = np.repeat(values[:1], len(t), axis=0)
        return out[0] if scalar else out
    h = np.diff(times)
    delta = np.diff(values, axis=0) / h[:, None]
    tangents = np.zeros_like(values)
    tangents[0], tangents[-1] = delta[0], delta[-1]
    if len(times) > 2:
        left, right = delta[:-1], delta[1:]
        w1 = (2 * h[1:] + h[:-1])[:, None]
        w2 = (h[1:] + 2 * h[:-1])[:, None]
        same_sign = left * right > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            harmonic = (w1 + w2) / (w1 / left + w2 / right)
        tangents[1:-1] = np.where(same_sign, harmonic, 0.0)
    k = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
    s = ((t - times[k]) / h[k])[:, None]
    hk = h[k][:, None]
    out = ((2 * s**3 - 3 * s**2 + 1) * values[k] + (s**3 - 2 * s**2 + s) * hk * tangents[k]
           + (-2 * s**3 + 3 * s**2) * values[k + 1] + (s**3 - s**2) * hk * tangents[k + 1])
    return out[0] if scalar else out


def load_plan(config: RigConfig, dataset_dir: Path, episode: int, *, pace: str = "recorded") -> ReplayPlan:
    if pace not in PACES:
        raise ReplayError(f"pace {pace!r}: allowed are {', '.join(PACES)}")
    info_path = dataset_dir / "meta" / "info.json"
    try:
        info = json.loads(info_path.read_text())
    except FileNotFoundError:
        raise ReplayError(f"{dataset_dir} is not a LeRobot dataset (no meta/info.json)") from None
    action = info.get("features", {}).get(ACTION_KEY)
    if action is None:
        raise ReplayError(f"{dataset_dir} has no 'action' feature")
    names = list(action.get("names") or [])
    if names != list(ACTION_NAMES):
        raise ReplayError(f"{dataset_dir}: action names {names} are not this robot's {list(ACTION_NAMES)}")
    try:
        data = read_episode(dataset_dir, episode)
    except IndexError:
        raise ReplayError(f"episode {episode} not found in {dataset_dir} ({info.get('total_episodes', 0)} "
                          "episodes)") from None
    actions = np.asarray(data.columns[ACTION_KEY], dtype=np.float64).reshape(data.length, -1)
    if not np.all(np.isfinite(actions)):
        bad = int(np.argwhere(~np.isfinite(actions))[0][0])
        raise ReplayError(f"episode {episode}: action of frame {bad} is not finite")
    recorded_s, recorded_source = episode_times(data.columns, data.length, data.fps)
    if pace == "recorded":
        times_s, time_source = recorded_s, recorded_source
    else:
        times_s, time_source = np.arange(data.length, dtype=np.float64) / data.fps, "frame_index/fps"
    safety = SafetyFilter(config.safety, config.gripper)
    joints = actions[:, :6]
    out_of_limits = int(np.count_nonzero(np.any((joints < safety.lo) | (joints > safety.hi), axis=1)))
    dt = np.diff(times_s)
    speeds = np.abs(np.diff(joints, axis=0)) / np.maximum(dt, 1e-9)[:, None] if len(dt) else np.zeros((0, 6))
    # Joint speed per control tick against the per-tick step limit.
    rate_limited = int(np.count_nonzero(np.any(speeds * config.period_s > safety.max_step, axis=1)))
    return ReplayPlan(dataset_dir, episode, int(info["fps"]), actions, times_s, pace, time_source,
                      float(recorded_s[-1]) if len(recorded_s) else 0.0, out_of_limits, rate_limited,
                      float(speeds.max()) if speeds.size else 0.0)


def play(config: RigConfig, plan: ReplayPlan, rig: Rig, *, clock=time.monotonic) -> dict:
    """Engage ramp to the first action, then one command per control tick (absolute deadlines),
    following the plan's actions at their times."""
    safety = SafetyFilter(config.safety, config.gripper)
    follower = rig.follower
    state = follower.state()
    if state.stale:
        raise ReplayError(f"follower feedback is stale ({state.stale_reason}); not moving")
    command = np.clip(np.asarray(state.joints_rad, dtype=np.float64), safety.lo, safety.hi)
    gripper = float(state.gripper_m)
    period = config.period_s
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
    measured, deviation = [], []
    start = deadline + period
    ticks = int(np.ceil(plan.duration_s / period)) + 1
    for tick in range(ticks):
        planned = plan.target(tick * period)
        command, gripper, _ = safety.apply(planned[:6], planned[6], command, gripper)
        follower.command(command, gripper)
        deviation.append(float(np.max(np.abs(command - np.clip(planned[:6], safety.lo, safety.hi)))))
        deadline = start + (tick + 1) * period
        time.sleep(max(0.0, deadline - clock()))
        state = follower.state()
        if state.stale:
            raise ReplayError(f"follower feedback lost during replay ({state.stale_reason}); stopped")
        measured.append(((tick + 1) * period, np.asarray(state.joints_rad, dtype=np.float64)))
    error, lag = tracking_error(plan, measured)
    final = float(np.max(np.abs(measured[-1][1] - plan.actions[-1, :6]))) if measured else 0.0
    return {"frames": len(plan.actions), "ticks": ticks, "max_tracking_error_rad": error, "lag_s": lag,
            "final_tracking_error_rad": final,
            "max_limit_deviation_rad": max(deviation) if deviation else 0.0}


MAX_LAG_S = 0.3
LAG_STEP_S = 0.005


def tracking_error(plan: ReplayPlan, measured: list[tuple[float, np.ndarray]]) -> tuple[float, float]:
    """How far the arm strayed from the recorded motion: the largest joint error against the plan
    delayed by the arm's own lag, with the lag (up to MAX_LAG_S) that makes it smallest. A servo's
    constant lag is not an error; a motion the limits slowed down falls ever further behind and is."""
    if not measured:
        return 0.0, 0.0
    times = np.array([t for t, _ in measured])
    joints = np.stack([q for _, q in measured])
    best = (np.inf, 0.0)
    for lag in np.arange(0.0, MAX_LAG_S + 1e-9, LAG_STEP_S):
        error = float(np.max(np.abs(joints - plan.target(times - lag)[:, :6])))
        if error < best[0]:
            best = (error, float(lag))
    return best


def describe(plan: ReplayPlan) -> list[str]:
    lines = [f"episode {plan.episode} of {plan.dataset_dir}: {len(plan.actions)} actions, played at the "
             f"{plan.pace} pace ({plan.time_source}): {plan.duration_s:.1f} s"
             + ("" if abs(plan.speed_up - 1.0) < 0.01 else
                f", {plan.speed_up:.1f}x the recorded {plan.recorded_duration_s:.1f} s"),
             f"  peak joint speed {plan.peak_joint_speed_rad_s:.2f} rad/s",
             f"  actions outside the joint limits (clamped): {plan.out_of_limits}",
             f"  control ticks above the per-tick step limit (spread out, the motion lags): {plan.rate_limited_steps}"]
    return lines


def run_replay(config: RigConfig, *, root: Path, name: str, episode: int, copy: str = "raw",
               pace: str = "recorded", dry_run: bool = False, assume_yes: bool = False, ask=input) -> int:
    dataset_dir = Path(root).expanduser() / name / copy
    try:
        plan = load_plan(config, dataset_dir, episode, pace=pace)
    except ReplayError as exc:
        print(f"error: {exc}")
        return 1
    for line in describe(plan):
        print(line)
    if dry_run:
        print("dry run: nothing moved")
        return 0
    if plan.speed_up > 1.01 and not config.simulated and not assume_yes:
        answer = ask(f"This plays {plan.speed_up:.1f}x faster than the operator moved (peak "
                     f"{plan.peak_joint_speed_rad_s:.2f} rad/s). Type 'yes' to move the arm: ")
        if answer.strip().lower() != "yes":
            print("not moved")
            return 1
    rig = Rig(config)
    try:
        rig.connect(follower_only=True)
        result = play(config, plan, rig)
    except ReplayError as exc:
        print(f"error: {exc}")
        return 1
    finally:
        rig.disconnect()
    print(f"replayed {result['frames']} actions in {result['ticks']} control ticks; max tracking error "
          f"{result['max_tracking_error_rad']:.4f} rad (the arm {result['lag_s'] * 1e3:.0f} ms behind), limits "
          f"moved the motion by up to {result['max_limit_deviation_rad']:.4f} rad")
    return 0
