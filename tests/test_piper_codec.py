"""Piper codec: byte examples from the protocol notes and round trips of every frame type."""

from __future__ import annotations

import math

import pytest

from drivers.piper import codec
from drivers.piper.codec import (
    ArmStatus,
    EndPoseFrame,
    FirmwareAssembler,
    FirmwareChunk,
    FirmwareQuery,
    GripperCommand,
    GripperFeedback,
    JointFeedbackFrame,
    JointTargetFrame,
    LimitQuery,
    LimitReply,
    ModeCommand,
    MotionCtrl1,
    MotorEnable,
    MotorHighSpeed,
    MotorLowSpeed,
    PiperCodecError,
)
from drivers.piper.limits import JOINT_LIMITS_RAD


def hexbytes(text: str) -> bytes:
    return bytes.fromhex(text.replace(" ", ""))


# --- byte examples from the notes -----------------------------------------------------------------
def test_j2_five_degrees_is_00_00_13_88():
    frame = codec.joint_target_frames([0, codec.rad_to_mdeg(math.radians(5)), 0, 0, 0, 0])[0]
    assert codec.encode(frame) == (0x155, hexbytes("00000000 00001388"))


def test_low_speed_capture_decodes_to_48v_25c_enabled():
    msg = codec.decode_feedback(0x261, hexbytes("01 e0 00 19 19 40 00 00"))
    assert msg == MotorLowSpeed(motor=1, voltage_dv=480, driver_temp_c=25, motor_temp_c=25, status_bits=0x40, bus_current_ma=0)
    assert msg.voltage_dv / 10 == 48.0
    assert msg.enabled


def test_arm_status_capture():
    msg = codec.decode_feedback(0x2A1, hexbytes("01 00 01 00 00 00 00 00"))
    assert msg == ArmStatus(ctrl_mode=1, arm_status=0, mode_feed=1)
    assert msg.limit_error_mask == 0 and msg.comm_error_mask == 0


def test_arm_status_error_bits_split_into_limit_and_comm_masks():
    msg = codec.decode_feedback(0x2A1, hexbytes("01 04 01 00 00 00 04 02"))
    assert msg.arm_status == codec.ARM_STATUS_TARGET_EXCEEDS_LIMIT
    assert msg.limit_error_mask == 0b000100  # J3
    assert msg.comm_error_mask == 0b000010  # J2


@pytest.mark.parametrize(
    ("command", "expected"),
    [
        (ModeCommand(1, 1, 50, 0x00), "01 01 32 00 00 00 00 00"),  # joint position-velocity
        (ModeCommand(1, 0, 50, 0x00), "01 00 32 00 00 00 00 00"),  # Cartesian
        (ModeCommand(1, 4, 0, 0xAD), "01 04 00 AD 00 00 00 00"),  # per-motor MIT
        (ModeCommand(1, 1, 100, 0xAD), "01 01 64 AD 00 00 00 00"),  # JS follower mode
    ],
)
def test_mode_frame_combinations(command, expected):
    assert codec.encode(command) == (0x151, hexbytes(expected))
    assert codec.decode_command(0x151, hexbytes(expected)) == command


def test_firmware_query_bytes():
    assert codec.encode(FirmwareQuery()) == (0x4AF, hexbytes("01 00 00 00 00 00 00 00"))
    assert codec.decode_command(0x4AF, b"\x01") == FirmwareQuery()  # pyAgxArm's one-byte form


def test_estop_resume_and_enable_bytes():
    assert codec.encode(MotionCtrl1(codec.ESTOP_STOP)) == (0x150, hexbytes("01 00 00 00 00 00 00 00"))
    assert codec.encode(MotionCtrl1(codec.ESTOP_RESUME)) == (0x150, hexbytes("02 00 00 00 00 00 00 00"))
    assert codec.encode(MotorEnable(7, True)) == (0x471, hexbytes("07 02 00 00 00 00 00 00"))
    assert codec.encode(MotorEnable(7, False)) == (0x471, hexbytes("07 01 00 00 00 00 00 00"))


def test_gripper_command_bytes():
    # 50 mm, 1 N*m, enable
    assert codec.encode(GripperCommand(50_000, 1000, codec.GRIPPER_ENABLE)) == (0x159, hexbytes("0000C350 03E8 01 00"))
    assert codec.encode(GripperCommand(0, 1000, codec.GRIPPER_DISABLE, codec.GRIPPER_SET_ZERO))[1][-1] == 0xAE


