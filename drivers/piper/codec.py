"""Pure codec for the AgileX Piper CAN protocol: typed messages <-> (arbitration_id, payload).

No I/O and no python-can here; the device driver and the simulator are both built on these
functions. Wire units: joints 0.001 deg, positions 0.001 mm, gripper stroke 0.001 mm (um),
effort 0.001 N*m; every multi-byte field is big-endian, signed fields are two's complement.

Every frame is classic CAN with a standard 11-bit ID and 8 data bytes (the SDK always pads to
8). The one exception accepted on decode is the firmware query, which pyAgxArm sends as a
single byte. A known ID with any other length raises `PiperCodecError`; an unknown ID decodes
to None. Callers count both, so nothing on the bus goes unaccounted.

ID relocation (0x470): the 0x2A1-0x2A8 feedback group can be shifted by 0x10/0x20, and the
0x150-0x15F control group likewise. The motor-info frames (0x25x, 0x26x) and the 0x47x/0x4AF
configuration frames are not relocated.
"""

from __future__ import annotations

import math
import re
import struct
from dataclasses import dataclass
from functools import lru_cache
from typing import ClassVar, Iterable, Sequence, Union

from . import faults as _faults


class PiperCodecError(ValueError):
    """A frame with a known ID whose payload cannot be a valid message (length or field value)."""


# --- protocol IDs (before any 0x470 offset) ---------------------------------------------------
ID_MOTION_CTRL_1 = 0x150  # e-stop / resume
ID_MODE = 0x151  # ctrl_mode, move_mode, speed %, mit flag
JOINT_TARGET_IDS = (0x155, 0x156, 0x157)  # J1/J2, J3/J4, J5/J6
ID_GRIPPER_CMD = 0x159
ID_MOTOR_ENABLE = 0x471
ID_LIMIT_QUERY = 0x472
ID_LIMIT_REPLY = 0x473
ID_FIRMWARE = 0x4AF  # query (host -> arm) and 11-frame ASCII reply (arm -> host)

ID_ARM_STATUS = 0x2A1
END_POSE_IDS = (0x2A2, 0x2A3, 0x2A4)  # X/Y, Z/RX, RY/RZ
JOINT_FEEDBACK_IDS = (0x2A5, 0x2A6, 0x2A7)
ID_GRIPPER_FEEDBACK = 0x2A8
HIGH_SPEED_IDS = tuple(range(0x251, 0x257))  # motor 1..6: speed, current, position
LOW_SPEED_IDS = tuple(range(0x261, 0x267))  # motor 1..6: voltage, temperatures, status bits

ALLOWED_ID_OFFSETS = (0x00, 0x10, 0x20)

FRAME_LENGTH = 8
FIRMWARE_REPLY_FRAMES = 11
FIRMWARE_REPLY_LENGTH = FIRMWARE_REPLY_FRAMES * FRAME_LENGTH

# 0x150 byte 0
ESTOP_NONE = 0x00
ESTOP_STOP = 0x01
ESTOP_RESUME = 0x02  # "reset": clears mode and errors, removes motor power (the arm falls)

# 0x151 byte 0 / 0x2A1 byte 0
CTRL_MODE_STANDBY = 0x00
CTRL_MODE_CAN = 0x01
# 0x151 byte 1 / 0x2A1 byte 2
MOVE_MODE_P = 0x00
MOVE_MODE_J = 0x01
MOVE_MODE_L = 0x02
MOVE_MODE_C = 0x03
MOVE_MODE_MIT = 0x04
# 0x151 byte 3
MIT_FLAG_POSITION_VELOCITY = 0x00
MIT_FLAG_MIT = 0xAD
# 0x151 byte 5 (fw >= V1.5-2): installation position; 0 leaves the stored setting unchanged
INSTALL_POS_NOT_SET = 0x00
INSTALL_POS_HORIZONTAL = 0x01  # upright on a horizontal surface
INSTALL_POS_LEFT_SIDE = 0x02
INSTALL_POS_RIGHT_SIDE = 0x03
INSTALL_POSITIONS = {
    "not_set": INSTALL_POS_NOT_SET,
    "horizontal": INSTALL_POS_HORIZONTAL,
    "left_side": INSTALL_POS_LEFT_SIDE,
    "right_side": INSTALL_POS_RIGHT_SIDE,
}

