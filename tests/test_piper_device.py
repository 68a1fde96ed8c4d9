"""End to end: the real Piper driver against SimPiper on a python-can virtual bus."""

from __future__ import annotations

import itertools
import math
import time

import can
import numpy as np
import pytest

from drivers.piper import Piper, PiperBusError, PiperConfig, PiperEnableError, codec
from drivers.piper.device import PiperFirmwareError
from drivers.piper.limits import JOINT_LIMITS_RAD
from sim_drivers.piper import SimPiper, flange_pose

_channel_numbers = itertools.count()

# Sine-following bounds (rad, worst joint per sample): after removing the best constant lag,
# measured joints stay this close to the commanded path. The sim lags by its servo time constant
# (50 ms) plus half a 30 Hz period; on an idle machine the max error is ~0.01 rad.
TRACKING_MEDIAN_BOUND_RAD = 0.01
TRACKING_P90_BOUND_RAD = 0.03
START_POSE = np.array([0.0, 1.2, -1.2, 0.0, 0.0, 0.0])


def unique_channel(name: str) -> str:
    return f"test-piper-{name}-{next(_channel_numbers)}-{time.monotonic_ns()}"


def wait_until(predicate, timeout_s: float = 2.0, interval_s: float = 0.005) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)
    return bool(predicate())


def make_config(channel: str, **overrides) -> PiperConfig:
    values = dict(interface="virtual", channel=channel, rate_window_s=0.25, firmware_timeout_s=0.5, enable_timeout_s=1.0)
    values.update(overrides)
    return PiperConfig(**values)


@pytest.fixture
def rig(request):
    """(sim, piper) connected on a fresh channel; the piper is connected but not enabled."""
    channel = unique_channel(request.node.name[:20])
    sim_kwargs = getattr(request, "param", {}) or {}
    sim = SimPiper(channel=channel, **sim_kwargs).start()
    piper = Piper(make_config(channel))
    piper.connect()
    yield sim, piper
    piper.disconnect()
    sim.stop()


