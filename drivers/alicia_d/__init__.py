"""Synria Alicia-D leader arm: serial codec (``codec``) and device driver (``device``)."""

from drivers.alicia_d.device import (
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