# 0x159 byte 6
GRIPPER_DISABLE = 0x00
GRIPPER_ENABLE = 0x01
GRIPPER_DISABLE_CLEAR = 0x02
GRIPPER_ENABLE_CLEAR = 0x03
GRIPPER_SET_ZERO = 0xAE  # byte 7

# 0x471
MOTOR_ALL = 0x07  # what every official caller sends for "all joints (and gripper)"
MOTOR_ALL_DOC = 0xFF
ENABLE_CODE_DISABLE = 0x01
ENABLE_CODE_ENABLE = 0x02

# 0x2A1 byte 1
ARM_STATUS_NORMAL = 0x00
ARM_STATUS_ESTOP = 0x01
ARM_STATUS_NO_SOLUTION = 0x02
ARM_STATUS_SINGULARITY = 0x03
ARM_STATUS_TARGET_EXCEEDS_LIMIT = 0x04
ARM_STATUS_JOINT_COMM_ERROR = 0x05

# status bits in 0x26x byte 5 and 0x2A8 byte 6
STATUS_BIT_ENABLED = 1 << 6
STATUS_BIT_HOMED = 1 << 7  # gripper only

_MDEG_PER_RAD = 180_000.0 / math.pi

_S_PAIR = struct.Struct(">ii")
_S_MODE = struct.Struct(">BBBBBB2x")
_S_MOTION_1 = struct.Struct(">BBB5x")
_S_GRIPPER_CMD = struct.Struct(">iHBB")
_S_ENABLE = struct.Struct(">BB6x")
_S_QUERY = struct.Struct(">B7x")
_S_LIMIT_QUERY = struct.Struct(">BB6x")
_S_LIMIT_REPLY = struct.Struct(">BhhH1x")
_S_STATUS = struct.Struct(">BBBBBBH")
_S_GRIPPER_FB = struct.Struct(">ihBB")
_S_HIGH_SPEED = struct.Struct(">hhi")
_S_LOW_SPEED = struct.Struct(">HhbBH")


# --- unit conversions ----------------------------------------------------------------------------
def rad_to_mdeg(rad: float) -> int:
    """Radians -> 0.001 deg as sent on the wire (rounded, as the SDK does)."""
    return int(round(rad * _MDEG_PER_RAD))


def mdeg_to_rad(mdeg: int) -> float:
    return mdeg / _MDEG_PER_RAD


def m_to_um(metres: float) -> int:
    return int(round(metres * 1e6))


def um_to_m(um: int) -> float:
    return um * 1e-6


def nm_to_mnm(newton_metres: float) -> int:
    return int(round(newton_metres * 1000.0))


# --- messages --------------------------------------------------------------------------------------
def _pack(fmt: struct.Struct, *values: int) -> bytes:
    try:
        return fmt.pack(*values)
    except struct.error as exc:
        raise PiperCodecError(f"field out of range for its wire type: {values}: {exc}") from None


def _check_index(index: int, count: int, what: str) -> None:
    if not 0 <= index < count:
        raise PiperCodecError(f"{what} index {index} outside 0..{count - 1}")


@dataclass(frozen=True, slots=True)
class MotionCtrl1:
    """0x150: emergency stop (1), resume/reset (2); trajectory/teach bytes are kept at 0 by the SDK."""

    estop: int = ESTOP_NONE
    track_ctrl: int = 0
    teach_ctrl: int = 0
    GROUP: ClassVar[str] = "control"

    def base_id(self) -> int:
        return ID_MOTION_CTRL_1

    def payload(self) -> bytes:
        return _pack(_S_MOTION_1, self.estop, self.track_ctrl, self.teach_ctrl)


