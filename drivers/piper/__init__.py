"""AgileX Piper follower arm: pure CAN codec (`codec`), limits table (`limits`) and the
python-can device driver (`Piper`)."""

from .codec import PiperCodecError
from .device import (
    CommandRecord,
    FollowerState,
    Piper,
    PiperBusError,
    PiperConfig,
    PiperEnableError,
    PiperError,
    PiperFirmwareError,
    PiperNotConnectedError,
    PiperStats,
)
from .limits import GRIPPER_MAX_M, JOINT_LIMITS_RAD

__all__ = [
    "CommandRecord",
    "FollowerState",
    "GRIPPER_MAX_M",
    "JOINT_LIMITS_RAD",
    "Piper",
    "PiperBusError",
    "PiperCodecError",
    "PiperConfig",
    "PiperEnableError",
    "PiperError",
    "PiperFirmwareError",
    "PiperNotConnectedError",
    "PiperStats",
]
