"""End to end: the real AliciaD driver against SimAliciaD over a pseudo-terminal."""

import math
import os
import threading
import time
import tty
from typing import Callable

import numpy as np
import pytest
import serial

from drivers.alicia_d import (
    REZERO_CONFIRMATION,
    AliciaD,
    AliciaDConfig,
    AliciaDConnectionError,
    AliciaDError,
    LeaderInfo,
    codec,
    measure_timing,
)
from sim_drivers.alicia_d import DEFAULT_SERIAL, LeaderPose, SimAliciaD

COUNT_RAD = 2 * math.pi / 4096  # one encoder count


class ScriptedOperator:
    """A pose source the test changes; ``glitch_once`` returns a pose for one read only."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pose = LeaderPose(np.zeros(6))
        self._one_shot: LeaderPose | None = None
        self.reads = 0

    def set(self, joints=None, **changes) -> None:
        with self._lock:
            current = self._pose
            self._pose = LeaderPose(
                current.joints_rad if joints is None else np.asarray(joints, dtype=float),
                changes.get("gripper", current.gripper),
                changes.get("left_button", current.left_button),
                changes.get("right_button", current.right_button),
            )

    def glitch_once(self, pose: LeaderPose) -> None:
        with self._lock:
            self._one_shot = pose

    @property
    def pose(self) -> LeaderPose:
        with self._lock:
            return self._pose

    def __call__(self) -> LeaderPose:
        with self._lock:
            self.reads += 1
            if self._one_shot is not None:
                pose, self._one_shot = self._one_shot, None
                return pose
            return self._pose


def wait_until(predicate: Callable[[], object], timeout: float = 3.0, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.002)


def wait_for_new_samples(leader: AliciaD, count: int, timeout: float = 3.0):
    start = leader.stats().samples
    return wait_until(lambda: leader.stats().samples >= start + count, timeout, f"{count} new samples")


def sample_matches(leader: AliciaD, pose: LeaderPose, gripper_tol: float = 1e-3):
    sample = leader.latest()
    if sample is None:
        return None
    ok = (
        np.allclose(sample.joints_rad, pose.joints_rad, atol=COUNT_RAD + 1e-9)
        and abs(sample.gripper - pose.gripper) <= gripper_tol
        and sample.left_button == pose.left_button
        and sample.right_button == pose.right_button
    )
    return sample if ok else None


def settle_on(leader: AliciaD, operator: ScriptedOperator, gripper_tol: float = 1e-3):
    return wait_until(lambda: sample_matches(leader, operator.pose, gripper_tol), what="sample to match the pose")


def make_config(port: str, **overrides) -> AliciaDConfig:
    return AliciaDConfig(port=port, **{"detect_timeout_s": 1.5, **overrides})


@pytest.fixture
def operator():
    return ScriptedOperator()


@pytest.fixture
def sim(operator):
    with SimAliciaD(operator, protocol="g3") as device:
        yield device


@pytest.fixture
def leader(sim):
    with AliciaD(make_config(sim.port)) as driver:
        yield driver
    assert sim.zero_requests == 0, "the zero command must never be sent by ordinary use"


# ====================================================================================
# Simulator speaks the protocol byte-exactly
# ====================================================================================


def test_sim_answers_g3_requests_byte_exactly(operator):
    operator.set([0.0] * 6, gripper=1.0, left_button=True)
    with SimAliciaD(operator) as sim, serial.Serial(sim.port, 1_000_000, timeout=1.0) as port:
        port.write(codec.build_version_query())
        assert port.read(30) == codec.encode_version_reply(DEFAULT_SERIAL, "6.1.0", "6.1.0")
        port.write(codec.build_status_poll())
        assert port.read(21) == bytes.fromhex("AA 06 00 0F 00 08 00 08 00 08 00 08 00 08 00 08 E8 03 10 46 FF")
        port.write(codec.encode_g3(0x42, 0x00, b"\xfe"))
        assert port.read(8) == codec.encode_error_reply(0x03, 0x42)
        port.write(codec.build_torque(True))
        port.write(codec.build_temperature_poll())  # answered after the (silent) torque command
        assert port.read(12) == codec.encode_temperature_reply(sim.temperatures_c)
        assert sim.torque_enabled is True and sim.unknown_commands == 1


def test_sim_start_stop_idempotent(operator):
    sim = SimAliciaD(operator)
    sim.start()
    port = sim.port
    sim.start()
    assert sim.port == port and sim.running
    sim.stop()
    sim.stop()
    assert not sim.running


# ====================================================================================
# Detection and readings (G3)
# ====================================================================================


def test_g3_detection_reports_serial_and_firmware(leader, sim):
    assert leader.info == LeaderInfo(serial=DEFAULT_SERIAL, firmware="6.1.0", hardware="6.1.0", protocol="g3")
    assert sim.version_queries >= 1
    assert leader.stats().protocol == "g3"


def test_connect_leaves_torque_alone(leader, sim):
    wait_for_new_samples(leader, 5)
    assert sim.torque_enabled is None and sim.torque_commands == []
    assert leader.torque_commanded is None


def test_samples_follow_pose_source(leader, operator):
    first = settle_on(leader, operator)
    targets = [
        ([0.05, -0.05, 0.1, -0.1, 0.02, 0.0], 0.25, True),
        ([0.1, -0.1, 0.2, -0.2, 0.04, 0.1], 0.0, False),
        ([0.12, -0.12, 0.22, -0.15, 0.06, 0.12], 1.0, True),
    ]
    for joints, gripper, left in targets:
        operator.set(joints, gripper=gripper, left_button=left)
        sample = settle_on(leader, operator)
        assert sample.joints_rad.shape == (6,) and sample.joints_rad.dtype == np.float64
        assert sample.t_monotonic <= time.monotonic()
        assert sample.seq > first.seq
    stats = leader.stats()
    assert stats.rejected_implausible == 0 and stats.check_failures == 0
    assert stats.samples == stats.joint_frames


def test_wrist_wraparound_is_not_a_jump(leader, operator):
    operator.set([0, 0, 0, math.pi - 0.01, 0, 0])
    settle_on(leader, operator)
    jumps_before = leader.stats().rejections.get("joint_jump", 0)
    operator.set([0, 0, 0, -math.pi + 0.01, 0, 0])  # 0.02 rad across the seam
    settle_on(leader, operator)
    assert leader.stats().rejections.get("joint_jump", 0) == jumps_before


def test_impossible_jump_is_rejected_never_passed_on(leader, operator):
    settle_on(leader, operator)
    before = leader.stats()
    seen: list[np.ndarray] = []
    stop = threading.Event()

    def watch():
        while not stop.is_set():
            sample = leader.latest()
            if sample is not None:
                seen.append(sample.joints_rad)
            time.sleep(0.0005)

    watcher = threading.Thread(target=watch)
    watcher.start()
    operator.glitch_once(LeaderPose(np.array([2.0, 0, 0, 0, 0, 0])))  # 2 rad in one 5 ms poll
    wait_until(lambda: leader.stats().rejections.get("joint_jump", 0) > before.rejections.get("joint_jump", 0))
    wait_for_new_samples(leader, 5)
    stop.set()
    watcher.join()
    assert all(abs(joints[0]) < 0.01 for joints in seen)
    after = leader.stats()
    assert after.rejected_implausible == before.rejected_implausible + 1
    assert after.joint_frames - after.samples == after.rejected_implausible


def test_raw_above_4095_is_rejected(leader, sim):
    wait_for_new_samples(leader, 3)
    sim.inject("bad_raw", joints_raw=[2048, 5000, 2048, 2048, 2048, 2048], count=3)
    wait_until(lambda: leader.stats().rejections.get("joint_raw_out_of_range", 0) == 3)
    wait_for_new_samples(leader, 3)
    assert abs(leader.latest().joints_rad[1]) < 1e-9


def test_genuine_fast_motion_is_accepted_after_the_allowance_grows(leader, operator):
    settle_on(leader, operator)
    operator.set([1.0, 0, 0, 0, 0, 0])  # a real, held displacement
    settle_on(leader, operator)  # accepted once max speed * elapsed covers the step
    assert leader.stats().rejections.get("joint_jump", 0) >= 1


def test_right_button_rising_edges_are_counted_exactly(leader, operator):
    settle_on(leader, operator)
    assert leader.pop_right_presses() == 0
    for _ in range(5):
        operator.set(right_button=True)
        settle_on(leader, operator)
        operator.set(right_button=False)
        settle_on(leader, operator)
    assert leader.pop_right_presses() == 5
    assert leader.pop_right_presses() == 0


def test_single_frame_button_glitch_is_not_a_press(leader, operator):
    settle_on(leader, operator)
    reads = operator.reads
    operator.glitch_once(LeaderPose(np.zeros(6), right_button=True))
    wait_until(lambda: operator.reads > reads + 5)
    wait_for_new_samples(leader, 3)
    assert leader.pop_right_presses() == 0


def test_left_button_is_a_held_state(leader, operator):
    operator.set(left_button=True)
    settle_on(leader, operator)
    wait_for_new_samples(leader, 5)
    assert leader.latest().left_button and leader.left_button_held
    operator.set(left_button=False)
    settle_on(leader, operator)
    assert not leader.left_button_held


def test_overheat_status_does_not_press_buttons(sim, operator):
    operator.set(right_button=False)
    with AliciaD(make_config(sim.port)) as leader:
        settle_on(leader, operator)
        # 0xE1 carries bit 0 but means overheat: the right button must not fire.
        original = sim._status_reply
        sim._status_reply = lambda pose: codec.encode_status_reply([2048] * 6, 1000, codec.STATUS_OVERHEAT)
        wait_until(lambda: leader.latest().overheat, what="overheat flag")
        sim._status_reply = original
        wait_until(lambda: not leader.latest().overheat)
        assert leader.pop_right_presses() == 0
        assert leader.stats().overheat is False


# ====================================================================================
# Commands
# ====================================================================================


def test_torque_commands_reach_the_sim(leader, sim):
    leader.set_torque(True)
    wait_until(lambda: sim.torque_enabled is True, what="torque on")
    leader.set_torque(False)
    wait_until(lambda: sim.torque_enabled is False, what="torque off")
    assert sim.torque_commands == [True, False]
    assert leader.torque_commanded is False


def test_torque_on_connect_when_configured(sim):
    with AliciaD(make_config(sim.port, torque_on_connect=False)):
        wait_until(lambda: sim.torque_commands == [False], what="torque off at connect")


def test_rezero_needs_the_exact_confirmation(leader, sim):
    for wrong in ("", "yes", REZERO_CONFIRMATION.upper(), REZERO_CONFIRMATION + " "):
        with pytest.raises(ValueError, match="re-zero refused"):
            leader.rezero_current_pose(wrong)
    # Serial bytes are ordered: once this later command arrived, a zero would have too.
    leader.set_torque(False)
    wait_until(lambda: sim.torque_commands == [False])
    assert sim.zero_requests == 0


def test_rezero_with_confirmation_sends_once(sim):
    with AliciaD(make_config(sim.port)) as leader:
        leader.rezero_current_pose(REZERO_CONFIRMATION)
        wait_until(lambda: sim.zero_requests == 1, what="zero command")
    assert sim.commands[(codec.CMD_ZERO, 0)] == 1


def test_commands_when_not_connected_raise(sim):
    leader = AliciaD(make_config(sim.port))
    with pytest.raises(AliciaDError, match="not connected"):
        leader.set_torque(False)
    assert leader.latest() is None and leader.stats().sample_age_s is None


# ====================================================================================
# Faults
# ====================================================================================


def test_garbage_is_dropped_byte_for_byte(leader, sim):
    wait_for_new_samples(leader, 5)
    before = leader.stats()
    sim.inject("garbage", n=64)
    wait_until(lambda: sim.pending_faults() == 0)
    wait_for_new_samples(leader, 5)
    after = leader.stats()
    assert after.bytes_dropped - before.bytes_dropped == 64
    assert after.samples > before.samples


def test_bit_flips_fail_the_check_and_polling_continues(leader, sim, operator):
    wait_for_new_samples(leader, 5)
    before = leader.stats()
    sim.inject("bitflip", count=3)
    wait_until(lambda: leader.stats().check_failures >= before.check_failures + 3, what="3 check failures")
    operator.set([0.05] * 6)
    settle_on(leader, operator)
    after = leader.stats()
    assert after.check_failures == before.check_failures + 3
    # Each corrupted reply is a lost poll; one may be masked by a late reply under load.
    assert after.timeouts >= before.timeouts + 1


def test_truncated_replies_resync(leader, sim, operator):
    wait_for_new_samples(leader, 5)
    before = leader.stats()
    sim.inject("truncate", count=2)
    wait_until(lambda: sim.pending_faults() == 0)
    wait_for_new_samples(leader, 10)
    operator.set([-0.05] * 6)
    settle_on(leader, operator)
    after = leader.stats()
    assert after.resyncs >= before.resyncs + 2  # every truncated header is rejected
    assert after.timeouts >= before.timeouts + 1


def test_silence_makes_the_sample_stale_then_recovers(leader, sim):
    wait_for_new_samples(leader, 5)
    assert not leader.stats().stale
    before = leader.stats()
    sim.inject("silence", seconds=0.4)
    stale = wait_until(lambda: (s := leader.stats()).stale and s, what="stale sample")
    assert stale.sample_age_s > leader.config.stale_after_s
    wait_until(lambda: not leader.stats().stale, what="fresh samples after silence")
    after = leader.stats()
    assert after.timeouts - before.timeouts >= 20  # ~80 polls went unanswered
    assert after.last_error is None


def test_unplug_is_recorded_without_killing_the_thread(operator):
    sim = SimAliciaD(operator)
    sim.start()
    leader = AliciaD(make_config(sim.port, reconnect_interval_s=0.05))
    leader.connect()
    try:
        wait_for_new_samples(leader, 5)
        sim.stop()  # the device vanishes
        stats = wait_until(lambda: (s := leader.stats()).port_errors >= 1 and s, what="port error")
        assert "serial error" in stats.last_error or "reconnect failed" in stats.last_error
        age = wait_until(lambda: (a := leader.stats().sample_age_s) > 0.2 and a, what="growing sample age")
        assert age > 0.2 and not leader.stats().connected
        assert leader.is_connected  # the poll thread is alive and keeps retrying
    finally:
        leader.disconnect()
    assert not leader.is_connected


def test_reconnects_when_the_port_fails_but_the_device_is_back(sim, operator):
    with AliciaD(make_config(sim.port, reconnect_interval_s=0.05)) as leader:
        wait_for_new_samples(leader, 5)
        leader._serial.close()  # stand-in for the OS dropping the handle of a live device
        wait_until(lambda: leader.stats().reconnects == 1, what="reconnect")
        operator.set([0.03] * 6)
        settle_on(leader, operator)
        stats = leader.stats()
        assert stats.port_errors >= 1 and stats.connected and "reconnected" in stats.last_error


def test_keeps_working_after_a_mix_of_faults(leader, sim, operator):
    for fault, kwargs in [("garbage", {"n": 100}), ("bitflip", {"count": 5, "anywhere": True}),
                          ("truncate", {"count": 3}), ("garbage", {"n": 7}), ("silence", {"seconds": 0.05})]:
        sim.inject(fault, **kwargs)
    wait_until(lambda: sim.pending_faults() == 0 and not sim.silent)
    operator.set([0.1, 0.1, 0.1, 0.1, 0.1, 0.1], gripper=0.5)
    settle_on(leader, operator)
    operator.set(right_button=True)
    settle_on(leader, operator)
    operator.set(right_button=False)
    settle_on(leader, operator)
    assert leader.pop_right_presses() == 1


# ====================================================================================
# Legacy firmware (G2 / G1 streams)
# ====================================================================================


@pytest.mark.parametrize("generation", ["g2", "g1"])
def test_legacy_stream_detected_and_read(operator, generation):
    operator.set([0.1, 0.5, -0.3, 0.2, -0.1, 0.05], gripper=0.5, left_button=True)
    with SimAliciaD(operator, protocol=generation, legacy_rate_hz=200.0) as sim:
        with AliciaD(make_config(sim.port)) as leader:
            assert leader.info.protocol == generation
            assert leader.info.firmware == sim.firmware and leader.info.serial == ""
            gripper_step = 1.0 / (codec.LEGACY_GRIPPER_CLOSED_RAW_50MM - codec.LEGACY_GRIPPER_OPEN_RAW)
            settle_on(leader, operator, gripper_tol=gripper_step)
            for _ in range(3):
                operator.set(right_button=True)
                settle_on(leader, operator, gripper_tol=gripper_step)
                operator.set(right_button=False)
                settle_on(leader, operator, gripper_tol=gripper_step)
            assert leader.pop_right_presses() == 3
            leader.set_torque(True)
            wait_until(lambda: sim.torque_enabled is True)
            assert leader.stats().polls == 0  # legacy devices stream; nothing is polled
        assert sim.zero_requests == 0


def test_legacy_without_version_reply_has_empty_firmware(operator):
    with SimAliciaD(operator, protocol="g2", answer_legacy_version=False) as sim:
        with AliciaD(make_config(sim.port, protocol="legacy", legacy_version_timeout_s=0.05)) as leader:
            assert leader.info == LeaderInfo(serial="", firmware="", hardware="", protocol="g2")
            wait_for_new_samples(leader, 5)


def test_legacy_corruption_never_reaches_the_sample(operator):
    operator.set([0.2, 0.3, -0.2, 0.1, 0.1, 0.1], gripper=1.0)
    with SimAliciaD(operator, protocol="g2") as sim:
        # The pose is still, so a tight speed limit is honest and makes the bound below
        # hold even when a loaded host delays a frame.
        config = make_config(sim.port, max_joint_speed_rad_s=2.0, jump_margin_rad=0.01)
        with AliciaD(config) as leader:
            settle_on(leader, operator, gripper_tol=1e-3)
            before = leader.stats()
            seen: list[np.ndarray] = []
            sim.inject("bitflip", count=40)
            while sim.pending_faults():
                sample = leader.latest()
                seen.append(sample.joints_rad)
                time.sleep(0.001)
            wait_for_new_samples(leader, 5)
            after = leader.stats()
            caught = (after.check_failures - before.check_failures) + (
                after.rejected_implausible - before.rejected_implausible
            )
            assert caught > 0
            # The parity bit misses most flips; what slips through the mirror and speed
            # checks is small (within max speed x dt), never a jump.
            assert all(np.max(np.abs(j - operator.pose.joints_rad)) < 0.2 for j in seen)
            assert leader.pop_right_presses() == 0
            settle_on(leader, operator, gripper_tol=1e-3)


# ====================================================================================
# Connection errors, config, timing
# ====================================================================================


def test_missing_port_raises_clear_error(tmp_path):
    leader = AliciaD(AliciaDConfig(port=str(tmp_path / "ttyNOPE")))
    with pytest.raises(AliciaDConnectionError, match="cannot open Alicia-D port"):
        leader.connect()
    assert not leader.is_connected


def test_silent_device_raises_no_protocol_detected():
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        leader = AliciaD(AliciaDConfig(port=os.ttyname(slave), detect_timeout_s=0.3))
        started = time.monotonic()
        with pytest.raises(AliciaDConnectionError, match="no Alicia-D protocol detected"):
            leader.connect()
        assert time.monotonic() - started < 2.0
        assert os.read(master, 100).startswith(codec.build_version_query())
    finally:
        os.close(master)
        os.close(slave)


def test_follower_serial_is_refused(operator):
    with SimAliciaD(operator, serial="ADFS2026SIM00001") as sim:
        with pytest.raises(AliciaDConnectionError, match="follower"):
            AliciaD(make_config(sim.port)).connect()


def test_forced_g3_does_not_accept_a_legacy_device(operator):
    with SimAliciaD(operator, protocol="g2") as sim:
        with pytest.raises(AliciaDConnectionError, match="no Alicia-D protocol"):
            AliciaD(make_config(sim.port, protocol="g3", detect_timeout_s=0.3)).connect()


@pytest.mark.parametrize(
    "key, value", [("poll_hz", 0), ("protocol", "g4"), ("baudrate", -1), ("max_joint_speed_rad_s", 0),
                   ("button_debounce_samples", 0), ("legacy_gripper_closed_raw", 2000)]
)
def test_config_validation_names_the_key(key, value):
    with pytest.raises(ValueError, match=f"AliciaDConfig.{key}"):
        AliciaDConfig(port="/dev/ttyACM0", **{key: value})


def test_achieved_rate_and_low_cpu(sim):
    with AliciaD(make_config(sim.port, poll_hz=200.0)) as leader:
        wait_until(lambda: leader.stats().achieved_hz > 120.0, timeout=5.0, what="~200 Hz polling")
        timing = measure_timing(leader, duration_s=0.5, probe_hz=200.0)
        stats = leader.stats()
    assert timing.achieved_hz > 100.0
    assert timing.age_p50_s < 0.02 and stats.round_trip_p50_s < 0.02
    assert stats.interval_p50_s == pytest.approx(0.005, abs=0.002)
    # Blocking reads with deadlines, no busy loop: driver + sim + probe well under one core.
    assert timing.process_cpu_s < 0.4 * timing.duration_s


def test_observation_features_name_joints_and_units():
    assert list(AliciaD.observation_features)[:7] == ["joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6",
                                                      "gripper"]
    assert AliciaD.observation_features["joint_1"] == "rad"


# ====================================================================================
# Hardening: gripper clamp, error frames, velocity and self-check replies
# ====================================================================================

import logging  # noqa: E402


def test_sim_answers_velocity_and_self_check_like_firmware_6_1(operator):
    velocities = (0, 50, codec.velocity_raw(-100), 0, 4096, 0)
    with SimAliciaD(operator, velocities_raw=velocities, self_check_mask=0x03FF) as sim, serial.Serial(
        sim.port, 1_000_000, timeout=1.0
    ) as port:
        port.write(codec.build_velocity_poll())
        assert port.read(18) == codec.encode_velocity_reply(velocities)
        port.write(codec.build_self_check())  # the LEN = 0 quirk request the vendor SDK sends
        assert port.read(8) == codec.encode_self_check_reply(0x03FF)
        port.write(codec.build_status_poll())  # and the stream stays in step afterwards
        assert codec.decode(codec.StreamParser("g3").feed(port.read(21))[0]).joints_raw == (2048,) * 6
    assert (sim.velocity_queries, sim.self_check_requests, sim.unknown_commands, sim.host_check_failures) == (1, 1, 0, 0)


def test_gripper_word_above_range_is_clamped_counted_and_the_sample_kept(leader, sim, operator):
    operator.set(gripper=1.0)
    settle_on(leader, operator)
    before = leader.stats()
    sim.inject("gripper_raw", raw=1200, count=5)  # above the old 1100 rejection threshold
    wait_until(lambda: leader.stats().gripper_clamps == 5, what="5 clamped gripper words")
    wait_until(lambda: sim.pending_faults() == 0)
    wait_for_new_samples(leader, 3)
    after = leader.stats()
    assert after.gripper_raw_max == 1200
    assert after.rejected_implausible == before.rejected_implausible  # nothing dropped
    assert after.samples - before.samples == after.joint_frames - before.joint_frames
    assert leader.latest().gripper == 1.0


def test_error_frames_are_counted_logged_and_kept_raw(sim, caplog):
    caplog.set_level(logging.WARNING, logger="drivers.alicia_d.device")
    frames = [codec.encode_error_reply(code, 0x00) for code in (0x00, 0x01, 0x02)]
    with AliciaD(make_config(sim.port, error_frame_history=2)) as leader:
        wait_for_new_samples(leader, 3)
        for frame in frames:
            sim.inject("error_reply", frame=frame)
        stats = wait_until(lambda: (s := leader.stats()).error_frames == 3 and s, what="3 error frames")
        assert stats.recent_error_frames == tuple(f.hex(" ").upper() for f in frames[1:])  # the last two, oldest first
        assert stats.last_device_error.startswith("device error code 0x02 (mode), param 0x00 [vendor-SDK reading:")
        wait_until(lambda: sum("device error" in r.getMessage() for r in caplog.records) == 3, what="3 log lines")
        wait_for_new_samples(leader, 3)  # polling carries on
    logged = [r.getMessage() for r in caplog.records if "device error" in r.getMessage()]
    assert all(f.hex(" ").upper() in line for f, line in zip(frames, logged))


def test_error_code_layout_chooses_which_reading_leads(sim):
    with AliciaD(make_config(sim.port, error_code_layout="vendor_sdk")) as leader:
        wait_for_new_samples(leader, 3)
        sim.inject("error_reply", code=0x01, param=0x00)
        stats = wait_until(lambda: (s := leader.stats()).error_frames == 1 and s, what="an error frame")
    assert stats.last_device_error.startswith("device error code 0x02 (mode), param 0x01 [project reading: code 0x01")


@pytest.mark.parametrize("key, value", [("error_code_layout", "frame3"), ("error_frame_history", 0)])
def test_hardening_config_validation_names_the_key(key, value):
    with pytest.raises(ValueError, match=f"AliciaDConfig.{key}"):
        AliciaDConfig(port="/dev/ttyACM0", **{key: value})