@dataclass(frozen=True, slots=True)
class ModeCommand:
    """0x151: control mode, move mode, speed % and MIT flag. Joint streaming uses `01 01 SS 00`."""

    ctrl_mode: int = CTRL_MODE_CAN
    move_mode: int = MOVE_MODE_J
    speed_percent: int = 100
    mit_flag: int = MIT_FLAG_POSITION_VELOCITY
    dwell_s: int = 0
    install_pos: int = INSTALL_POS_NOT_SET
    GROUP: ClassVar[str] = "control"

    def base_id(self) -> int:
        return ID_MODE

    def payload(self) -> bytes:
        if not 0 <= self.speed_percent <= 100:
            raise PiperCodecError(f"speed_percent {self.speed_percent} outside 0..100")
        if self.install_pos not in INSTALL_POSITIONS.values():
            raise PiperCodecError(f"install_pos {self.install_pos:#x} is not one of 0x00..0x03")
        return _pack(
            _S_MODE, self.ctrl_mode, self.move_mode, self.speed_percent, self.mit_flag, self.dwell_s, self.install_pos
        )


@dataclass(frozen=True, slots=True)
class JointTargetFrame:
    """0x155 + index: two joint targets in 0.001 deg (index 0: J1/J2, 1: J3/J4, 2: J5/J6)."""

    index: int
    first_mdeg: int
    second_mdeg: int
    GROUP: ClassVar[str] = "control"

    def base_id(self) -> int:
        _check_index(self.index, 3, "joint target frame")
        return JOINT_TARGET_IDS[self.index]

    def payload(self) -> bytes:
        return _pack(_S_PAIR, self.first_mdeg, self.second_mdeg)


@dataclass(frozen=True, slots=True)
class GripperCommand:
    """0x159: stroke (um), effort (0.001 N*m, 0..5000), enable/clear code, set-zero flag."""

    stroke_um: int
    effort_mnm: int = 1000
    code: int = GRIPPER_ENABLE
    set_zero: int = 0
    GROUP: ClassVar[str] = "control"

    def base_id(self) -> int:
        return ID_GRIPPER_CMD

    def payload(self) -> bytes:
        if not 0 <= self.effort_mnm <= 5000:
            raise PiperCodecError(f"gripper effort {self.effort_mnm} mN*m outside 0..5000")
        if self.code not in (GRIPPER_DISABLE, GRIPPER_ENABLE, GRIPPER_DISABLE_CLEAR, GRIPPER_ENABLE_CLEAR):
            raise PiperCodecError(f"gripper code {self.code:#x} is not one of 0x00..0x03")
        return _pack(_S_GRIPPER_CMD, self.stroke_um, self.effort_mnm, self.code, self.set_zero)


@dataclass(frozen=True, slots=True)
class MotorEnable:
    """0x471: enable/disable one motor (1..6), or all with MOTOR_ALL (7)."""

    motor: int = MOTOR_ALL
    enable: bool = True
    GROUP: ClassVar[str] = "fixed"

    def base_id(self) -> int:
        return ID_MOTOR_ENABLE

    def payload(self) -> bytes:
        return _pack(_S_ENABLE, self.motor, ENABLE_CODE_ENABLE if self.enable else ENABLE_CODE_DISABLE)


@dataclass(frozen=True, slots=True)
class FirmwareQuery:
    """0x4AF `01 00 00 00 00 00 00 00`: ask for the 11-frame ASCII firmware reply."""

    GROUP: ClassVar[str] = "fixed"

    def base_id(self) -> int:
        return ID_FIRMWARE

    def payload(self) -> bytes:
        return _S_QUERY.pack(0x01)


@dataclass(frozen=True, slots=True)
class LimitQuery:
    """0x472: ask motor 1..6 for its angle/speed limits (kind 1 -> 0x473) or acc limit (kind 2)."""

    motor: int
    kind: int = 0x01
    GROUP: ClassVar[str] = "fixed"

    def base_id(self) -> int:
        return ID_LIMIT_QUERY

    def payload(self) -> bytes:
        return _pack(_S_LIMIT_QUERY, self.motor, self.kind)


