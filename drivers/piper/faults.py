"""Piper fault bits -> typed faults with a name and a motor number (pure: no I/O, no state).

Three feedback sources carry faults:

* 0x261-0x266 byte 5, one status byte per joint motor (1..6);
* 0x2A8 byte 6, the gripper's status byte (reported as motor 7, the number 0x471 uses for it);
* 0x2A1, the arm status: byte 1 is an arm-level status code, bytes 6-7 hold per-joint
  angle-limit (byte 6) and communication-error (byte 7) bits.

Bit positions are the ones piper_sdk decodes (`ArmMsgFeedbackLowSpd.foc_status_code`,
`ArmMsgFeedbackGripper.status_code`, `ArmMsgFeedbackStatus.err_code`). On a real arm only the
enable bit (0x26x bit 6) has been seen set (capture `01 e0 00 19 19 40 00 00`); every fault bit
position is taken from the SDK's code and is unconfirmed on hardware. So that a wrong position
or an undocumented bit cannot pass unnoticed, a set bit that the tables below do not name is
reported as `FaultKind.UNKNOWN_BIT` with its bit number, an arm status code outside the
documented list as `ArmFaultKind.UNKNOWN_STATUS` with its value, and the raw status bytes stay
available next to the decoded faults.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Iterable, Union

GRIPPER_MOTOR = 7  # the gripper's number in 0x471


class FaultKind(enum.Enum):
    """A fault of one motor (or of the gripper); the value reads well in a message."""

    UNDER_VOLTAGE = "under-voltage"
    MOTOR_OVER_TEMPERATURE = "motor over-temperature"
    OVER_CURRENT = "over-current"
    DRIVER_OVER_TEMPERATURE = "driver over-temperature"
    COLLISION_PROTECTION = "collision protection"
    DRIVER_ERROR = "driver error"
    STALLED = "stalled"
    SENSOR_FAULT = "sensor fault"  # gripper only
    ANGLE_LIMIT = "angle limit exceeded"  # 0x2A1 byte 6
    COMMUNICATION_ERROR = "communication error"  # 0x2A1 byte 7
    UNKNOWN_BIT = "unknown fault bit"


class ArmFaultKind(enum.Enum):
    """A fault of the arm as a whole: 0x2A1 byte 1, or an undocumented 0x2A1 error-code bit."""

    EMERGENCY_STOP = "emergency stop"
    NO_SOLUTION = "no IK solution"
    SINGULARITY = "singularity"
    TARGET_EXCEEDS_LIMIT = "target exceeds a joint limit"
    JOINT_COMMUNICATION_ERROR = "joint communication error"
    BRAKE_NOT_RELEASED = "joint brake not released"
    COLLISION = "collision"
    TEACH_OVERSPEED = "overspeed while drag teaching"
    JOINT_ABNORMAL = "joint status abnormal"
    OTHER_ERROR = "other error"
    CONTROLLER_OVER_TEMPERATURE = "main controller over-temperature"
    BRAKE_RESISTOR_OVER_TEMPERATURE = "brake resistor over-temperature"
    UNKNOWN_STATUS = "unknown arm status"
    UNKNOWN_ERROR_BIT = "unknown error-code bit"


@dataclass(frozen=True, slots=True)
class MotorFault:
    """One active fault of motor 1..6 (joints) or 7 (gripper).

    `bit` is set for `FaultKind.UNKNOWN_BIT`; `detail` carries the reading that goes with the
    fault when there is one (e.g. "driver 72 °C").
    """

    motor: int
    fault: FaultKind
    bit: int | None = None
    detail: str | None = None

    @property
    def description(self) -> str:
        where = "gripper" if self.motor == GRIPPER_MOTOR else f"motor {self.motor}"
        what = self.fault.value if self.bit is None else f"{self.fault.value} {self.bit}"
        return f"{where}: {what}" + (f" ({self.detail})" if self.detail else "")

    def __str__(self) -> str:
        return self.description


@dataclass(frozen=True, slots=True)
class ArmFault:
    """One arm-level fault. `code` is the 0x2A1 status value, or the bit number for an unknown error-code bit."""

    kind: ArmFaultKind
    code: int

    @property
    def description(self) -> str:
        if self.kind is ArmFaultKind.UNKNOWN_STATUS:
            return f"arm: {self.kind.value} 0x{self.code:02X}"
        if self.kind is ArmFaultKind.UNKNOWN_ERROR_BIT:
            return f"arm: {self.kind.value} {self.code} (0x2A1 bytes 6-7)"
        return f"arm: {self.kind.value}"

    def __str__(self) -> str:
        return self.description


Fault = Union[MotorFault, ArmFault]

# --- 0x261-0x266 byte 5 --------------------------------------------------------------------------
MOTOR_STATUS_ENABLED_BIT = 6
MOTOR_STATUS_FAULT_BITS: dict[int, FaultKind] = {
    0: FaultKind.UNDER_VOLTAGE,
    1: FaultKind.MOTOR_OVER_TEMPERATURE,
    2: FaultKind.OVER_CURRENT,
    3: FaultKind.DRIVER_OVER_TEMPERATURE,
    4: FaultKind.COLLISION_PROTECTION,
    5: FaultKind.DRIVER_ERROR,
    7: FaultKind.STALLED,
}

# --- 0x2A8 byte 6 ----------------------------------------------------------------------------------
GRIPPER_STATUS_ENABLED_BIT = 6
GRIPPER_STATUS_HOMED_BIT = 7
GRIPPER_STATUS_FAULT_BITS: dict[int, FaultKind] = {
    0: FaultKind.UNDER_VOLTAGE,
    1: FaultKind.MOTOR_OVER_TEMPERATURE,
    2: FaultKind.OVER_CURRENT,
    3: FaultKind.DRIVER_OVER_TEMPERATURE,
    4: FaultKind.SENSOR_FAULT,
    5: FaultKind.DRIVER_ERROR,
}

# --- 0x2A1 byte 1 ------------------------------------------------------------------------------------
ARM_STATUS_FAULTS: dict[int, ArmFaultKind] = {
    0x01: ArmFaultKind.EMERGENCY_STOP,
    0x02: ArmFaultKind.NO_SOLUTION,
    0x03: ArmFaultKind.SINGULARITY,
    0x04: ArmFaultKind.TARGET_EXCEEDS_LIMIT,
    0x05: ArmFaultKind.JOINT_COMMUNICATION_ERROR,
    0x06: ArmFaultKind.BRAKE_NOT_RELEASED,
    0x07: ArmFaultKind.COLLISION,
    0x08: ArmFaultKind.TEACH_OVERSPEED,
    0x09: ArmFaultKind.JOINT_ABNORMAL,
    0x0A: ArmFaultKind.OTHER_ERROR,
    0x0E: ArmFaultKind.CONTROLLER_OVER_TEMPERATURE,
    0x0F: ArmFaultKind.BRAKE_RESISTOR_OVER_TEMPERATURE,
}
# 0 normal, 0x0B-0x0D drag-teach record / execute / pause: states, not faults.
ARM_STATUS_NOT_FAULTS = frozenset({0x00, 0x0B, 0x0C, 0x0D})

# --- 0x2A1 bytes 6-7 as a big-endian u16 -------------------------------------------------------------
ERROR_CODE_ANGLE_LIMIT_SHIFT = 8  # byte 6 bits 0-5: J1..J6 angle limit exceeded
ERROR_CODE_COMM_SHIFT = 0  # byte 7 bits 0-5: J1..J6 communication error
ERROR_CODE_JOINT_MASK = 0x3F
ERROR_CODE_KNOWN_BITS = (ERROR_CODE_JOINT_MASK << ERROR_CODE_ANGLE_LIMIT_SHIFT) | (ERROR_CODE_JOINT_MASK << ERROR_CODE_COMM_SHIFT)


def _set_bits(value: int, width: int) -> Iterable[int]:
    return (bit for bit in range(width) if value & (1 << bit))


def _reading(value: float | None, fmt: str) -> str | None:
    return None if value is None or not math.isfinite(value) else fmt.format(value)


def motor_faults(
    motor: int,
    status_bits: int,
    *,
    voltage_v: float | None = None,
    driver_temp_c: float | None = None,
    motor_temp_c: float | None = None,
    bus_current_a: float | None = None,
) -> tuple[MotorFault, ...]:
    """Faults in one 0x26x status byte; readings, when given, are attached to the faults they explain."""
    if not status_bits & ~(1 << MOTOR_STATUS_ENABLED_BIT):
        return ()  # the usual case, checked on every state snapshot
    details = {
        FaultKind.UNDER_VOLTAGE: _reading(voltage_v, "{:.1f} V"),
        FaultKind.MOTOR_OVER_TEMPERATURE: _reading(motor_temp_c, "motor {:.0f} °C"),
        FaultKind.DRIVER_OVER_TEMPERATURE: _reading(driver_temp_c, "driver {:.0f} °C"),
        FaultKind.OVER_CURRENT: _reading(bus_current_a, "bus {:.2f} A"),
    }
    faults = []
    for bit in _set_bits(status_bits, 8):
        if bit == MOTOR_STATUS_ENABLED_BIT:
            continue
        kind = MOTOR_STATUS_FAULT_BITS.get(bit)
        if kind is None:
            faults.append(MotorFault(motor, FaultKind.UNKNOWN_BIT, bit=bit))
        else:
            faults.append(MotorFault(motor, kind, detail=details.get(kind)))
    return tuple(faults)


def gripper_faults(status_bits: int) -> tuple[MotorFault, ...]:
    """Faults in the 0x2A8 status byte (enabled and homed are states, not faults)."""
    if not status_bits & ~((1 << GRIPPER_STATUS_ENABLED_BIT) | (1 << GRIPPER_STATUS_HOMED_BIT)):
        return ()
    faults = []
    for bit in _set_bits(status_bits, 8):
        if bit in (GRIPPER_STATUS_ENABLED_BIT, GRIPPER_STATUS_HOMED_BIT):
            continue
        kind = GRIPPER_STATUS_FAULT_BITS.get(bit)
        faults.append(
            MotorFault(GRIPPER_MOTOR, FaultKind.UNKNOWN_BIT, bit=bit) if kind is None else MotorFault(GRIPPER_MOTOR, kind)
        )
    return tuple(faults)


def arm_status_faults(arm_status: int, err_code: int) -> tuple[Fault, ...]:
    """Faults in 0x2A1: the arm status code, then per-joint angle-limit and communication bits."""
    if arm_status == 0 and err_code == 0:
        return ()
    faults: list[Fault] = []
    kind = ARM_STATUS_FAULTS.get(arm_status)
    if kind is not None:
        faults.append(ArmFault(kind, arm_status))
    elif arm_status not in ARM_STATUS_NOT_FAULTS:
        faults.append(ArmFault(ArmFaultKind.UNKNOWN_STATUS, arm_status))
    for bit in _set_bits(err_code & ~ERROR_CODE_KNOWN_BITS, 16):
        faults.append(ArmFault(ArmFaultKind.UNKNOWN_ERROR_BIT, bit))
    for joint in range(6):
        if err_code & (1 << (ERROR_CODE_ANGLE_LIMIT_SHIFT + joint)):
            faults.append(MotorFault(joint + 1, FaultKind.ANGLE_LIMIT))
        if err_code & (1 << (ERROR_CODE_COMM_SHIFT + joint)):
            faults.append(MotorFault(joint + 1, FaultKind.COMMUNICATION_ERROR))
    return tuple(faults)


def motor_status_bits(*faults: FaultKind, enabled: bool = False) -> int:
    """The 0x26x status byte that carries these faults (for the simulator and tests)."""
    by_kind = {kind: bit for bit, kind in MOTOR_STATUS_FAULT_BITS.items()}
    value = 1 << MOTOR_STATUS_ENABLED_BIT if enabled else 0
    for kind in faults:
        if kind not in by_kind:
            raise ValueError(f"{kind.value!r} has no bit in the 0x26x status byte; one of {', '.join(k.value for k in by_kind)}")
        value |= 1 << by_kind[kind]
    return value


def gripper_status_bits(*faults: FaultKind) -> int:
    """The 0x2A8 status bits (faults only) that carry these faults."""
    by_kind = {kind: bit for bit, kind in GRIPPER_STATUS_FAULT_BITS.items()}
    value = 0
    for kind in faults:
        if kind not in by_kind:
            raise ValueError(f"{kind.value!r} has no bit in the 0x2A8 status byte; one of {', '.join(k.value for k in by_kind)}")
        value |= 1 << by_kind[kind]
    return value


def describe_faults(faults: Iterable[Fault]) -> str | None:
    """One line for a message, e.g. "motor 3: collision protection; motor 5: driver over-temperature (driver 72 °C)"."""
    text = "; ".join(f.description for f in faults)
    return text or None