def test_negative_joint_is_twos_complement():
    frame = JointFeedbackFrame(1, codec.rad_to_mdeg(-math.radians(90)), 1)
    assert codec.encode(frame) == (0x2A6, hexbytes("FFFEA070 00000001"))


# --- round trips -------------------------------------------------------------------------------------
COMMANDS = [
    MotionCtrl1(codec.ESTOP_NONE),
    MotionCtrl1(codec.ESTOP_STOP),
    MotionCtrl1(codec.ESTOP_RESUME, 3, 1),
    ModeCommand(1, 1, 100, 0, 0, 0),
    ModeCommand(0, 0, 0, 0xAD, 10, 2),
    JointTargetFrame(0, 150_000, 0),
    JointTargetFrame(1, -170_000, 100_000),
    JointTargetFrame(2, -70_000, -120_000),
    GripperCommand(70_000, 5000, codec.GRIPPER_ENABLE_CLEAR, 0),
    GripperCommand(-5, 0, codec.GRIPPER_DISABLE_CLEAR, 0xAE),
    MotorEnable(3, True),
    MotorEnable(0xFF, False),
    FirmwareQuery(),
    LimitQuery(6, 2),
]

FEEDBACK = [
    ArmStatus(1, 4, 1, 0, 1, 7, 0x0401),
    EndPoseFrame(0, 56_128, -1),
    EndPoseFrame(1, 213_266, 180_000),
    EndPoseFrame(2, 85_000, -180_000),
    JointFeedbackFrame(0, 1, -1),
    JointFeedbackFrame(1, 2**31 - 1, -(2**31)),
    JointFeedbackFrame(2, 0, 0),
    GripperFeedback(35_000, -1200, 0xC0, 1),
    *(MotorHighSpeed(m, -3000, 1500, -2_000_000) for m in range(1, 7)),
    *(MotorLowSpeed(m, 480, -5, -10, 0x40 | m, 65535) for m in range(1, 7)),
    FirmwareChunk(b"H-V1.2-1"),
    LimitReply(2, 1800, 0, 3000),
]


@pytest.mark.parametrize("message", COMMANDS, ids=repr)
@pytest.mark.parametrize("offset", codec.ALLOWED_ID_OFFSETS)
def test_command_round_trip(message, offset):
    arbitration_id, data = codec.encode(message, control_offset=offset)
    assert len(data) == 8
    assert codec.decode_command(arbitration_id, data, control_offset=offset) == message


@pytest.mark.parametrize("message", FEEDBACK, ids=repr)
@pytest.mark.parametrize("offset", codec.ALLOWED_ID_OFFSETS)
def test_feedback_round_trip(message, offset):
    arbitration_id, data = codec.encode(message, feedback_offset=offset)
    assert len(data) == 8
    assert codec.decode_feedback(arbitration_id, data, feedback_offset=offset) == message


def test_feedback_offset_relocates_only_the_2ax_group():
    assert codec.encode(ArmStatus(), feedback_offset=0x10)[0] == 0x2B1
    assert codec.encode(JointFeedbackFrame(2, 0, 0), feedback_offset=0x20)[0] == 0x2C7
    assert codec.encode(MotorLowSpeed(1), feedback_offset=0x10)[0] == 0x261
    assert codec.decode_feedback(0x2A1, bytes(8), feedback_offset=0x10) is None
    assert codec.encode(ModeCommand(), control_offset=0x10)[0] == 0x161
    assert codec.encode(MotorEnable(), control_offset=0x10)[0] == 0x471


def test_joint_helpers_round_trip_six_joints():
    joints = [123, -456, 789, -1011, 1213, -1415]
    frames = codec.joint_target_frames(joints)
    assert [codec.encode(f)[0] for f in frames] == [0x155, 0x156, 0x157]
    decoded = [codec.decode_command(*codec.encode(f)) for f in frames]
    assert [v for f in decoded for v in (f.first_mdeg, f.second_mdeg)] == joints