@dataclass(frozen=True, slots=True)
class LimitReply:
    """0x473: firmware limits of one motor: angles in 0.1 deg; max speed raw (units disputed)."""

    motor: int
    max_angle_ddeg: int
    min_angle_ddeg: int
    max_speed_raw: int
    GROUP: ClassVar[str] = "fixed"

    def base_id(self) -> int:
        return ID_LIMIT_REPLY

    def payload(self) -> bytes:
        return _pack(_S_LIMIT_REPLY, self.motor, self.max_angle_ddeg, self.min_angle_ddeg, self.max_speed_raw)


@dataclass(frozen=True, slots=True)
class ArmStatus:
    """0x2A1: controller mode echo, arm status, move-mode echo and the error bits."""

    ctrl_mode: int = CTRL_MODE_STANDBY
    arm_status: int = ARM_STATUS_NORMAL
    mode_feed: int = MOVE_MODE_P
    teach_status: int = 0
    motion_status: int = 0  # 0 reached target, 1 moving
    trajectory_point: int = 0
    err_code: int = 0  # byte 6 bits 0-5: J1-J6 angle limit; byte 7 bits 0-5: J1-J6 comms error
    GROUP: ClassVar[str] = "feedback"

    def base_id(self) -> int:
        return ID_ARM_STATUS

    def payload(self) -> bytes:
        return _pack(
            _S_STATUS,
            self.ctrl_mode,
            self.arm_status,
            self.mode_feed,
            self.teach_status,
            self.motion_status,
            self.trajectory_point,
            self.err_code,
        )

    @property
    def limit_error_mask(self) -> int:
        """Bit i set: joint i+1 target exceeds its limit."""
        return (self.err_code >> 8) & 0x3F

    @property
    def comm_error_mask(self) -> int:
        """Bit i set: joint i+1 reports a communication error."""
        return self.err_code & 0x3F

    @property
    def faults(self) -> tuple[_faults.Fault, ...]:
        return _faults.arm_status_faults(self.arm_status, self.err_code)


@dataclass(frozen=True, slots=True)
class EndPoseFrame:
    """0x2A2 + index, flange pose: index 0 = X, Y (0.001 mm); 1 = Z (0.001 mm), RX; 2 = RY, RZ (0.001 deg)."""

    index: int
    first: int
    second: int
    GROUP: ClassVar[str] = "feedback"

    def base_id(self) -> int:
        _check_index(self.index, 3, "end pose frame")
        return END_POSE_IDS[self.index]

    def payload(self) -> bytes:
        return _pack(_S_PAIR, self.first, self.second)


@dataclass(frozen=True, slots=True)
class JointFeedbackFrame:
    """0x2A5 + index: measured joint angles in 0.001 deg (index 0: J1/J2, 1: J3/J4, 2: J5/J6)."""

    index: int
    first_mdeg: int
    second_mdeg: int
    GROUP: ClassVar[str] = "feedback"

    def base_id(self) -> int:
        _check_index(self.index, 3, "joint feedback frame")
        return JOINT_FEEDBACK_IDS[self.index]

    def payload(self) -> bytes:
        return _pack(_S_PAIR, self.first_mdeg, self.second_mdeg)


@dataclass(frozen=True, slots=True)
class GripperFeedback:
    """0x2A8: stroke (um), effort (0.001 N*m), status bits (0-5 faults, 6 enabled, 7 homed), unit flag."""

    stroke_um: int
    effort_mnm: int = 0
    status_bits: int = 0
    unit_flag: int = 0  # pyAgxArm: 0x01 = stroke is an angle in 0.001 deg
    GROUP: ClassVar[str] = "feedback"

    def base_id(self) -> int:
        return ID_GRIPPER_FEEDBACK

    def payload(self) -> bytes:
        return _pack(_S_GRIPPER_FB, self.stroke_um, self.effort_mnm, self.status_bits, self.unit_flag)

    @property
    def enabled(self) -> bool:
        return bool(self.status_bits & STATUS_BIT_ENABLED)

    @property
    def faults(self) -> tuple[_faults.MotorFault, ...]:
        return _faults.gripper_faults(self.status_bits)


