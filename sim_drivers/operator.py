"""A seeded synthetic demonstrator: the person holding the Alicia-D leader in the simulated rig.

It does a pick-and-place on the simulated table (reach, slow approach, grasp, lift, transit, place,
release, return) once per episode, pressing the leader's right button to start and stop recording
and holding the left (dead-man) button while it moves. Episodes cycle through operator styles:

- *steady*: even pacing, short dwells;
- *hesitant*: random pauses, stop-and-go moves, small back-and-forth corrections, a re-grasp;
- *hurried*: fast transits that overshoot and then correct.

These are exactly the pacing differences ISR is meant to standardize, so they must be visible in the
recorded data. Motions are planned in Piper joint space (a small IK on `PiperKinematics` turns the
table targets into joint waypoints) and interpolated with minimum-jerk segments; segment durations
are stretched whenever needed to keep every joint below `max_joint_speed_rad_s`.

`sample(t)` is a pure function of `t` for a given configuration: the schedule is planned lazily,
episode by episode, from per-episode random generators seeded with `(seed, episode)`.
"""

from __future__ import annotations

import bisect
import contextlib
import threading
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field

import numpy as np

from isr.kinematics import PiperKinematics
from sim_drivers.camera import DEFAULT_ZONES_XY, TABLE_Z_M

STYLES = ("steady", "hesitant", "hurried")

# Piper SDK joint limits (reference §3), rad; plans keep `joint_margin_rad` inside them.
PIPER_JOINT_LIMITS_RAD = np.array([
    [-2.6179938, 2.6179938],
    [0.0, 3.1415926],
    [-2.9670597, 0.0],
    [-1.7453292, 1.7453292],
    [-1.2217304, 1.2217304],
    [-2.0943951, 2.0943951],
])

BUTTON_HOLD_S = 0.15  # a deliberate press; a 100-200 Hz leader poll sees it as one rising edge
GRIP_ON_BEFORE_START_S = 0.5  # the hand takes the leader (dead-man) before pressing start
SETTLE_S = 0.4  # between a button press and the first/last motion
GRIP_OFF_AFTER_STOP_S = 0.5

# Heights of the tool-centre point above the table (m) at the task's waypoints.
HOME_TCP_M = np.array([0.22, 0.0, 0.22])
HOVER_Z_M = 0.13
GRASP_Z_M = 0.03  # the box centre is at 22.5 mm: the finger tips straddle its upper half
PLACE_Z_M = 0.035
TOOL_PITCH_RAD = 1.2  # tool axis this far below horizontal while working over the table
HOME_PITCH_RAD = 0.8


@dataclass(frozen=True)
class OperatorSample:
    """What the operator does with the leader at one instant, in FOLLOWER (Piper) joint space."""

    joints_rad: np.ndarray
    gripper: float  # openness 0..1, 1 = open (trigger released)
    left_button: bool  # dead-man, held while moving
    right_button: bool  # start/stop episode


@dataclass(frozen=True)
class EpisodeWindow:
    """One episode in operator time (seconds since the operator started)."""

    index: int
    style: str
    start_s: float  # rising edge of the start press
    stop_s: float  # rising edge of the stop press
    pick_xy: tuple[float, float]
    place_xy: tuple[float, float]

    @property
    def duration_s(self) -> float:
        return self.stop_s - self.start_s


@dataclass(frozen=True)
class StyleProfile:
    """How one kind of operator paces the task (durations in seconds before `duration_scale`)."""

    reach_s: float
    approach_s: float
    grip_s: float
    lift_s: float
    transit_s: float
    place_s: float
    retreat_s: float
    return_s: float
    dwell_s: tuple[float, float]
    closed_openness: float
    pause_probability: float = 0.0  # per segment: stop somewhere for a while
    pause_s: tuple[float, float] = (0.0, 0.0)
    hesitation_probability: float = 0.0  # per segment: stop part-way, then carry on
    corrections: tuple[int, int] = (0, 0)  # small back-and-forth moves before grasp and place
    correction_m: tuple[float, float] = (0.0, 0.0)
    regrasp_probability: float = 0.0
    overshoot_m: tuple[float, float] = (0.0, 0.0)  # past the target, then corrected
    max_speed_fraction: float = 0.6  # of max_joint_speed_rad_s