def hold_and_reach(piper: Piper, target: np.ndarray, gripper_m: float = 0.0, tolerance: float = 2e-3, timeout_s: float = 3.0) -> None:
    """Stream the same command at ~100 Hz until the follower reports it reached the target and stopped."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        piper.command(target, gripper_m)
        state = piper.wait_for_state(lambda s: s.joints_t_monotonic > time.monotonic() - 0.002, 0.02)
        if state is not None and state.motion_status == 0 and np.max(np.abs(state.joints_rad - target)) < tolerance:
            return
        time.sleep(0.01)
    raise AssertionError(f"did not reach {target}: at {piper.state().joints_rad}")


# --- connect, firmware, rates ------------------------------------------------------------------------
def test_connect_reads_firmware_and_feedback_streams_at_reference_rates(rig):
    sim, piper = rig
    assert piper.firmware == "S-V1.8-8"
    assert piper.hardware == "H-V1.2-1"
    assert piper.firmware_info.software_version == (1, 8, 8)
    assert wait_until(lambda: not piper.state().stale)
    fast = [codec.ID_ARM_STATUS, *codec.END_POSE_IDS, *codec.JOINT_FEEDBACK_IDS, codec.ID_GRIPPER_FEEDBACK, *codec.HIGH_SPEED_IDS]

    def reference_rates(rates: dict) -> bool:
        # The estimate settles once full rate windows have passed: 200 Hz and 40 Hz streams.
        return (all(170 <= rates.get(i, 0) <= 230 for i in fast)
                and all(32 <= rates.get(i, 0) <= 48 for i in codec.LOW_SPEED_IDS))

    assert wait_until(lambda: reference_rates(piper.state().rates_hz), 3.0), piper.state().rates_hz
    # The firmware reply came once, at connect; the feedback keeps streaming.
    assert wait_until(lambda: piper.state().rx_age_s[codec.ID_FIRMWARE] > 0.3, 2.0)
    state = piper.state()
    assert state.enabled_mask == 0 and state.ctrl_mode == 0
    assert max(state.rx_age_s[i] for i in fast) < 0.1
    assert state.t_monotonic == state.joints_t_monotonic  # receipt time, like LeaderSample.t_monotonic
    assert 0 <= state.snapshot_t_monotonic - state.t_monotonic < 0.1
    # Rest pose feedback, including the flange pose the sim computes from the SDK DH model.
    np.testing.assert_allclose(state.joints_rad, 0.0, atol=1e-9)
    x, y, z, rx, ry, rz = state.flange_pose
    assert (x, y, z) == pytest.approx((0.056128, 0.0, 0.213266), abs=2e-6)
    assert ry == pytest.approx(math.radians(85), abs=1e-4)
    stats = piper.stats()
    assert stats.malformed_frames == stats.unknown_frames == stats.listener_errors == 0


def test_sim_flange_pose_matches_the_reference_vectors():
    x, y, z, rx, ry, rz = flange_pose([0.2, 0.2, -0.2, 0.3, -0.2, 0.5])
    assert (x * 1000, y * 1000, z * 1000) == pytest.approx((65.854, 7.898, 285.650), abs=0.01)
    assert np.degrees([rx, ry, rz]) == pytest.approx((68.511, 41.469, 83.347), abs=0.01)


@pytest.mark.parametrize("rig", [{"answer_firmware": False}], indirect=True)
def test_firmware_timeout_is_reported_not_fatal(rig):
    sim, piper = rig
    assert piper.firmware == "unknown"
    assert piper.stats().firmware_timeouts == 1
    strict = Piper(make_config(sim.channel, require_firmware=True, firmware_timeout_s=0.1))
    with pytest.raises(PiperFirmwareError, match="0x4AF"):
        strict.connect()
    assert not strict.is_connected


def test_context_manager_connects_and_disconnects():
    channel = unique_channel("ctx")
    with SimPiper(channel=channel) as sim, Piper(make_config(channel)) as piper:
        assert piper.is_connected and piper.firmware == "S-V1.8-8"
        assert sim.stats().commands_received >= 1
    assert not piper.is_connected
    assert piper.state().stale and "not connected" in piper.state().stale_reason


# --- enable ---------------------------------------------------------------------------------------------
def test_commands_are_ignored_before_enable(rig):
    sim, piper = rig
    target = START_POSE
    for _ in range(5):
        piper.command(target, 0.03)
    assert wait_until(lambda: sim.stats().ignored_motion_commands >= 15)  # 3 joint frames per cycle
    assert wait_until(lambda: piper.state().ctrl_mode == 1)  # the mode frame itself is accepted and echoed
    np.testing.assert_allclose(sim.joints_rad, 0.0)
    assert sim.gripper_m == 0.0


def test_enable_confirms_all_six_motors_and_the_gripper(rig):
    sim, piper = rig
    piper.enable()
    state = piper.state()
    assert state.all_enabled and state.enabled_mask == 0b111111
    assert state.gripper_enabled
    assert piper.stats().enable_frames_sent >= 2
    assert sim.status().enabled_mask == 0b111111


def test_stuck_motor_makes_enable_fail_naming_motor_3(rig):
    sim, piper = rig
    sim.inject("stuck_motor", motor=3)
    with pytest.raises(PiperEnableError, match=r"motor\(s\) 3 did not enable") as excinfo:
        piper.enable(timeout_s=0.3)
    assert excinfo.value.missing_motors == (3,)
    assert piper.state().enabled_mask == 0b111011
    sim.inject("clear")
    piper.enable(timeout_s=0.5)
    assert piper.state().all_enabled


def test_disable_drops_all_enable_bits(rig):
    sim, piper = rig
    piper.enable()
    piper.disable()
    assert piper.wait_for_state(lambda s: s.enabled_mask == 0, 1.0) is not None


# --- following --------------------------------------------------------------------------------------------
def test_follows_a_sine_trajectory_at_30hz(rig):
    sim, piper = rig
    piper.enable()
    hold_and_reach(piper, START_POSE, 0.035)
    amplitude = np.array([0.3, 0.3, 0.3, 0.3, 0.3, 0.3])
    phase = np.arange(6) * 0.4
    frequency_hz, period_s, duration_s = 0.5, 1 / 30, 2.0

    def target(t: float) -> tuple[np.ndarray, float]:
        s = np.sin(2 * math.pi * frequency_hz * t + phase) - np.sin(phase)  # starts at START_POSE
        return START_POSE + amplitude * s, 0.035 + 0.02 * math.sin(2 * math.pi * frequency_hz * t)

    commands: list[tuple[float, np.ndarray, float]] = []
    measured: list[tuple[float, np.ndarray, float]] = []
    start = time.monotonic()
    deadline = start
    while (now := time.monotonic()) - start < duration_s:
        q, g = target(now - start)
        assert piper.command(q, g)
        commands.append((piper.last_command().t_monotonic, q, g))
        state = piper.state()
        measured.append((state.joints_t_monotonic, state.joints_rad, state.gripper_m))
        deadline += period_s
        time.sleep(max(0.0, deadline - time.monotonic()))
    assert not piper.state().stale
    assert piper.stats().clamped_commands == 0

    cmd_t = np.array([c[0] for c in commands])
    cmd_q = np.array([c[1] for c in commands])
    cmd_g = np.array([c[2] for c in commands])
    meas_t = np.array([m[0] for m in measured])
    meas_q = np.array([m[1] for m in measured])
    meas_g = np.array([m[2] for m in measured])
    # Judge the driver + arm, not the shared test machine: skip the start-up transient and any
    # sample within 0.25 s (5 time constants) after this loop itself stalled for > 1.5 periods.
    stalls = cmd_t[1:][np.diff(cmd_t) > 1.5 * period_s]
    clean = (meas_t - start > 0.5) & ~np.array([np.any((stalls <= t) & (stalls > t - 0.25)) for t in meas_t])
    assert clean.sum() >= 20, f"too few undisturbed samples ({clean.sum()}); machine overloaded?"

    def errors_at_lag(lag: float) -> tuple[np.ndarray, np.ndarray]:
        # The commanded path (interpolated between the 30 Hz commands) as it was `lag` earlier.
        wanted_q = np.stack([np.interp(meas_t - lag, cmd_t, cmd_q[:, j]) for j in range(6)], axis=1)
        wanted_g = np.interp(meas_t - lag, cmd_t, cmd_g)
        return np.max(np.abs(meas_q - wanted_q), axis=1)[clean], np.abs(meas_g - wanted_g)[clean]

    lags = np.arange(0.0, 0.15, 0.005)
    medians = [float(np.median(errors_at_lag(lag)[0])) for lag in lags]
    best_lag = float(lags[int(np.argmin(medians))])
    joint_err = errors_at_lag(best_lag)[0]
    # The gripper is rate limited, not a servo, so it has its own (shorter) lag.
    gripper_err = min((errors_at_lag(lag)[1] for lag in lags), key=np.median)
    p90, worst = float(np.percentile(joint_err, 90)), float(np.max(joint_err))
    print(
        f"\nsine tracking ({clean.sum()} of {len(meas_t)} samples): raw median error {medians[0]:.4f} rad; "
        f"lag {best_lag * 1000:.0f} ms -> median {np.median(joint_err):.4f}, p90 {p90:.4f}, max {worst:.4f} rad; "
        f"gripper median {np.median(gripper_err) * 1000:.2f} mm"
    )
    assert best_lag <= 0.1
    assert np.median(joint_err) < TRACKING_MEDIAN_BOUND_RAD
    assert p90 < TRACKING_P90_BOUND_RAD
    assert np.median(gripper_err) < 0.001


def test_command_to_feedback_latency_is_measurable(rig):
    sim, piper = rig
    piper.enable()
    hold_and_reach(piper, START_POSE)
    step = START_POSE + np.array([0.1, 0, 0, 0, 0, 0])
    latencies = []
    for _ in range(5):
        before = piper.state().joints_rad[0]
        piper.command(step if before < 0.05 else START_POSE, 0.0)
        sent = piper.last_command().t_monotonic
        moved = piper.wait_for_state(lambda s: s.joints_t_monotonic > sent and abs(s.joints_rad[0] - before) > 1e-4, 0.5)
        assert moved is not None
        latencies.append(moved.joints_t_monotonic - sent)
        hold_and_reach(piper, piper.last_command().joints_rad)
    # How short it is (the 50 ms target) is measured by benchmarks/bench_drivers.py, not here.
    assert all(latency > 0 for latency in latencies)


# --- e-stop and recovery -------------------------------------------------------------------------------------
def test_estop_ignores_commands_and_recover_follows_again(rig):
    sim, piper = rig
    piper.enable()
    hold_and_reach(piper, START_POSE)
    piper.emergency_stop()
    assert piper.wait_for_state(lambda s: s.arm_status == codec.ARM_STATUS_ESTOP, 1.0) is not None
    ignored_before = sim.stats().ignored_motion_commands
    away = START_POSE + np.array([0.5, 0.0, 0.0, 0.3, 0.0, 0.0])
    for _ in range(10):
        piper.command(away, 0.0)
        time.sleep(0.01)
    assert wait_until(lambda: sim.stats().ignored_motion_commands >= ignored_before + 10)
    state = piper.state()
    assert state.estopped
    assert abs(state.joints_rad[0] - START_POSE[0]) < 1e-3 and abs(state.joints_rad[3] - START_POSE[3]) < 1e-3
    assert state.joints_rad[1] <= START_POSE[1] + 1e-6  # shoulder only descends (damped)

    recovered = piper.recover()
    assert recovered.all_enabled and recovered.ctrl_mode == 1 and recovered.arm_status == codec.ARM_STATUS_NORMAL
    hold_and_reach(piper, away)


def test_reset_goes_to_standby_with_motors_disabled(rig):
    sim, piper = rig
    piper.enable()
    hold_and_reach(piper, START_POSE)
    piper.reset()
    state = piper.wait_for_state(lambda s: s.enabled_mask == 0 and s.ctrl_mode == 0, 1.0)
    assert state is not None
    # Unpowered, the shoulder and elbow fall toward the folded rest pose.
    assert wait_until(lambda: sim.joints_rad[1] < START_POSE[1] - 0.1, 1.0)


# --- limits ----------------------------------------------------------------------------------------------------
def test_driver_clamps_commands_outside_the_limits(rig):
    sim, piper = rig
    piper.enable()
    wild = np.array([3.0, -0.5, 0.5, 0.0, 2.0, 0.0])
    piper.command(wild, 0.5)
    stats = piper.stats()
    assert stats.clamped_commands == 1
    assert stats.clamped_joint_mask == 0b010111
    sent = piper.last_command()
    assert sent.joints_rad.tolist() == [JOINT_LIMITS_RAD[0][1], 0.0, 0.0, 0.0, JOINT_LIMITS_RAD[4][1], 0.0]
    assert sent.gripper_m == piper.config.gripper_max_m
    assert wait_until(lambda: sim.status().targets_rad[4] == pytest.approx(JOINT_LIMITS_RAD[4][1], abs=1e-5))
    # Clamped exactly to the limit, so the arm does not report "target exceeds limit".
    state = piper.wait_for_state(lambda s: s.ctrl_mode == 1 and s.t_monotonic > sent.t_monotonic + 0.02, 1.0)
    assert state.arm_status == codec.ARM_STATUS_NORMAL and state.limit_error_mask == 0


def test_non_finite_or_malformed_commands_are_refused_and_nothing_is_sent(rig):
    sim, piper = rig
    received = sim.stats().commands_received
    for bad in ([math.nan, 0, 0, 0, 0, 0], [0, math.inf, 0, 0, 0, 0], [0, 0, 0], "abc"):
        with pytest.raises(ValueError):
            piper.command(bad, 0.0)
    with pytest.raises(ValueError):
        piper.command(np.zeros(6), math.nan)
    assert piper.stats().refused_commands == 5 and piper.stats().commands_sent == 0
    piper.send_mode()  # a frame that does arrive, to show the refused ones did not
    assert wait_until(lambda: sim.stats().commands_received == received + 1)


def test_sim_reports_target_exceeds_limit_for_a_raw_frame(rig):
    sim, piper = rig
    piper.enable()
    piper.command(np.zeros(6), 0.0)
    with can.Bus(interface="virtual", channel=sim.channel, receive_own_messages=False) as raw:

        def send(message) -> None:
            arbitration_id, data = codec.encode(message)
            raw.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))

        send(codec.ModeCommand(1, 1, 100, 0))
        send(codec.JointTargetFrame(0, 160_000, 0))  # J1 = 160 deg, limit 150 deg
        state = piper.wait_for_state(lambda s: s.arm_status == codec.ARM_STATUS_TARGET_EXCEEDS_LIMIT, 1.0)
        assert state is not None and state.limit_error_mask == 0b000001
        assert wait_until(lambda: sim.status().velocities_rad_s[0] > 0)
        limit = JOINT_LIMITS_RAD[0][1]
        assert sim.status().targets_rad[0] == pytest.approx(limit)
        send(codec.JointTargetFrame(0, 10_000, 0))
        state = piper.wait_for_state(lambda s: s.arm_status == codec.ARM_STATUS_NORMAL, 1.0)
        assert state is not None and state.limit_error_mask == 0
        assert sim.joints_rad[0] <= limit


# --- faults --------------------------------------------------------------------------------------------------------
def test_silence_makes_the_state_stale_with_a_reason(rig):
    sim, piper = rig
    assert wait_until(lambda: not piper.state().stale)
    sim.inject("silence", seconds=0.4)
    assert wait_until(lambda: piper.state().stale, 0.4)
    state = piper.state()
    assert "no joint feedback for" in state.stale_reason
    assert state.feedback_age_s > piper.config.feedback_timeout_s
    assert wait_until(lambda: not piper.state().stale, 1.0)


def test_error_frames_are_counted_and_make_the_state_stale():
    channel = unique_channel("errors")
    with SimPiper(channel=channel) as sim, Piper(make_config(channel, bus_error_hold_s=0.2)) as piper:
        assert wait_until(lambda: not piper.state().stale)
        sim.inject("error_frames", count=5)
        assert wait_until(lambda: piper.stats().error_frames == 5)
        state = piper.state()
        assert state.stale and "5 CAN error frame(s)" in state.stale_reason
        assert wait_until(lambda: not piper.state().stale, 1.0)
        assert sim.stats().error_frames_sent == 5


def _failing_send(msg, timeout=None):
    raise can.CanOperationError("Transmit buffer full")


def test_send_errors_are_recorded_by_default_and_raised_when_configured(rig, monkeypatch):
    sim, piper = rig
    assert wait_until(lambda: not piper.state().stale)
    monkeypatch.setattr(piper._bus, "send", _failing_send)
    assert piper.command(np.zeros(6), 0.0) is False
    stats = piper.stats()
    assert stats.send_errors == 1 and "Transmit buffer full" in stats.last_send_error
    state = piper.state()
    assert state.stale and "send failed" in state.stale_reason
    with pytest.raises(PiperBusError, match="emergency stop"):
        piper.emergency_stop()

    strict = Piper(make_config(sim.channel, raise_on_send_error=True))
    strict.connect()
    try:
        monkeypatch.setattr(strict._bus, "send", _failing_send)
        with pytest.raises(PiperBusError, match="command not sent"):
            strict.command(np.zeros(6), 0.0)
    finally:
        strict.disconnect()


@pytest.mark.parametrize("rig", [{"feedback_id_offset": 0x10, "control_id_offset": 0x10}], indirect=True)
def test_relocated_ids_need_matching_offsets(rig):
    sim, piper = rig  # driver left at offset 0: relocated feedback is not understood
    assert wait_until(lambda: piper.stats().unknown_frames > 50)
    assert piper.state().stale
    matched = Piper(make_config(sim.channel, feedback_id_offset=0x10, control_id_offset=0x10))
    with matched:
        matched.enable()
        hold_and_reach(matched, START_POSE)
        assert not matched.state().stale


def test_feedback_streams_every_kind_of_frame(rig):
    """Every feedback frame of the reference stream arrives (its rate and CPU cost are measured by
    benchmarks/bench_drivers.py)."""
    sim, piper = rig
    piper.enable()
    fast = [codec.ID_ARM_STATUS, *codec.END_POSE_IDS, *codec.JOINT_FEEDBACK_IDS, codec.ID_GRIPPER_FEEDBACK,
            *codec.HIGH_SPEED_IDS, *codec.LOW_SPEED_IDS]
    assert wait_until(lambda: all(piper.state().rx_age_s.get(i, math.inf) < 0.1 for i in fast), 2.0)
    stats = piper.stats()
    assert stats.frames_received > len(fast) and stats.malformed_frames == 0


def test_firmware_joint_limits_can_be_queried(rig):
    sim, piper = rig
    limits = piper.read_joint_limits(timeout_s=1.0)
    assert sorted(limits) == [1, 2, 3, 4, 5, 6]
    for motor, (lo, hi, _speed) in limits.items():
        expected_lo, expected_hi = JOINT_LIMITS_RAD[motor - 1]
        assert lo == pytest.approx(expected_lo, abs=math.radians(0.1))
        assert hi == pytest.approx(expected_hi, abs=math.radians(0.1))


def test_mit_mode_sends_the_js_follower_mode_frame():
    channel = unique_channel("mit")
    seen: list[bytes] = []
    with SimPiper(channel=channel) as sim, can.Bus(interface="virtual", channel=channel) as spy:
        notifier = can.Notifier(spy, [lambda m: seen.append(bytes(m.data)) if m.arbitration_id == 0x151 else None])
        try:
            with Piper(make_config(channel, mit_mode=True, speed_percent=40)) as piper:
                piper.enable()
                piper.command(np.zeros(6), 0.0)
                assert wait_until(lambda: len(seen) >= 1)
                assert piper.wait_for_state(lambda s: s.ctrl_mode == 1 and s.mode_feed == 1, 1.0) is not None
        finally:
            notifier.stop()
    assert seen[0] == bytes.fromhex("01 01 28 AD 00 00 00 00")
    assert sim.status().speed_percent == 40


# --- fault reports ------------------------------------------------------------------------------------
from contextlib import contextmanager  # noqa: E402

from drivers.piper import ArmFault, ArmFaultKind, FaultKind, MotorFault  # noqa: E402
from drivers.piper.faults import GRIPPER_STATUS_FAULT_BITS, MOTOR_STATUS_FAULT_BITS  # noqa: E402


def test_each_injected_motor_fault_is_decoded_and_names_its_motor(rig):
    sim, piper = rig
    for i, kind in enumerate(MOTOR_STATUS_FAULT_BITS.values()):
        motor = i % 6 + 1
        sim.inject("motor_fault", motor=motor, fault=kind)
        state = piper.wait_for_state(lambda s: s.has_fault, 1.0)
        assert state is not None, kind
        assert [(f.motor, f.fault) for f in state.motors[motor - 1].faults] == [(motor, kind)]
        assert state.active_faults == state.motors[motor - 1].faults
        assert state.fault_summary.startswith(f"motor {motor}: {kind.value}")
        assert all(not m.faults for m in state.motors if m.motor != motor)
        sim.inject("clear")
        assert piper.wait_for_state(lambda s: not s.has_fault, 1.0) is not None
    assert piper.state().fault_summary is None


def test_fault_message_names_every_fault_with_motor_and_reading(rig):
    sim, piper = rig
    sim.inject("motor_fault", motor=3, fault="collision protection")
    sim.inject("motor_reading", motor=5, driver_temp_c=72, motor_temp_c=41, voltage_v=47.5, bus_current_a=1.25)
    sim.inject("motor_fault", motor=5, fault=FaultKind.DRIVER_OVER_TEMPERATURE)
    state = piper.wait_for_state(lambda s: s.motors[2].faults and s.motors[4].faults, 1.0)
    assert state.fault_summary == "motor 3: collision protection; motor 5: driver over-temperature (driver 72 °C)"
    motor_5 = state.motors[4]
    assert (motor_5.voltage_v, motor_5.driver_temp_c, motor_5.motor_temp_c, motor_5.bus_current_a) == (47.5, 72, 41, 1.25)
    assert motor_5.status_bits == 1 << 3  # not enabled; driver over-temperature
    assert motor_5.age_s < 0.2 and motor_5.current_a == 0.0


def test_motor_status_reports_the_healthy_readings(rig):
    sim, piper = rig
    piper.enable()
    state = piper.wait_for_state(lambda s: all(m.enabled for m in s.motors), 1.0)
    assert [m.motor for m in state.motors] == [1, 2, 3, 4, 5, 6]
    for m in state.motors:
        assert (m.voltage_v, m.driver_temp_c, m.motor_temp_c, m.bus_current_a) == (48.0, 25, 25, 0.0)
        assert m.status_bits == 0x40 and m.faults == ()
    assert not state.has_fault and state.active_faults == ()


def test_each_injected_gripper_fault_is_decoded(rig):
    sim, piper = rig
    for kind in GRIPPER_STATUS_FAULT_BITS.values():
        sim.inject("gripper_fault", fault=kind.name)
        state = piper.wait_for_state(lambda s: s.gripper_faults, 1.0)
        assert state.gripper_faults == (MotorFault(7, kind),)
        assert state.fault_summary == f"gripper: {kind.value}"
        sim.inject("clear")
        assert piper.wait_for_state(lambda s: not s.has_fault, 1.0) is not None


def test_injected_arm_status_and_error_code_are_decoded(rig):
    sim, piper = rig
    sim.inject("arm_status", code=0x07)
    state = piper.wait_for_state(lambda s: s.arm_faults, 1.0)
    assert state.arm_faults == (ArmFault(ArmFaultKind.COLLISION, 7),) and state.fault_summary == "arm: collision"
    sim.inject("error_code", bits=(1 << (8 + 2)) | (1 << 4))  # J3 angle limit, J5 communication error
    state = piper.wait_for_state(lambda s: len(s.arm_faults) == 3, 1.0)
    assert state.limit_error_mask == 0b000100 and state.comm_error_mask == 0b010000
    assert state.fault_summary == "arm: collision; motor 3: angle limit exceeded; motor 5: communication error"
    sim.inject("clear")
    sim.inject("arm_status", code=0x42)
    sim.inject("error_code", bits=0x8000)
    state = piper.wait_for_state(lambda s: s.arm_status == 0x42 and s.error_bits == 0x8000, 1.0)
    assert state.fault_summary == "arm: unknown arm status 0x42; arm: unknown error-code bit 15 (0x2A1 bytes 6-7)"


def test_raw_bit_injection_sets_that_bit_and_bad_injections_are_refused(rig):
    sim, piper = rig
    sim.inject("motor_fault", motor=2, bit=7)
    state = piper.wait_for_state(lambda s: s.motors[1].faults, 1.0)
    assert state.motors[1].status_bits == 0x80 and state.motors[1].faults == (MotorFault(2, FaultKind.STALLED),)
    with pytest.raises(ValueError, match="no bit here"):
        sim.inject("motor_fault", motor=2, fault=FaultKind.SENSOR_FAULT)
    with pytest.raises(ValueError, match="motor 7 is not 1..6"):
        sim.inject("motor_fault", motor=7, fault=FaultKind.STALLED)


# --- gripper control byte ----------------------------------------------------------------------------------
@contextmanager
def captured_frames(channel: str):
    """Every frame seen on the channel by a third node, in bus order: a list of (id, bytes)."""
    frames: list[tuple[int, bytes]] = []
    with can.Bus(interface="virtual", channel=channel) as spy:
        notifier = can.Notifier(spy, [lambda m: frames.append((m.arbitration_id, bytes(m.data)))])
        try:
            yield frames
        finally:
            notifier.stop()


def gripper_codes(frames: list[tuple[int, bytes]]) -> list[int]:
    return [data[6] for arbitration_id, data in list(frames) if arbitration_id == codec.ID_GRIPPER_CMD]


def count_id(frames: list[tuple[int, bytes]], arbitration_id: int) -> int:
    return sum(1 for i, _ in list(frames) if i == arbitration_id)


def test_no_gripper_frame_before_enable_and_after_disable():
    channel = unique_channel("gripper-code")
    with SimPiper(channel=channel), captured_frames(channel) as frames, Piper(make_config(channel)) as piper:
        for _ in range(3):
            piper.command(np.zeros(6), 0.03)
            assert piper.last_command().gripper_sent is False
        assert wait_until(lambda: count_id(frames, 0x157) == 3)
        assert gripper_codes(frames) == []
        piper.enable()  # 0x471 07 02 also enables the (simulated) gripper, so no clear is needed
        piper.command(np.zeros(6), 0.03)
        assert piper.last_command().gripper_sent is True
        assert wait_until(lambda: count_id(frames, 0x157) == 4)
        codes = gripper_codes(frames)
        assert codes and set(codes) == {codec.GRIPPER_ENABLE}
        piper.disable()
        piper.command(np.zeros(6), 0.03)
        assert wait_until(lambda: count_id(frames, 0x157) == 5)
        assert gripper_codes(frames) == codes and piper.last_command().gripper_sent is False


def test_enable_clears_a_faulty_gripper_first_like_the_vendor_demo(rig):
    sim, piper = rig
    sim.inject("gripper_fault", fault=FaultKind.DRIVER_ERROR)
    assert piper.wait_for_state(lambda s: s.gripper_faults, 1.0) is not None
    with captured_frames(sim.channel) as frames:
        piper.enable()
        piper.command(np.zeros(6), 0.0)
        assert wait_until(lambda: count_id(frames, 0x157) == 1)
    codes = gripper_codes(frames)
    assert codes[0] == codec.GRIPPER_DISABLE_CLEAR and set(codes[1:]) == {codec.GRIPPER_ENABLE}


def test_commands_before_enable_leave_a_gripper_enabled_elsewhere_on(rig):
    sim, piper = rig
    with can.Bus(interface="virtual", channel=sim.channel) as other_host:
        arbitration_id, data = codec.encode(codec.ModeCommand())
        other_host.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))
        arbitration_id, data = codec.encode(codec.GripperCommand(20_000, 1000, codec.GRIPPER_ENABLE))
        other_host.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))
    assert piper.wait_for_state(lambda s: s.gripper_enabled, 1.0) is not None
    received = sim.stats().commands_received
    for _ in range(5):
        piper.command(np.zeros(6), 0.0)
    assert wait_until(lambda: sim.stats().commands_received >= received + 5 * 4)  # mode + 3 joint frames each
    assert sim.status().gripper_enabled
    sent = piper.last_command().t_monotonic
    assert piper.wait_for_state(lambda s: s.t_monotonic > sent and s.gripper_enabled, 1.0)


def test_enable_leaves_an_already_enabled_gripper_on():
    channel = unique_channel("gripper-on")
    with SimPiper(channel=channel) as sim, Piper(make_config(channel)) as piper:
        with can.Bus(interface="virtual", channel=channel) as other_host:
            for message in (codec.ModeCommand(), codec.GripperCommand(20_000, 1000, codec.GRIPPER_ENABLE)):
                arbitration_id, data = codec.encode(message)
                other_host.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))
        assert piper.wait_for_state(lambda s: s.gripper_enabled, 1.0) is not None
        with captured_frames(channel) as frames:
            piper.enable()
            piper.command(np.zeros(6), 0.02)
            assert wait_until(lambda: count_id(frames, 0x157) == 1)
        assert set(gripper_codes(frames)) == {codec.GRIPPER_ENABLE}
        assert sim.status().gripper_enabled


def test_estop_and_recover_never_send_the_gripper_disable_code(rig):
    sim, piper = rig
    with captured_frames(sim.channel) as frames:
        piper.enable()
        hold_and_reach(piper, START_POSE)
        piper.emergency_stop()
        piper.command(START_POSE, 0.0)
        piper.recover()
        before = count_id(frames, 0x157)
        piper.command(piper.state().joints_rad, 0.0)
        assert wait_until(lambda: count_id(frames, 0x157) > before)
    assert codec.GRIPPER_DISABLE not in gripper_codes(frames)
    # After the reset (0x150 02) the gripper is off with the joints: no gripper frame until enable() runs.
    reset_at = next(i for i, (a, d) in enumerate(frames) if a == 0x150 and d[0] == codec.ESTOP_RESUME)
    enable_at = next(i for i, (a, d) in enumerate(frames) if i > reset_at and a == 0x471 and d[1] == 0x02)
    assert all(a != 0x159 for a, _ in frames[reset_at:enable_at])
    assert piper.state().gripper_enabled


# --- configuration: speed and installation position -------------------------------------------------------------
@pytest.mark.parametrize("speed", [0, 101, -1, 50.0, True])
def test_speed_percent_must_be_an_integer_1_to_100(speed):
    with pytest.raises(ValueError, match=r"PiperConfig.speed_percent = .*: an integer 1..100"):
        PiperConfig(speed_percent=speed)


def test_installation_position_is_validated_with_the_allowed_values():
    with pytest.raises(ValueError, match="'not_set', 'horizontal', 'left_side', 'right_side'"):
        PiperConfig(installation_position="upside_down")
    assert PiperConfig().installation_position == "not_set"


def test_speed_goes_out_in_every_mode_frame_and_installation_once_per_enable():
    channel = unique_channel("install")
    with SimPiper(channel=channel) as sim, captured_frames(channel) as frames:
        with Piper(make_config(channel, speed_percent=50, installation_position="left_side")) as piper:
            piper.enable()
            for _ in range(3):
                piper.command(np.zeros(6), 0.0)
            assert wait_until(lambda: count_id(frames, 0x157) == 3)
    modes = [data for arbitration_id, data in frames if arbitration_id == 0x151]
    assert modes[0] == bytes.fromhex("01 01 32 00 00 02 00 00")  # ahead of the enable frames
    assert modes[1:] == [bytes.fromhex("01 01 32 00 00 00 00 00")] * 3
    assert sim.status().installation_pos == codec.INSTALL_POS_LEFT_SIDE and sim.status().speed_percent == 50


def test_installation_not_set_sends_no_extra_mode_frame():
    channel = unique_channel("install-none")
    with SimPiper(channel=channel) as sim, captured_frames(channel) as frames:
        with Piper(make_config(channel)) as piper:
            piper.enable()
            assert piper.send_installation_position() is False
    assert count_id(frames, 0x151) == 0
    assert sim.status().installation_pos == codec.INSTALL_POS_NOT_SET