@dataclass(frozen=True, slots=True)
class MotorHighSpeed:
    """0x250 + motor: speed (0.001 rad/s), current (0.001 A), position (0.001 rad)."""

    motor: int  # 1..6
    speed_mrad_s: int = 0
    current_ma: int = 0
    position_mrad: int = 0
    GROUP: ClassVar[str] = "fixed"

    def base_id(self) -> int:
        _check_index(self.motor - 1, 6, "motor")
        return HIGH_SPEED_IDS[self.motor - 1]

    def payload(self) -> bytes:
        return _pack(_S_HIGH_SPEED, self.speed_mrad_s, self.current_ma, self.position_mrad)


@dataclass(frozen=True, slots=True)
class MotorLowSpeed:
    """0x260 + motor: voltage (0.1 V), driver/motor temperature (deg C), status bits (see `faults`), bus current (mA)."""

    motor: int  # 1..6
    voltage_dv: int = 480
    driver_temp_c: int = 25
    motor_temp_c: int = 25
    status_bits: int = 0
    bus_current_ma: int = 0
    GROUP: ClassVar[str] = "fixed"

    def base_id(self) -> int:
        _check_index(self.motor - 1, 6, "motor")
        return LOW_SPEED_IDS[self.motor - 1]

    def payload(self) -> bytes:
        return _pack(
            _S_LOW_SPEED, self.voltage_dv, self.driver_temp_c, self.motor_temp_c, self.status_bits, self.bus_current_ma
        )

    @property
    def enabled(self) -> bool:
        return bool(self.status_bits & STATUS_BIT_ENABLED)

    @property
    def faults(self) -> tuple[_faults.MotorFault, ...]:
        return _faults.motor_faults(
            self.motor,
            self.status_bits,
            voltage_v=self.voltage_dv / 10,
            driver_temp_c=self.driver_temp_c,
            motor_temp_c=self.motor_temp_c,
            bus_current_a=self.bus_current_ma / 1000,
        )


@dataclass(frozen=True, slots=True)
class FirmwareChunk:
    """One 8-byte slice of the 88-byte ASCII firmware reply on 0x4AF."""

    data: bytes
    GROUP: ClassVar[str] = "fixed"

    def base_id(self) -> int:
        return ID_FIRMWARE

    def payload(self) -> bytes:
        if len(self.data) != FRAME_LENGTH:
            raise PiperCodecError(f"firmware chunk must be 8 bytes, got {len(self.data)}")
        return bytes(self.data)


CommandMessage = Union[MotionCtrl1, ModeCommand, JointTargetFrame, GripperCommand, MotorEnable, FirmwareQuery, LimitQuery]
FeedbackMessage = Union[
    ArmStatus,
    EndPoseFrame,
    JointFeedbackFrame,
    GripperFeedback,
    MotorHighSpeed,
    MotorLowSpeed,
    FirmwareChunk,
    LimitReply,
]
Message = Union[CommandMessage, FeedbackMessage]


# --- encoding ----------------------------------------------------------------------------------
def _check_offset(offset: int) -> None:
    if offset not in ALLOWED_ID_OFFSETS:
        raise PiperCodecError(f"ID offset {offset:#x} is not one of 0x00, 0x10, 0x20")


def encode(message: Message, *, control_offset: int = 0, feedback_offset: int = 0) -> tuple[int, bytes]:
    """Typed message -> (arbitration_id, 8 data bytes). Raises PiperCodecError for out-of-range fields."""
    _check_offset(control_offset)
    _check_offset(feedback_offset)
    base = message.base_id()
    if message.GROUP == "control":
        base += control_offset
    elif message.GROUP == "feedback":
        base += feedback_offset
    return base, message.payload()


