"""The synthetic operator: deterministic, physically plausible, and with measurably different styles."""

from __future__ import annotations

import numpy as np
import pytest

from isr.kinematics import PiperKinematics
from sim_drivers.operator import (
    BUTTON_HOLD_S,
    PIPER_JOINT_LIMITS_RAD,
    STYLES,
    SyntheticOperator,
)

RATE_HZ = 200.0  # the leader driver polls at 200 Hz
PAUSE_SPEED_M_S = 0.01


@pytest.fixture(scope="module")
def kinematics() -> PiperKinematics:
    return PiperKinematics()


def _record(operator: SyntheticOperator, t0: float, t1: float, rate_hz: float = RATE_HZ):
    times = np.arange(t0, t1, 1.0 / rate_hz)
    samples = [operator.sample(t) for t in times]
    return (
        times,
        np.array([s.joints_rad for s in samples]),
        np.array([s.gripper for s in samples]),
        np.array([s.left_button for s in samples]),
        np.array([s.right_button for s in samples]),
    )


def _rising_edge_times(times: np.ndarray, pressed: np.ndarray) -> np.ndarray:
    return times[1:][np.diff(pressed.astype(int)) == 1]


@pytest.fixture(scope="module")
def two_rounds(kinematics):
    """Six episodes (each style twice) recorded at 200 Hz, with TCP speed per sample."""
    operator = SyntheticOperator(seed=11)
    end = operator.episode_schedule(5).stop_s + 1.0
    times, joints, gripper, left, right = _record(operator, 0.0, end)
    tcp = kinematics.ee_positions(joints)
    speed = np.linalg.norm(np.diff(tcp, axis=0), axis=1) * RATE_HZ
    return operator, times, joints, gripper, left, right, tcp, speed


def test_same_seed_same_motion_in_any_query_order():
    times = np.linspace(-1.0, 90.0, 400)
    first = SyntheticOperator(seed=7)
    second = SyntheticOperator(seed=7)
    forward = [first.sample(t) for t in times]
    backward = [second.sample(t) for t in times[::-1]][::-1]
    for a, b in zip(forward, backward):
        assert np.array_equal(a.joints_rad, b.joints_rad)
        assert (a.gripper, a.left_button, a.right_button) == (b.gripper, b.left_button, b.right_button)
    other = SyntheticOperator(seed=8)
    assert any(not np.allclose(a.joints_rad, other.sample(t).joints_rad) for a, t in zip(forward, times))


def test_planning_ahead_plans_the_next_cycle_while_this_one_plays_and_moves_the_same():
    ahead = SyntheticOperator(seed=5, duration_scale=0.3, plan_ahead=True)
    plain = SyntheticOperator(seed=5, duration_scale=0.3)
    ahead.sample(0.5)  # in the one planned cycle: the planner starts on the next
    assert ahead.planner is not None
    ahead.planner.join(30)
    assert ahead.planned_cycles == 2
    ahead.sample(0.6)  # the cycle played is no longer the last planned: nothing more is planned
    assert ahead.planner.ident is not None and not ahead.planner.is_alive() and ahead.planned_cycles == 2
    end = plain.episode_schedule(3).stop_s
    for t in np.linspace(0.0, end, 500):
        a, b = ahead.sample(float(t)), plain.sample(float(t))
        assert np.array_equal(a.joints_rad, b.joints_rad) and (a.gripper, a.right_button) == (b.gripper, b.right_button)
    if ahead.planner is not None:
        ahead.planner.join(30)
    assert [ahead.episode_schedule(k) for k in range(4)] == [plain.episode_schedule(k) for k in range(4)]


def test_every_inverse_kinematics_solve_of_a_plan_holds_the_step_lock():
    """The simulated rig passes its cameras' render lock: planning and rendering never interleave."""
    import threading

    class Watched:
        def __init__(self):
            self.lock, self.entries = threading.Lock(), 0

        def __enter__(self):
            assert self.lock.acquire(blocking=False), "a solve while the lock is held"
            self.entries += 1

        def __exit__(self, *exc):
            self.lock.release()

    watched = Watched()
    plain = SyntheticOperator(seed=4)
    operator = SyntheticOperator(seed=4, step_lock=watched)
    before = watched.entries
    window = operator.episode_schedule(2)  # plans three cycles
    assert watched.entries - before >= 3 * 4 and not watched.lock.locked()
    assert window == plain.episode_schedule(2)


def test_styles_cycle_and_episodes_have_realistic_lengths_and_gaps():
    operator = SyntheticOperator(seed=0, idle_s=3.0)
    previous_stop = None
    for k in range(9):
        window = operator.episode_schedule(k)
        assert window.index == k and window.style == operator.style_of(k) == STYLES[k % 3]
        assert 8.0 <= window.duration_s <= 32.0, window
        if previous_stop is not None:
            assert 3.0 <= window.start_s - previous_stop <= 4.0  # idle_s plus letting go of the leader
        previous_stop = window.stop_s
    assert operator.episode_schedule(0).start_s == pytest.approx(3.0)
    assert [w.index for w in operator.episodes_until(operator.episode_schedule(2).stop_s)] == [0, 1, 2]