def test_rad_mdeg_conversion_round_trips_within_half_a_millidegree():
    for rad in (0.0, 1.0, -2.9670597, math.pi, 1e-4):
        assert abs(codec.mdeg_to_rad(codec.rad_to_mdeg(rad)) - rad) <= math.radians(0.0005) + 1e-15
    # The SDK limits land exactly on whole degrees on the wire.
    assert [codec.rad_to_mdeg(hi) for _, hi in JOINT_LIMITS_RAD] == [150_000, 180_000, 0, 100_000, 70_000, 120_000]


# --- rejection -----------------------------------------------------------------------------------------
def test_unknown_ids_decode_to_none():
    assert codec.decode_feedback(0x123, bytes(8)) is None
    assert codec.decode_feedback(0x151, bytes(8)) is None  # a command is not feedback
    assert codec.decode_command(0x2A1, bytes(8)) is None


@pytest.mark.parametrize("length", [0, 1, 7, 9])
def test_wrong_length_raises_codec_error(length):
    with pytest.raises(PiperCodecError, match="data bytes"):
        codec.decode_feedback(0x2A5, bytes(length))
    with pytest.raises(PiperCodecError, match="data bytes"):
        codec.decode_command(0x155, bytes(length))


@pytest.mark.parametrize(
    ("arbitration_id", "payload"),
    [
        (0x150, "03 00 00 00 00 00 00 00"),  # e-stop code 3 does not exist
        (0x151, "01 01 65 00 00 00 00 00"),  # 101 %
        (0x159, "00 00 00 00 03 E8 04 00"),  # gripper code 4
        (0x471, "07 03 00 00 00 00 00 00"),  # enable code 3
        (0x471, "08 02 00 00 00 00 00 00"),  # motor 8
        (0x4AF, "02"),  # not a query
    ],
)
def test_invalid_command_fields_raise_codec_error(arbitration_id, payload):
    with pytest.raises(PiperCodecError):
        codec.decode_command(arbitration_id, hexbytes(payload))


def test_encoding_out_of_range_raises_codec_error():
    with pytest.raises(PiperCodecError):
        codec.encode(JointTargetFrame(0, 2**31, 0))
    with pytest.raises(PiperCodecError):
        codec.encode(ModeCommand(speed_percent=101))
    with pytest.raises(PiperCodecError):
        codec.encode(GripperCommand(0, effort_mnm=5001))
    with pytest.raises(PiperCodecError):
        codec.encode(JointTargetFrame(3, 0, 0))
    with pytest.raises(PiperCodecError):
        codec.encode(ArmStatus(), feedback_offset=0x30)


# --- firmware reply ----------------------------------------------------------------------------------------
def test_firmware_reply_layout_and_assembly():
    chunks = codec.build_firmware_reply("H-V1.2-1", "S-V1.8-8", date="240612")
    assert len(chunks) == 11 and all(len(c) == 8 for c in chunks)
    raw = b"".join(chunks)
    assert raw[0:8] == b"H-V1.2-1" and raw[32:38] == b"ARM_MC" and raw[60:68] == b"S-V1.8-8" and raw[68:74] == b"240612"
    assembler = FirmwareAssembler()
    results = [assembler.feed(c) for c in chunks]
    assert results[:10] == [None] * 10
    info = results[10]
    assert (info.software, info.hardware, info.node_type, info.date) == ("S-V1.8-8", "H-V1.2-1", "ARM_MC", "240612")
    assert info.software_version == (1, 8, 8)
    assert assembler.pending == 0


def test_firmware_assembler_finds_software_version_anywhere_like_the_sdk():
    raw = bytearray(88)
    raw[20:28] = b"S-V1.6-3"
    info = codec.parse_firmware_reply(bytes(raw))
    assert info.software == "S-V1.6-3" and info.hardware is None


def test_firmware_assembler_ignores_another_hosts_query_and_resets():
    assembler = FirmwareAssembler()
    assert assembler.feed(codec.FirmwareQuery().payload()) is None
    assert assembler.pending == 0 and assembler.skipped_queries == 1
    assembler.feed(b"garbage!")
    assembler.reset()
    info = None
    for chunk in codec.build_firmware_reply():
        info = assembler.feed(chunk)
    assert info is not None and info.software == "S-V1.8-8"
    with pytest.raises(PiperCodecError):
        assembler.feed(b"short")