def joint_target_frames(joints_mdeg: Sequence[int]) -> tuple[JointTargetFrame, JointTargetFrame, JointTargetFrame]:
    if len(joints_mdeg) != 6:
        raise PiperCodecError(f"expected 6 joint targets, got {len(joints_mdeg)}")
    j = [int(v) for v in joints_mdeg]
    return (JointTargetFrame(0, j[0], j[1]), JointTargetFrame(1, j[2], j[3]), JointTargetFrame(2, j[4], j[5]))


def joint_feedback_frames(joints_mdeg: Sequence[int]) -> tuple[JointFeedbackFrame, JointFeedbackFrame, JointFeedbackFrame]:
    if len(joints_mdeg) != 6:
        raise PiperCodecError(f"expected 6 joint values, got {len(joints_mdeg)}")
    j = [int(v) for v in joints_mdeg]
    return (JointFeedbackFrame(0, j[0], j[1]), JointFeedbackFrame(1, j[2], j[3]), JointFeedbackFrame(2, j[4], j[5]))


# --- decoding ------------------------------------------------------------------------------------
def _require_length(arbitration_id: int, data: bytes, minimum: int = FRAME_LENGTH) -> None:
    if not minimum <= len(data) <= FRAME_LENGTH:
        expected = "8" if minimum == FRAME_LENGTH else f"{minimum}..8"
        raise PiperCodecError(f"frame {arbitration_id:#05x}: {len(data)} data bytes, expected {expected}")


@lru_cache(maxsize=8)
def _feedback_table(feedback_offset: int) -> dict[int, int]:
    """On-bus ID -> protocol ID for frames the arm sends."""
    _check_offset(feedback_offset)
    table = {base + feedback_offset: base for base in (ID_ARM_STATUS, *END_POSE_IDS, *JOINT_FEEDBACK_IDS, ID_GRIPPER_FEEDBACK)}
    for base in (*HIGH_SPEED_IDS, *LOW_SPEED_IDS, ID_FIRMWARE, ID_LIMIT_REPLY):
        table[base] = base
    return table


@lru_cache(maxsize=8)
def _command_table(control_offset: int) -> dict[int, int]:
    """On-bus ID -> protocol ID for frames the host sends."""
    _check_offset(control_offset)
    table = {base + control_offset: base for base in (ID_MOTION_CTRL_1, ID_MODE, *JOINT_TARGET_IDS, ID_GRIPPER_CMD)}
    for base in (ID_MOTOR_ENABLE, ID_FIRMWARE, ID_LIMIT_QUERY):
        table[base] = base
    return table


def feedback_protocol_id(arbitration_id: int, feedback_offset: int = 0) -> int | None:
    """The protocol ID (offset removed) of a frame the arm sends, or None if it is not one."""
    return _feedback_table(feedback_offset).get(arbitration_id)


def command_protocol_id(arbitration_id: int, control_offset: int = 0) -> int | None:
    return _command_table(control_offset).get(arbitration_id)