def test_button_presses_give_exactly_two_rising_edges_per_episode(two_rounds):
    operator, times, _, _, left, right, _, _ = two_rounds
    edges = _rising_edge_times(times, right)
    assert len(edges) == 12
    for k in range(6):
        window = operator.episode_schedule(k)
        mine = edges[(edges >= window.start_s - 0.01) & (edges <= window.stop_s + 0.01)]
        assert len(mine) == 2
        assert mine[0] == pytest.approx(window.start_s, abs=1.5 / RATE_HZ)
        assert mine[1] == pytest.approx(window.stop_s, abs=1.5 / RATE_HZ)
        held = times[(times >= window.start_s) & (times < window.start_s + BUTTON_HOLD_S)]
        assert all(operator.sample(t).right_button for t in held)
        # The dead-man is held for the whole episode and released in between.
        during = (times >= window.start_s) & (times <= window.stop_s)
        assert left[during].all()
    gap = (times > operator.episode_schedule(0).stop_s + 1.0) & (times < operator.episode_schedule(1).start_s - 1.0)
    assert gap.any() and not left[gap].any()


def test_joint_limits_and_speeds_are_physically_plausible(two_rounds):
    _, _, joints, gripper, _, _, _, _ = two_rounds
    assert np.all(joints >= PIPER_JOINT_LIMITS_RAD[:, 0] + 0.05)
    assert np.all(joints <= PIPER_JOINT_LIMITS_RAD[:, 1] - 0.05)
    joint_speed = np.abs(np.diff(joints, axis=0)) * RATE_HZ
    assert joint_speed.max() < 2.0
    joint_acceleration = np.abs(np.diff(joint_speed, axis=0)) * RATE_HZ
    assert joint_acceleration.max() < 10.0  # smooth: no steps in velocity either
    assert np.all((gripper >= 0) & (gripper <= 1))
    assert np.abs(np.diff(gripper)).max() * RATE_HZ < 5.0
    assert gripper.min() < 0.7 and gripper.max() == 1.0  # it does close and open


def test_style_differences_are_measurable(two_rounds):
    operator, times, _, _, _, _, _, speed = two_rounds
    pause_fraction: dict[str, list[float]] = {s: [] for s in STYLES}
    peak_speed: dict[str, list[float]] = {s: [] for s in STYLES}
    duration: dict[str, list[float]] = {s: [] for s in STYLES}
    for k in range(6):
        window = operator.episode_schedule(k)
        inside = (times[:-1] >= window.start_s) & (times[:-1] < window.stop_s)
        pause_fraction[window.style].append(float(np.mean(speed[inside] < PAUSE_SPEED_M_S)))
        peak_speed[window.style].append(float(speed[inside].max()))
        duration[window.style].append(window.duration_s)
    mean = {name: {s: np.mean(v) for s, v in d.items()}
            for name, d in (("pause", pause_fraction), ("peak", peak_speed), ("duration", duration))}
    print(mean)
    assert mean["pause"]["hesitant"] > mean["pause"]["steady"] + 0.05
    assert mean["pause"]["hesitant"] > mean["pause"]["hurried"] + 0.05
    assert mean["peak"]["hurried"] > 1.5 * mean["peak"]["steady"]
    assert mean["peak"]["hurried"] > 1.5 * mean["peak"]["hesitant"]
    assert mean["duration"]["hurried"] < mean["duration"]["steady"] < mean["duration"]["hesitant"]


def test_grasp_and_place_poses_put_the_tcp_at_the_box(two_rounds, kinematics):
    operator, times, joints, gripper, _, _, tcp, _ = two_rounds
    closing = np.flatnonzero((gripper[:-1] >= 0.999) & (gripper[1:] < 0.999))
    opening = np.flatnonzero((gripper[:-1] <= 0.7) & (gripper[1:] > 0.7))
    for k in range(6):
        window = operator.episode_schedule(k)
        in_episode = lambda idx: idx[(times[idx] > window.start_s) & (times[idx] < window.stop_s)]  # noqa: E731
        grasp = in_episode(closing)[-1]  # after any hesitant half-squeeze, the real grasp
        release = in_episode(opening)[-1]
        assert np.allclose(tcp[grasp, :2], window.pick_xy, atol=0.005), (k, tcp[grasp])
        assert np.allclose(tcp[release, :2], window.place_xy, atol=0.005), (k, tcp[release])
        assert 0.02 <= tcp[grasp, 2] <= 0.06 and 0.02 <= tcp[release, 2] <= 0.06
        assert 0.25 <= np.hypot(*window.pick_xy) <= 0.40
    # Above the table everywhere, and within the reach the task needs.
    assert tcp[:, 2].min() > 0.02
    assert 0.15 < np.hypot(tcp[:, 0], tcp[:, 1]).max() < 0.45


def test_duration_scale_shortens_episodes_and_keeps_speeds_bounded():
    fast = SyntheticOperator(seed=2, duration_scale=0.3, idle_s=0.5)
    normal = SyntheticOperator(seed=2)
    for k in range(3):
        assert fast.episode_schedule(k).duration_s < 0.6 * normal.episode_schedule(k).duration_s
    times, joints, _, _, right = _record(fast, 0.0, fast.episode_schedule(2).stop_s + 0.5)
    assert np.abs(np.diff(joints, axis=0)).max() * RATE_HZ < 2.0
    assert len(_rising_edge_times(times, right)) == 6


def test_rest_pose_before_start_and_bad_arguments():
    operator = SyntheticOperator()
    before = operator.sample(-5.0)
    assert not before.left_button and not before.right_button and before.gripper == 1.0
    assert np.allclose(before.joints_rad, operator.sample(0.0).joints_rad)
    with pytest.raises(ValueError, match="style"):
        SyntheticOperator(styles=("sleepy",))
    with pytest.raises(ValueError, match="duration_scale"):
        SyntheticOperator(duration_scale=0)
    with pytest.raises(ValueError):
        operator.episode_schedule(-1)
