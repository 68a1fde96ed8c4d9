"""The safety filter and the engage ramp: the follower never jumps and never leaves its limits."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from app.config import load_config
from app.recording.mapping import EngageRamp, JointMapping, SafetyFilter

CONFIG = load_config()
SAFETY = SafetyFilter(CONFIG.safety, CONFIG.gripper)
MAPPING = JointMapping(CONFIG.mapping, CONFIG.gripper)
STEP = np.asarray(CONFIG.safety.max_step_rad)

joint_vectors = st.lists(st.floats(-10, 10, allow_nan=False), min_size=6, max_size=6).map(np.array)


def test_mapping_round_trip_and_gripper():
    follower = np.array([0.3, 1.2, -0.8, 0.2, -0.4, 1.0])
    assert np.allclose(MAPPING.follower_joints(MAPPING.leader_joints(follower)), follower)
    assert MAPPING.follower_gripper(1.0) == CONFIG.gripper.stroke_max_m
    assert MAPPING.follower_gripper(0.0) == CONFIG.gripper.stroke_min_m
    assert MAPPING.follower_gripper(7.0) == CONFIG.gripper.stroke_max_m  # out of range clipped


@settings(max_examples=200, deadline=None)
@given(target=joint_vectors, start=st.lists(st.floats(0, 1), min_size=6, max_size=6).map(np.array),
       gripper=st.floats(-1, 1))
def test_every_command_within_limits_and_step(target, start, gripper):
    previous = SAFETY.lo + start * (SAFETY.hi - SAFETY.lo)
    command, g, _ = SAFETY.apply(target, gripper, previous, 0.03)
    assert np.all(command >= SAFETY.lo) and np.all(command <= SAFETY.hi)
    assert np.all(np.abs(command - previous) <= STEP + 1e-12)
    assert CONFIG.gripper.stroke_min_m <= g <= CONFIG.gripper.stroke_max_m
    assert abs(g - 0.03) <= CONFIG.safety.gripper_max_step_m + 1e-12


def test_far_target_is_reached_gradually():
    previous = np.array([0.0, 0.5, -0.5, 0.0, 0.0, 0.0])
    target = np.array([2.0, 2.5, -2.5, 1.5, 1.0, 2.0])
    ticks = 0
    while not np.allclose(previous, target):
        command, _, report = SAFETY.apply(target, 0.0, previous, 0.0)
        assert np.all(np.abs(command - previous) <= STEP + 1e-12)
        previous = command
        ticks += 1
        assert ticks < 100
    assert ticks == int(np.ceil(np.max(np.abs(target - [0.0, 0.5, -0.5, 0, 0, 0]) / STEP)))


def test_non_finite_target_holds():
    previous = np.array([0.1, 1.0, -1.0, 0.0, 0.0, 0.0])
    command, g, report = SAFETY.apply(np.array([np.nan, 0, 0, 0, 0, 0]), 0.02, previous, 0.01)
    assert np.array_equal(command, previous) and g == 0.01 and report.clamped_joints == 6
    command, g, _ = SAFETY.apply(previous + 0.01, float("inf"), previous, 0.01)
    assert np.array_equal(command, previous)


def test_limit_clamp_reported():
    previous = SAFETY.hi - 0.01
    _, _, report = SAFETY.apply(SAFETY.hi + 1.0, 0.0, previous, 0.0)
    assert report.clamped_joints == 6


def test_engage_ramp_is_smooth_and_ends_at_leader():
    start = np.zeros(6)
    leader = np.array([0.5, 1.0, -1.0, 0.3, -0.2, 0.4])
    ramp = EngageRamp(start, 0.0, duration_s=2.0, t0=10.0)
    times = np.linspace(10.0, 12.0, 61)
    targets = np.array([ramp.target(leader, 0.05, t)[0] for t in times])
    assert np.allclose(targets[0], start) and np.allclose(targets[-1], leader)
    steps = np.abs(np.diff(targets, axis=0))
    assert steps[0].max() < 0.005 and steps[-1].max() < 0.005  # zero velocity at both ends
    assert np.all(np.diff(targets[:, 1]) >= -1e-12)  # monotone, no overshoot
    assert not ramp.finished(11.9) and ramp.finished(12.0)