def decode_feedback(arbitration_id: int, data: bytes | bytearray, *, feedback_offset: int = 0) -> FeedbackMessage | None:
    """Arm -> host frame -> typed message; None for an ID the arm does not send; PiperCodecError if malformed."""
    base = _feedback_table(feedback_offset).get(arbitration_id)
    if base is None:
        return None
    data = bytes(data)
    _require_length(arbitration_id, data)
    if base in JOINT_FEEDBACK_IDS:
        a, b = _S_PAIR.unpack(data)
        return JointFeedbackFrame(base - JOINT_FEEDBACK_IDS[0], a, b)
    if base == ID_ARM_STATUS:
        return ArmStatus(*_S_STATUS.unpack(data))
    if base in HIGH_SPEED_IDS:
        return MotorHighSpeed(base - HIGH_SPEED_IDS[0] + 1, *_S_HIGH_SPEED.unpack(data[:8]))
    if base in END_POSE_IDS:
        a, b = _S_PAIR.unpack(data)
        return EndPoseFrame(base - END_POSE_IDS[0], a, b)
    if base == ID_GRIPPER_FEEDBACK:
        return GripperFeedback(*_S_GRIPPER_FB.unpack(data))
    if base in LOW_SPEED_IDS:
        return MotorLowSpeed(base - LOW_SPEED_IDS[0] + 1, *_S_LOW_SPEED.unpack(data))
    if base == ID_FIRMWARE:
        return FirmwareChunk(data)
    if base == ID_LIMIT_REPLY:
        return LimitReply(*_S_LIMIT_REPLY.unpack(data))
    raise AssertionError(f"unhandled feedback id {base:#x}")  # table and branches out of sync


def decode_command(arbitration_id: int, data: bytes | bytearray, *, control_offset: int = 0) -> CommandMessage | None:
    """Host -> arm frame -> typed message; None for an ID the host does not send; PiperCodecError if malformed."""
    base = _command_table(control_offset).get(arbitration_id)
    if base is None:
        return None
    data = bytes(data)
    if base == ID_FIRMWARE:
        _require_length(arbitration_id, data, minimum=1)
        if data[0] != 0x01:
            raise PiperCodecError(f"firmware query byte 0 is {data[0]:#04x}, expected 0x01")
        return FirmwareQuery()
    _require_length(arbitration_id, data)
    if base in JOINT_TARGET_IDS:
        a, b = _S_PAIR.unpack(data)
        return JointTargetFrame(base - JOINT_TARGET_IDS[0], a, b)
    if base == ID_MODE:
        ctrl, move, speed, mit, dwell, install = _S_MODE.unpack(data)
        if speed > 100:
            raise PiperCodecError(f"mode frame speed {speed}% above 100")
        if install not in INSTALL_POSITIONS.values():
            raise PiperCodecError(f"mode frame installation byte {install:#04x} is not one of 0x00..0x03")
        return ModeCommand(ctrl, move, speed, mit, dwell, install)
    if base == ID_GRIPPER_CMD:
        stroke, effort, code, zero = _S_GRIPPER_CMD.unpack(data)
        if code > GRIPPER_ENABLE_CLEAR:
            raise PiperCodecError(f"gripper code {code:#04x} is not one of 0x00..0x03")
        return GripperCommand(stroke, effort, code, zero)
    if base == ID_MOTION_CTRL_1:
        estop, track, teach = _S_MOTION_1.unpack(data)
        if estop > ESTOP_RESUME:
            raise PiperCodecError(f"0x150 byte 0 is {estop:#04x}, expected 0x00..0x02")
        return MotionCtrl1(estop, track, teach)
    if base == ID_MOTOR_ENABLE:
        motor, code = _S_ENABLE.unpack(data)
        if code not in (ENABLE_CODE_DISABLE, ENABLE_CODE_ENABLE):
            raise PiperCodecError(f"0x471 byte 1 is {code:#04x}, expected 0x01 (disable) or 0x02 (enable)")
        if not (1 <= motor <= 7 or motor == MOTOR_ALL_DOC):
            raise PiperCodecError(f"0x471 motor {motor} is not 1..7 or 0xFF")
        return MotorEnable(motor, code == ENABLE_CODE_ENABLE)
    if base == ID_LIMIT_QUERY:
        motor, kind = _S_LIMIT_QUERY.unpack(data)
        return LimitQuery(motor, kind)
    raise AssertionError(f"unhandled command id {base:#x}")  # table and branches out of sync


# --- firmware reply ------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class FirmwareInfo:
    software: str | None  # e.g. "S-V1.8-8"
    hardware: str | None  # e.g. "H-V1.2-1"
    node_type: str
    date: str
    raw: bytes

    @property
    def software_version(self) -> tuple[int, int, int] | None:
        return parse_software_version(self.software or "")


