"""Leader -> follower joint mapping and the safety filter every command passes through.

The follower never jumps: a command is the mapped leader pose, clamped to the joint limits and
then rate limited against the previous command, so no tick moves a joint further than
``max_step_rad``. Engaging blends from the follower's measured pose to the mapped leader pose
with a smooth ramp, and the same rate limit still applies on top.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from app.config import GripperSettings, MappingSettings, SafetySettings


class JointMapping:
    """follower_i = sign_i * scale_i * leader_i + offset_i; gripper openness -> stroke (m)."""

    def __init__(self, mapping: MappingSettings, gripper: GripperSettings):
        self.gain = np.asarray(mapping.gain, dtype=np.float64)
        self.offset = np.asarray(mapping.offset_rad, dtype=np.float64)
        self.stroke_min = gripper.stroke_min_m
        self.stroke_max = gripper.stroke_max_m

    def follower_joints(self, leader_joints: np.ndarray) -> np.ndarray:
        return self.gain * np.asarray(leader_joints, dtype=np.float64) + self.offset

    def leader_joints(self, follower_joints: np.ndarray) -> np.ndarray:
        """Inverse map: the leader pose that commands ``follower_joints`` (used by the simulator)."""
        return (np.asarray(follower_joints, dtype=np.float64) - self.offset) / self.gain

    def follower_gripper(self, openness: float) -> float:
        openness = min(max(float(openness), 0.0), 1.0)
        return self.stroke_min + openness * (self.stroke_max - self.stroke_min)

    def leader_gripper(self, stroke_m: float) -> float:
        return min(max((stroke_m - self.stroke_min) / (self.stroke_max - self.stroke_min), 0.0), 1.0)


@dataclass
class LimitReport:
    clamped_joints: int = 0  # joints clamped to a position limit this tick
    rate_limited_joints: int = 0  # joints whose step was cut this tick


class SafetyFilter:
    """Clamp to limits, then limit the per-tick step against the previous command."""

    def __init__(self, safety: SafetySettings, gripper: GripperSettings):
        self.lo = np.asarray(safety.joint_min_rad, dtype=np.float64)
        self.hi = np.asarray(safety.joint_max_rad, dtype=np.float64)
        self.max_step = np.asarray(safety.max_step_rad, dtype=np.float64)
        self.gripper_lo = gripper.stroke_min_m
        self.gripper_hi = gripper.stroke_max_m
        self.gripper_max_step = safety.gripper_max_step_m

    def apply(self, target: np.ndarray, target_gripper: float, previous: np.ndarray,
              previous_gripper: float) -> tuple[np.ndarray, float, LimitReport]:
        target = np.asarray(target, dtype=np.float64)
        if not np.all(np.isfinite(target)) or not math.isfinite(target_gripper):
            # A non-finite target never reaches the arm: hold the previous command.
            return previous.copy(), previous_gripper, LimitReport(clamped_joints=6)
        clamped = np.clip(target, self.lo, self.hi)
        step = np.clip(clamped - previous, -self.max_step, self.max_step)
        command = previous + step
        # The previous command is within limits, so previous + step stays within them too,
        # except when the limits themselves are tighter than where we started (clip again).
        command = np.clip(command, self.lo, self.hi)
        report = LimitReport(
            clamped_joints=int(np.count_nonzero(clamped != target)),
            rate_limited_joints=int(np.count_nonzero(np.abs(clamped - previous) > self.max_step)),
        )
        g = min(max(target_gripper, self.gripper_lo), self.gripper_hi)
        g = previous_gripper + min(max(g - previous_gripper, -self.gripper_max_step), self.gripper_max_step)
        return command, g, report


class EngageRamp:
    """Blends from the follower's pose at engage time to the live mapped leader pose.

    ``alpha`` follows a smoothstep from 0 to 1 over ``duration_s``, so the commanded velocity
    starts and ends at zero; the leader may keep moving during the ramp and is tracked.
    """

    def __init__(self, start_joints: np.ndarray, start_gripper: float, duration_s: float, t0: float):
        self.start = np.asarray(start_joints, dtype=np.float64).copy()
        self.start_gripper = float(start_gripper)
        self.duration = float(duration_s)
        self.t0 = float(t0)

    def alpha(self, now: float) -> float:
        x = min(max((now - self.t0) / self.duration, 0.0), 1.0)
        return x * x * (3.0 - 2.0 * x)

    def target(self, mapped: np.ndarray, mapped_gripper: float, now: float) -> tuple[np.ndarray, float]:
        a = self.alpha(now)
        return (self.start + a * (np.asarray(mapped) - self.start),
                self.start_gripper + a * (mapped_gripper - self.start_gripper))

    def finished(self, now: float) -> bool:
        return now - self.t0 >= self.duration