STYLE_PROFILES: dict[str, StyleProfile] = {
    "steady": StyleProfile(
        reach_s=2.2, approach_s=1.6, grip_s=0.8, lift_s=1.3, transit_s=2.4, place_s=1.5,
        retreat_s=1.0, return_s=2.2, dwell_s=(0.2, 0.45), closed_openness=0.55,
    ),
    "hesitant": StyleProfile(
        reach_s=2.4, approach_s=2.0, grip_s=0.9, lift_s=1.4, transit_s=2.6, place_s=1.8,
        retreat_s=1.1, return_s=2.3, dwell_s=(0.15, 0.4), closed_openness=0.58,
        pause_probability=0.4, pause_s=(0.6, 1.6), hesitation_probability=0.4,
        corrections=(1, 2), correction_m=(0.01, 0.022), regrasp_probability=0.4,
        max_speed_fraction=0.45,
    ),
    "hurried": StyleProfile(
        reach_s=1.2, approach_s=0.9, grip_s=0.4, lift_s=0.7, transit_s=1.2, place_s=0.8,
        retreat_s=0.6, return_s=1.2, dwell_s=(0.05, 0.15), closed_openness=0.45,
        overshoot_m=(0.03, 0.05), max_speed_fraction=1.0,
    ),
}


def minimum_jerk(s: np.ndarray | float) -> np.ndarray | float:
    """The quintic 10s³ − 15s⁴ + 6s⁵: zero velocity and acceleration at both ends."""
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


class _TaskIK:
    """Joint angles for a TCP position and a tool pitch below horizontal, with J4 and J6 given.
    Gauss-Newton on (J1, J2, J3, J5) with a finite-difference Jacobian: cheap, and exact enough
    (sub-millimetre) for waypoints that are then checked against the joint limits."""

    def __init__(self, kinematics: PiperKinematics) -> None:
        self.kinematics = kinematics
        self.free = np.array([0, 1, 2, 4])

    def _task(self, q: np.ndarray) -> np.ndarray:
        pose = self.kinematics.ee_poses(q)
        axis = pose[:3, 2]
        pitch = np.arctan2(-axis[2], np.hypot(axis[0], axis[1]))
        return np.array([*pose[:3, 3], pitch])

    def solve(self, tcp_m: np.ndarray, pitch_rad: float, j4: float, j6: float, seed_q: np.ndarray) -> np.ndarray:
        target = np.array([*tcp_m, pitch_rad])
        q = np.array(seed_q, dtype=np.float64)
        q[0] = np.arctan2(tcp_m[1], tcp_m[0])  # a good start: J1 points the arm at the target
        q[3], q[5] = j4, j6
        for _ in range(40):
            current = self._task(q)
            error = target - current
            if np.max(np.abs(error[:3])) < 2e-5 and abs(error[3]) < 1e-4:
                return q
            jacobian = np.empty((4, 4))
            for column, joint in enumerate(self.free):
                probe = q.copy()
                probe[joint] += 1e-6
                jacobian[:, column] = (self._task(probe) - current) / 1e-6
            q[self.free] += np.linalg.lstsq(jacobian, error, rcond=None)[0]
        raise ValueError(f"no IK solution for TCP {np.round(tcp_m, 3)} at pitch {pitch_rad:.2f} rad")


@dataclass
class _Cycle:
    """Planned knots of one cycle (idle, episode, rest) in absolute operator time."""

    window: EpisodeWindow
    begin_s: float
    end_s: float
    knot_times: np.ndarray  # (K,)
    knot_values: np.ndarray  # (K, 7): six joints (rad) + gripper openness
    grip_on_s: float
    grip_off_s: float


@dataclass
class _Plan:
    """Knots being appended while an episode is planned (times relative to motion start)."""

    times: list[float] = field(default_factory=list)
    values: list[np.ndarray] = field(default_factory=list)

    @property
    def now(self) -> float:
        return self.times[-1]

    @property
    def last(self) -> np.ndarray:
        return self.values[-1]

    def add(self, duration: float, value: np.ndarray) -> None:
        self.times.append(self.now + duration)
        self.values.append(np.asarray(value, dtype=np.float64))


