"""Piper joint and gripper limits (the SDK / pyAgxArm column of the protocol notes, section 3).

The driver clamps every command to these as the last line of defence; the application clamps
to its own (possibly tighter) limits first. The simulator uses the same table to decide when a
target "exceeds limit" (0x2A1 arm_status 4).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

# (min, max) in rad per joint J1..J6, exactly as the SDK writes them.
JOINT_LIMITS_RAD: tuple[tuple[float, float], ...] = (
    (-2.6179938, 2.6179938),  # J1 +-150 deg
    (0.0, 3.1415926),  # J2 0..180 deg
    (-2.9670597, 0.0),  # J3 -170..0 deg
    (-1.7453292, 1.7453292),  # J4 +-100 deg
    (-1.2217304, 1.2217304),  # J5 +-70 deg
    (-2.0943951, 2.0943951),  # J6 +-120 deg
)

GRIPPER_MIN_M = 0.0
GRIPPER_MAX_M = 0.07  # SDK soft range (70 mm gripper)
GRIPPER_EFFORT_MAX_NM = 5.0

MAX_JOINT_SPEED_RAD_S = 3.0  # firmware setting range 0..3 rad/s
MAX_JOINT_ACCEL_RAD_S2 = 5.0  # firmware setting range 0..5 rad/s^2


def validate_joint_limits(limits: Sequence[Sequence[float]]) -> tuple[tuple[float, float], ...]:
    """Return limits as a tuple of six (min, max) floats; ValueError naming the bad joint."""
    if len(limits) != 6:
        raise ValueError(f"joint_limits_rad: expected 6 (min, max) pairs, got {len(limits)}")
    out = []
    for i, pair in enumerate(limits):
        if len(pair) != 2:
            raise ValueError(f"joint_limits_rad[{i}] (joint {i + 1}): expected (min, max), got {pair!r}")
        lo, hi = float(pair[0]), float(pair[1])
        if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
            raise ValueError(f"joint_limits_rad[{i}] (joint {i + 1}) = ({lo}, {hi}): need finite min <= max")
        out.append((lo, hi))
    return tuple(out)


def limit_arrays(limits: Sequence[Sequence[float]] = JOINT_LIMITS_RAD) -> tuple[np.ndarray, np.ndarray]:
    arr = np.asarray(limits, dtype=np.float64)
    return arr[:, 0].copy(), arr[:, 1].copy()


def clamp_joints(joints_rad: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, int]:
    """Clamp to [lower, upper]; returns (clamped copy, bit mask of joints that were outside)."""
    clamped = np.clip(joints_rad, lower, upper)
    outside = clamped != joints_rad
    mask = int(np.dot(outside.astype(np.int64), 1 << np.arange(6)))
    return clamped, mask
