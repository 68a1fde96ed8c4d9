"""AgileX Piper follower arm: pure CAN codec (`codec`), fault decoding (`faults`), limits table
(`limits`) and the python-can device driver (`Piper`)."""

from .codec import INSTALL_POSITIONS, PiperCodecError
from .device import (
    CommandRecord,
    FollowerState,
    MotorStatus,
    Piper,
    PiperBusError,
    PiperConfig,
    PiperEnableError,
    PiperError,
    PiperFirmwareError,
    PiperNotConnectedError,
    PiperStats,
)
from .faults import GRIPPER_MOTOR, ArmFault, ArmFaultKind, Fault, FaultKind, MotorFault, describe_faults
from .limits import GRIPPER_MAX_M, JOINT_LIMITS_RAD

__all__ = [
    "ArmFault",
    "ArmFaultKind",
    "CommandRecord",
    "Fault",
    "FaultKind",
    "FollowerState",
    "GRIPPER_MAX_M",
    "GRIPPER_MOTOR",
    "INSTALL_POSITIONS",
    "JOINT_LIMITS_RAD",
    "MotorFault",
    "MotorStatus",
    "Piper",
    "PiperBusError",
    "PiperCodecError",
    "PiperConfig",
    "PiperEnableError",
    "PiperError",
    "PiperFirmwareError",
    "PiperNotConnectedError",
    "PiperStats",
    "describe_faults",
]