_VERSION_RE = re.compile(r"S-V(\d+)\.(\d+)-(\d+)")


def parse_software_version(text: str) -> tuple[int, int, int] | None:
    """"S-V1.8-8" -> (1, 8, 8); None if the text holds no such version."""
    match = _VERSION_RE.search(text)
    return None if match is None else (int(match[1]), int(match[2]), int(match[3]))


def _ascii_field(raw: bytes) -> str:
    return raw.split(b"\x00", 1)[0].decode("ascii", errors="replace").strip()


def _tagged_field(raw: bytes, tag: bytes) -> str | None:
    # The SDK finds the software version by its "S-V" prefix rather than trusting offsets.
    at = raw.find(tag)
    return None if at < 0 else _ascii_field(raw[at : at + 8])


def parse_firmware_reply(raw: bytes) -> FirmwareInfo:
    """The 88 assembled bytes -> FirmwareInfo (hardware 0-7, node type 32-37, software 60-67, date 68-73)."""
    raw = bytes(raw)
    hardware = _tagged_field(raw, b"H-V") or (_ascii_field(raw[0:8]) or None)
    return FirmwareInfo(
        software=_tagged_field(raw, b"S-V"),
        hardware=hardware,
        node_type=_ascii_field(raw[32:38]),
        date=_ascii_field(raw[68:74]),
        raw=raw,
    )


def build_firmware_reply(
    hardware: str = "H-V1.2-1",
    software: str = "S-V1.8-8",
    *,
    node_type: str = "ARM_MC",
    date: str = "250101",
    motor_ratio: bytes = b"\x00\x00",
    node_number: bytes = b"01",
) -> tuple[bytes, ...]:
    """The 11 eight-byte ASCII chunks an arm sends in answer to 0x4AF (used by the simulator)."""
    blob = bytearray(FIRMWARE_REPLY_LENGTH)

    def put(offset: int, width: int, value: bytes) -> None:
        if len(value) > width:
            raise PiperCodecError(f"firmware field {value!r} longer than {width} bytes")
        blob[offset : offset + len(value)] = value

    put(0, 8, hardware.encode("ascii"))
    put(16, 2, motor_ratio)
    put(32, 6, node_type.encode("ascii"))
    put(60, 8, software.encode("ascii"))
    put(68, 6, date.encode("ascii"))
    put(76, 2, node_number)
    return tuple(bytes(blob[i : i + 8]) for i in range(0, FIRMWARE_REPLY_LENGTH, 8))


class FirmwareAssembler:
    """Collects 0x4AF chunks in arrival order; returns FirmwareInfo when the 11th arrives.

    Pure state machine: the caller resets it before sending a query and when chunks stop
    arriving for too long, so a lost chunk cannot shift every later reply.
    """

    def __init__(self) -> None:
        self._chunks: list[bytes] = []
        self.completed = 0
        self.skipped_queries = 0

    def reset(self) -> None:
        self._chunks.clear()

    @property
    def pending(self) -> int:
        return len(self._chunks)

    def feed(self, chunk: bytes) -> FirmwareInfo | None:
        chunk = bytes(chunk)
        if len(chunk) != FRAME_LENGTH:
            raise PiperCodecError(f"firmware chunk must be 8 bytes, got {len(chunk)}")
        if not self._chunks and chunk == FirmwareQuery().payload():
            # Another host's query seen on a shared bus, not the start of a reply.
            self.skipped_queries += 1
            return None
        self._chunks.append(chunk)
        if len(self._chunks) < FIRMWARE_REPLY_FRAMES:
            return None
        raw = b"".join(self._chunks)
        self._chunks.clear()
        self.completed += 1
        return parse_firmware_reply(raw)


def iter_encoded(messages: Iterable[Message], *, control_offset: int = 0, feedback_offset: int = 0) -> list[tuple[int, bytes]]:
    return [encode(m, control_offset=control_offset, feedback_offset=feedback_offset) for m in messages]