def test_parse_software_version():
    assert codec.parse_software_version("S-V1.8-8") == (1, 8, 8)
    assert codec.parse_software_version("S-V1.10-12") == (1, 10, 12)
    assert codec.parse_software_version("unknown") is None


# --- faults ---------------------------------------------------------------------------------------------
from drivers.piper import faults  # noqa: E402
from drivers.piper.faults import ArmFault, ArmFaultKind, FaultKind, MotorFault  # noqa: E402


@pytest.mark.parametrize(
    ("status_byte", "kind"),
    [
        (0x41, FaultKind.UNDER_VOLTAGE),
        (0x42, FaultKind.MOTOR_OVER_TEMPERATURE),
        (0x44, FaultKind.OVER_CURRENT),
        (0x48, FaultKind.DRIVER_OVER_TEMPERATURE),
        (0x50, FaultKind.COLLISION_PROTECTION),
        (0x60, FaultKind.DRIVER_ERROR),
        (0xC0, FaultKind.STALLED),
    ],
)
@pytest.mark.parametrize("motor", [1, 3, 6])
def test_low_speed_status_bits_name_each_fault_and_its_motor(status_byte, kind, motor):
    msg = codec.decode_feedback(0x260 + motor, bytes((0x01, 0xE0, 0x00, 0x19, 0x19, status_byte, 0x00, 0x00)))
    assert msg.enabled  # bit 6 is the enable bit, not a fault
    assert [(f.motor, f.fault, f.bit) for f in msg.faults] == [(motor, kind, None)]
    assert msg.faults[0].description.startswith(f"motor {motor}: {kind.value}")


def test_healthy_capture_has_no_faults():
    assert codec.decode_feedback(0x261, hexbytes("01 e0 00 19 19 40 00 00")).faults == ()
    assert codec.decode_feedback(0x2A1, hexbytes("01 00 01 00 00 00 00 00")).faults == ()
    assert codec.decode_feedback(0x2A8, hexbytes("00 00 88 b8 03 e8 c0 00")).faults == ()


def test_fault_readings_are_attached_to_the_faults_they_explain():
    # motor 5: 24.1 V, driver 72 degC, motor 80 degC, bus 3.25 A; under-voltage, both over-temps, over-current
    msg = codec.decode_feedback(0x265, hexbytes("00 f1 00 48 50 4f 0c b2"))
    assert [f.description for f in msg.faults] == [
        "motor 5: under-voltage (24.1 V)",
        "motor 5: motor over-temperature (motor 80 °C)",
        "motor 5: over-current (bus 3.25 A)",
        "motor 5: driver over-temperature (driver 72 °C)",
    ]


@pytest.mark.parametrize(
    ("bit", "kind"),
    [(0, FaultKind.UNDER_VOLTAGE), (1, FaultKind.MOTOR_OVER_TEMPERATURE), (2, FaultKind.OVER_CURRENT),
     (3, FaultKind.DRIVER_OVER_TEMPERATURE), (4, FaultKind.SENSOR_FAULT), (5, FaultKind.DRIVER_ERROR)],
)
def test_gripper_status_bits_are_gripper_faults(bit, kind):
    msg = codec.decode_feedback(0x2A8, bytes((0, 0, 0x88, 0xB8, 0x03, 0xE8, 0xC0 | (1 << bit), 0)))
    assert msg.faults == (MotorFault(faults.GRIPPER_MOTOR, kind),)
    assert msg.faults[0].description == f"gripper: {kind.value}"


@pytest.mark.parametrize(
    ("code", "kind"),
    [(0x01, ArmFaultKind.EMERGENCY_STOP), (0x02, ArmFaultKind.NO_SOLUTION), (0x03, ArmFaultKind.SINGULARITY),
     (0x04, ArmFaultKind.TARGET_EXCEEDS_LIMIT), (0x05, ArmFaultKind.JOINT_COMMUNICATION_ERROR),
     (0x06, ArmFaultKind.BRAKE_NOT_RELEASED), (0x07, ArmFaultKind.COLLISION), (0x08, ArmFaultKind.TEACH_OVERSPEED),
     (0x09, ArmFaultKind.JOINT_ABNORMAL), (0x0A, ArmFaultKind.OTHER_ERROR),
     (0x0E, ArmFaultKind.CONTROLLER_OVER_TEMPERATURE), (0x0F, ArmFaultKind.BRAKE_RESISTOR_OVER_TEMPERATURE)],
)
def test_arm_status_codes_are_arm_faults(code, kind):
    msg = codec.decode_feedback(0x2A1, bytes((1, code, 1, 0, 0, 0, 0, 0)))
    assert msg.faults == (ArmFault(kind, code),)
    assert msg.faults[0].description == f"arm: {kind.value}"


