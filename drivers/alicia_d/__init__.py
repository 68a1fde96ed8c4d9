"""Synria Alicia-D leader arm: serial codec (``codec``) and device driver (``device``)."""

from drivers.alicia_d.device import (
    JOINT_NAMES,
    REZERO_CONFIRMATION,
    AliciaD,
    AliciaDConfig,
    AliciaDConnectionError,
    AliciaDError,
    LeaderInfo,
    LeaderSample,
    LeaderStats,
    LeaderTiming,
    measure_timing,
)

__all__ = [
    "JOINT_NAMES",
    "REZERO_CONFIRMATION",
    "AliciaD",
    "AliciaDConfig",
    "AliciaDConnectionError",
    "AliciaDError",
    "LeaderInfo",
    "LeaderSample",
    "LeaderStats",
    "LeaderTiming",
    "measure_timing",
]