class SyntheticOperator:
    """Seeded synthetic demonstrator for the simulated rig.

    `sample(t)` gives the leader's state at operator time `t` (seconds since the operator started,
    on a clock the caller owns). Episode `k` uses style `styles[k % len(styles)]`; `episode_schedule(k)`
    says when its start and stop presses happen. `duration_scale` multiplies every motion and pause
    (0.3 gives ~4 s episodes for tests); the joint speed limit still applies, so very small scales
    are stretched back where a move would be too fast. With `plan_ahead`, sampling the last planned
    cycle plans the next one on a thread of its own (the simulated rig's leader stream samples it);
    the motion is the same either way. Each inverse-kinematics solve of a plan (about 1 ms) holds
    `step_lock`: the simulated rig passes its cameras' render lock, so planning never shares the
    interpreter with a render (interleaved, the two took turns on the lock each millisecond and a
    frame came 30 ms late).
    """

    def __init__(
        self,
        styles: Sequence[str] = STYLES,
        seed: int = 0,
        *,
        idle_s: float = 4.0,
        duration_scale: float = 1.0,
        max_joint_speed_rad_s: float = 1.8,
        joint_margin_rad: float = 0.1,
        tremor_rad: float = 0.0002,
        zones_xy: Sequence[tuple[float, float]] = DEFAULT_ZONES_XY,
        table_z_m: float = TABLE_Z_M,
        kinematics: PiperKinematics | None = None,
        plan_ahead: bool = False,
        step_lock: AbstractContextManager | None = None,
    ) -> None:
        styles = tuple(styles)
        if not styles:
            raise ValueError("styles must name at least one style")
        unknown = [s for s in styles if s not in STYLE_PROFILES]
        if unknown:
            raise ValueError(f"unknown operator style(s) {unknown}; known: {list(STYLE_PROFILES)}")
        if not idle_s >= 0:
            raise ValueError(f"idle_s must be >= 0 s, got {idle_s!r}")
        if not duration_scale > 0:
            raise ValueError(f"duration_scale must be > 0, got {duration_scale!r}")
        if not 0 < max_joint_speed_rad_s <= 3.0:
            raise ValueError(f"max_joint_speed_rad_s must be in (0, 3] rad/s, got {max_joint_speed_rad_s!r}")
        if len(zones_xy) < 2:
            raise ValueError("zones_xy needs two places to move the box between")
        self.styles = styles
        self.seed = int(seed)
        self.idle_s = float(idle_s)
        self.duration_scale = float(duration_scale)
        self.max_joint_speed_rad_s = float(max_joint_speed_rad_s)
        self.joint_margin_rad = float(joint_margin_rad)
        self.tremor_rad = float(tremor_rad)
        self.zones_xy = tuple((float(x), float(y)) for x, y in zones_xy)
        self.table_z_m = float(table_z_m)
        self.kinematics = kinematics if kinematics is not None else PiperKinematics()
        self._ik = _TaskIK(self.kinematics)
        self.home_q = self._ik.solve(HOME_TCP_M + (0, 0, table_z_m), HOME_PITCH_RAD, 0.0, 0.0,
                                     np.array([0.0, 1.0, -1.0, 0.0, 0.8, 0.0]))
        self._check_limits(self.home_q, "home")
        self.plan_ahead = bool(plan_ahead)
        self._step_lock = step_lock if step_lock is not None else contextlib.nullcontext()
        self._cycles: list[_Cycle] = []
        self._cycle_begins: list[float] = []
        self._lock = threading.Lock()  # the planned cycles
        self._planning = threading.Lock()  # one planner at a time: the IK's solver data is not shared
        self.planner: threading.Thread | None = None  # the latest plan-ahead thread (tests join it)
        tremor_rng = np.random.default_rng([self.seed, 1_000_003])
        self._tremor_freq_hz = tremor_rng.uniform(4.0, 9.0, size=(2, 6))
        self._tremor_phase = tremor_rng.uniform(0, 2 * np.pi, size=(2, 6))

    # ------------------------------------------------------------------ public API
    def style_of(self, k: int) -> str:
        return self.styles[k % len(self.styles)]

    def episode_schedule(self, k: int) -> EpisodeWindow:
        if k < 0:
            raise ValueError(f"episode index must be >= 0, got {k}")
        while True:
            with self._lock:
                if len(self._cycles) > k:
                    return self._cycles[k].window
            self._plan_until(lambda: len(self._cycles) > k)

    def episodes_until(self, t: float) -> list[EpisodeWindow]:
        """Every episode whose stop press happens at or before operator time `t`."""
        windows = []
        k = 0
        while (window := self.episode_schedule(k)).stop_s <= t:
            windows.append(window)
            k += 1
        return windows

    def sample(self, t: float) -> OperatorSample:
        t = float(t)
        if t < 0:
            return OperatorSample(self.home_q.copy(), 1.0, False, False)
        cycle = self._cycle_at(t)
        window = cycle.window
        times, values = cycle.knot_times, cycle.knot_values
        k = int(np.searchsorted(times, t, side="right")) - 1
        if k < 0:
            value = values[0]
        elif k >= len(times) - 1:
            value = values[-1]
        else:
            s = (t - times[k]) / (times[k + 1] - times[k])
            value = values[k] + (values[k + 1] - values[k]) * minimum_jerk(s)
        joints = value[:6] + self._tremor(t, cycle)
        right = (window.start_s <= t < window.start_s + BUTTON_HOLD_S) or (
            window.stop_s <= t < window.stop_s + BUTTON_HOLD_S
        )
        left = cycle.grip_on_s <= t < cycle.grip_off_s
        return OperatorSample(joints, float(np.clip(value[6], 0.0, 1.0)), left, right)

    @property
    def planned_cycles(self) -> int:
        with self._lock:
            return len(self._cycles)

    # ------------------------------------------------------------------ time lookup
    def _cycle_at(self, t: float) -> _Cycle:
        def covered() -> bool:
            return bool(self._cycles) and self._cycles[-1].end_s > t

        while True:
            with self._lock:
                if covered():
                    cycle = self._cycles[bisect.bisect_right(self._cycle_begins, t) - 1]
                    last_planned = len(self._cycles) if cycle is self._cycles[-1] else None
                    break
            self._plan_until(covered)
        if self.plan_ahead and last_planned is not None and not self._planning.locked():
            self._start_planner(last_planned)
        return cycle

    def _start_planner(self, count: int) -> None:
        """Plans the next cycle on a thread of its own while this one plays: planning is 6-20 ms of
        inverse kinematics, which the caller (the simulated leader's stream) would otherwise spend
        between two samples at every cycle boundary. The thread keeps the caller's scheduling (a
        SCHED_FIFO device thread's in the sim-rig): an ordinary thread can be preempted while it holds
        the interpreter lock, and every device thread of the process then waits for it (the follower's
        feedback stream stalled 260-380 ms that way on a loaded machine)."""
        with self._lock:
            if self.planner is not None and self.planner.is_alive():
                return
            planner = self.planner = threading.Thread(target=self._plan_until, args=(lambda: len(self._cycles) > count,),
                                                      name="operator-planner", daemon=True)
        planner.start()

    def _plan_until(self, done: Callable[[], bool]) -> None:
        """Plans cycles until ``done()`` (checked under the cycles' lock), one planner at a time; the
        cycles' lock is not held while planning, so sampling a planned cycle never waits for it."""
        with self._planning:
            while True:
                with self._lock:
                    if done():
                        return
                    previous = self._cycles[-1] if self._cycles else None
                    k = len(self._cycles)
                cycle = self._next_cycle(k, previous)
                with self._lock:
                    self._cycles.append(cycle)
                    self._cycle_begins.append(cycle.begin_s)

    def _tremor(self, t: float, cycle: _Cycle) -> np.ndarray:
        """A hand on the leader is never perfectly still; off the leader it is (no tremor)."""
        if self.tremor_rad <= 0:
            return np.zeros(6)
        ramp = 0.3
        envelope = min(max((t - cycle.grip_on_s) / ramp, 0.0), max((cycle.grip_off_s - t) / ramp, 0.0), 1.0)
        if envelope <= 0:
            return np.zeros(6)
        envelope = float(minimum_jerk(envelope))
        wave = np.sin(2 * np.pi * self._tremor_freq_hz * t + self._tremor_phase).sum(axis=0) / 2
        return self.tremor_rad * envelope * wave

    # ------------------------------------------------------------------ planning
    def _check_limits(self, q: np.ndarray, what: str) -> None:
        low = PIPER_JOINT_LIMITS_RAD[:, 0] + self.joint_margin_rad
        high = PIPER_JOINT_LIMITS_RAD[:, 1] - self.joint_margin_rad
        bad = np.flatnonzero((q < low) | (q > high))
        if bad.size:
            joints = ", ".join(f"J{i + 1}={q[i]:.3f}" for i in bad)
            raise ValueError(f"planned {what} pose is outside the joint limits (with margin): {joints}")

    def _next_cycle(self, k: int, previous: _Cycle | None) -> _Cycle:
        begin = previous.end_s if previous is not None else 0.0
        style = self.style_of(k)
        profile = STYLE_PROFILES[style]
        rng = np.random.default_rng([self.seed, k])
        # The box sits where the previous episode put it; this one takes it to the other zone.
        zone_from = k % 2
        if k == 0:
            pick_xy = np.array(self.zones_xy[0])
        else:
            pick_xy = np.array(previous.window.place_xy)
        place_xy = np.array(self.zones_xy[1 - zone_from]) + rng.uniform(-0.015, 0.015, size=2)

        plan = _Plan(times=[0.0], values=[np.append(self.home_q, 1.0)])
        self._plan_task(plan, profile, rng, pick_xy, place_xy)

        start_s = begin + self.idle_s
        motion_start = start_s + SETTLE_S
        stop_s = motion_start + plan.now + SETTLE_S
        end_s = stop_s + GRIP_OFF_AFTER_STOP_S
        # Hold the home pose from the cycle's begin to its end (knots at both ends).
        times = np.array([begin, *(motion_start + np.array(plan.times)), end_s])
        values = np.array([plan.values[0], *plan.values, plan.values[-1]])
        window = EpisodeWindow(k, style, start_s, stop_s, (float(pick_xy[0]), float(pick_xy[1])),
                               (float(place_xy[0]), float(place_xy[1])))
        return _Cycle(window, begin, end_s, times, values, grip_on_s=start_s - GRIP_ON_BEFORE_START_S, grip_off_s=end_s)

    def _pose(self, xyz: np.ndarray, pitch: float, wrist: tuple[float, float], seed_q: np.ndarray,
              what: str) -> np.ndarray:
        with self._step_lock:
            q = self._ik.solve(np.asarray(xyz, dtype=np.float64), pitch, wrist[0], wrist[1], seed_q)
        self._check_limits(q, what)
        return q

    def _move(self, plan: _Plan, q: np.ndarray, nominal_s: float, profile: StyleProfile,
              rng: np.random.Generator, gripper: float | None = None, interruptible: bool = True) -> None:
        """Append a minimum-jerk move to joint pose `q`, with the style's pauses and hesitations."""
        start = plan.last
        target = np.append(q, start[6] if gripper is None else gripper)
        if interruptible and rng.random() < profile.hesitation_probability:
            # Stop part-way, as if unsure, then finish the move.
            fraction = rng.uniform(0.4, 0.7)
            middle = start + (target - start) * fraction
            self._segment(plan, middle, nominal_s * fraction, profile)
            plan.add(self.duration_scale * rng.uniform(0.3, 0.9), middle)
            self._segment(plan, target, nominal_s * (1 - fraction), profile)
        else:
            self._segment(plan, target, nominal_s, profile)
        if interruptible and rng.random() < profile.pause_probability:
            plan.add(self.duration_scale * rng.uniform(*profile.pause_s), target)

    def _segment(self, plan: _Plan, target: np.ndarray, nominal_s: float, profile: StyleProfile) -> None:
        # Minimum-jerk peaks at 1.875 x the mean speed; stretch the move so no joint exceeds the limit.
        speed_limit = self.max_joint_speed_rad_s * profile.max_speed_fraction
        joint_travel = float(np.max(np.abs(target[:6] - plan.last[:6])))
        duration = max(nominal_s * self.duration_scale, 1.875 * joint_travel / speed_limit, 0.05)
        plan.add(duration, target)

    def _dwell(self, plan: _Plan, profile: StyleProfile, rng: np.random.Generator) -> None:
        plan.add(self.duration_scale * rng.uniform(*profile.dwell_s), plan.last)

    def _plan_task(self, plan: _Plan, p: StyleProfile, rng: np.random.Generator,
                   pick_xy: np.ndarray, place_xy: np.ndarray) -> None:
        table = self.table_z_m
        pitch = TOOL_PITCH_RAD + rng.uniform(-0.05, 0.05)
        wrist = (rng.uniform(-0.08, 0.08), rng.uniform(-0.2, 0.2))  # a person never holds J4/J6 at 0
        seed_q = self.home_q
        hover_pick = np.array([*pick_xy, table + HOVER_Z_M])
        grasp = np.array([*pick_xy, table + GRASP_Z_M])
        hover_place = np.array([*place_xy, table + HOVER_Z_M])
        place = np.array([*place_xy, table + PLACE_Z_M])

        def pose(xyz, what):
            return self._pose(xyz, pitch, wrist, seed_q, what)

        # Reach above the box (hurried: overshoot past it along the direction of travel, then correct).
        self._reach(plan, p, rng, HOME_TCP_M[:2], hover_pick, pose, p.reach_s, "reach")
        self._dwell(plan, p, rng)

        # Slow approach, with a hesitant operator's small corrections just above the box.
        self._corrections(plan, p, rng, grasp + (0, 0, 0.025), pose)
        self._move(plan, pose(grasp, "grasp"), p.approach_s, p, rng, interruptible=False)
        self._dwell(plan, p, rng)

        # Grasp: close the trigger (hesitant: close part-way, let go, then close properly).
        if rng.random() < p.regrasp_probability:
            self._move(plan, plan.last[:6], p.grip_s * 0.6, p, rng, gripper=0.8, interruptible=False)
            self._move(plan, plan.last[:6], p.grip_s * 0.6, p, rng, gripper=1.0, interruptible=False)
            self._dwell(plan, p, rng)
        self._move(plan, plan.last[:6], p.grip_s, p, rng, gripper=p.closed_openness + rng.uniform(-0.03, 0.03),
                   interruptible=False)
        self._dwell(plan, p, rng)

        # Lift, transit to the other zone, and put the box down.
        self._move(plan, pose(hover_pick + (0, 0, 0.01), "lift"), p.lift_s, p, rng)
        self._reach(plan, p, rng, pick_xy, hover_place, pose, p.transit_s, "transit")
        self._dwell(plan, p, rng)
        self._corrections(plan, p, rng, place + (0, 0, 0.025), pose)
        self._move(plan, pose(place, "place"), p.place_s, p, rng, interruptible=False)
        self._dwell(plan, p, rng)

        # Release, back off, and return home.
        self._move(plan, plan.last[:6], p.grip_s, p, rng, gripper=1.0, interruptible=False)
        self._dwell(plan, p, rng)
        self._move(plan, pose(hover_place, "retreat"), p.retreat_s, p, rng)
        self._move(plan, self.home_q, p.return_s, p, rng)

    def _reach(self, plan: _Plan, p: StyleProfile, rng: np.random.Generator, from_xy: np.ndarray,
               target_xyz: np.ndarray, pose, nominal_s: float, what: str) -> None:
        """A large move to `target_xyz`; hurried operators overshoot it (past it along the direction
        of travel, and a little low) and then come back with a short correction."""
        target_q = pose(target_xyz, what)
        if p.overshoot_m[1] <= 0:
            self._move(plan, target_q, nominal_s, p, rng)
            return
        direction = target_xyz[:2] - np.asarray(from_xy, dtype=np.float64)
        norm = float(np.linalg.norm(direction))
        direction = direction / norm if norm > 1e-6 else np.array([1.0, 0.0])
        past = target_xyz + np.array([*(direction * rng.uniform(*p.overshoot_m)), -rng.uniform(0.01, 0.03)])
        self._move(plan, pose(past, f"{what} overshoot"), nominal_s, p, rng)
        self._move(plan, target_q, rng.uniform(0.35, 0.55), p, rng, interruptible=False)

    def _corrections(self, plan: _Plan, p: StyleProfile, rng: np.random.Generator,
                     above_xyz: np.ndarray, pose) -> None:
        """Hesitant: nudge the gripper back and forth above the target before committing."""
        count = int(rng.integers(p.corrections[0], p.corrections[1] + 1)) if p.corrections[1] > 0 else 0
        if count == 0:
            return
        self._move(plan, pose(above_xyz, "correction"), 0.6, p, rng, interruptible=False)
        for i in range(count):
            angle = rng.uniform(0, 2 * np.pi)
            offset = rng.uniform(*p.correction_m) * np.array([np.cos(angle), np.sin(angle), 0.0])
            if i % 2:
                offset[2] = rng.uniform(0.005, 0.015)  # and up a little, then down again
            self._move(plan, pose(above_xyz + offset, "correction"), 0.6, p, rng, interruptible=False)
            self._dwell(plan, p, rng)
        self._move(plan, pose(above_xyz, "correction"), 0.5, p, rng, interruptible=False)