@pytest.mark.parametrize("code", [0x00, 0x0B, 0x0C, 0x0D])
def test_normal_and_teach_states_are_not_faults(code):
    assert codec.decode_feedback(0x2A1, bytes((1, code, 1, 0, 0, 0, 0, 0))).faults == ()


def test_undocumented_arm_status_and_error_bits_are_reported_not_dropped():
    msg = codec.decode_feedback(0x2A1, hexbytes("01 42 01 00 00 00 c0 80"))
    assert [f.description for f in msg.faults] == [
        "arm: unknown arm status 0x42",
        "arm: unknown error-code bit 7 (0x2A1 bytes 6-7)",
        "arm: unknown error-code bit 14 (0x2A1 bytes 6-7)",
        "arm: unknown error-code bit 15 (0x2A1 bytes 6-7)",
    ]


def test_error_code_bits_name_the_joint():
    msg = codec.decode_feedback(0x2A1, hexbytes("01 04 01 00 00 00 04 12"))  # J3 limit; J2, J5 comms
    assert msg.faults == (
        ArmFault(ArmFaultKind.TARGET_EXCEEDS_LIMIT, 4),
        MotorFault(2, FaultKind.COMMUNICATION_ERROR),
        MotorFault(3, FaultKind.ANGLE_LIMIT),
        MotorFault(5, FaultKind.COMMUNICATION_ERROR),
    )
    assert faults.describe_faults(msg.faults) == (
        "arm: target exceeds a joint limit; motor 2: communication error; motor 3: angle limit exceeded; "
        "motor 5: communication error"
    )


def test_a_bit_the_table_does_not_name_is_reported_with_its_number(monkeypatch):
    # All eight 0x26x bits are named today; if a position turns out wrong and is taken out of the
    # table, that bit must still surface rather than vanish.
    monkeypatch.delitem(faults.MOTOR_STATUS_FAULT_BITS, 7)
    msg = codec.decode_feedback(0x264, hexbytes("01 e0 00 19 19 c0 00 00"))
    assert msg.faults == (MotorFault(4, FaultKind.UNKNOWN_BIT, bit=7),)
    assert msg.faults[0].description == "motor 4: unknown fault bit 7"
    assert faults.describe_faults([]) is None


def test_status_bit_builders_invert_the_decoders():
    for bit, kind in faults.MOTOR_STATUS_FAULT_BITS.items():
        assert faults.motor_status_bits(kind, enabled=True) == 0x40 | (1 << bit)
    for bit, kind in faults.GRIPPER_STATUS_FAULT_BITS.items():
        assert faults.gripper_status_bits(kind) == 1 << bit
    with pytest.raises(ValueError, match="no bit in the 0x26x status byte"):
        faults.motor_status_bits(FaultKind.SENSOR_FAULT)


# --- installation position ---------------------------------------------------------------------------------
@pytest.mark.parametrize(("name", "byte"), [("not_set", 0), ("horizontal", 1), ("left_side", 2), ("right_side", 3)])
def test_installation_position_is_mode_frame_byte_5(name, byte):
    command = ModeCommand(1, 1, 0, 0, install_pos=codec.INSTALL_POSITIONS[name])
    assert codec.encode(command) == (0x151, bytes((1, 1, 0, 0, 0, byte, 0, 0)))
    assert codec.decode_command(0x151, bytes((1, 1, 0, 0, 0, byte, 0, 0))) == command


def test_installation_position_outside_0_to_3_is_refused():
    with pytest.raises(PiperCodecError, match="install_pos"):
        codec.encode(ModeCommand(install_pos=4))
    with pytest.raises(PiperCodecError, match="installation byte"):
        codec.decode_command(0x151, hexbytes("01 01 64 00 00 04 00 00"))
