"""The one definition of what ISR reads from an episode and how it is configured.

Every place that resamples an episode or shows what ISR did — the on-line copy, offline resample,
the report, the TUI's preview — takes its times, its gripper signal and its parameters from here,
so they cannot disagree.
"""

from __future__ import annotations

import numpy as np

from app.datasets.features import CAPTURE_TIME_KEY, TICK_TIME_COLUMN

# The Piper's full gripper stroke: the recorder's gripper opening divided by it is 0..1.
DEFAULT_GRIPPER_MAX_M = 0.07
FRAME_TIMES = "frame_index/fps"


def episode_times(columns: dict, length: int, fps: float, *, use_capture_times: bool = True) -> tuple[np.ndarray, str]:
    """Seconds from an episode's first frame, and where they came from.

    The recorder's tick times (``capture_time_ns[:, 0]``) when present and strictly increasing:
    a jittery or overrunning control loop makes ``frame_index / fps`` wrong, and ISR's velocity and
    acceleration terms depend on the true dt. Otherwise (a dataset from another tool, a wall-clock
    step) ``frame_index / fps``. Times are relative to the first tick, so float64 keeps
    sub-microsecond resolution. A one-column ``capture_time_ns`` (other tools) is its tick column.
    """
    if use_capture_times and CAPTURE_TIME_KEY in columns:
        ticks = np.asarray(columns[CAPTURE_TIME_KEY]).reshape(length, -1)[:, TICK_TIME_COLUMN].astype(np.int64)
        if ticks.size < 2 or np.all(np.diff(ticks) > 0):
            return (ticks - ticks[0]).astype(np.float64) / 1e9, f"{CAPTURE_TIME_KEY}[:, {TICK_TIME_COLUMN}]"
        return np.arange(length, dtype=np.float64) / fps, f"{FRAME_TIMES} (capture times not increasing)"
    return np.arange(length, dtype=np.float64) / fps, FRAME_TIMES


def gripper_openness(columns: dict, key: str, column: int, length: int, full_open: float) -> np.ndarray:
    """The gripper signal ISR's gripper rule reads: ``columns[key][:, column] / full_open`` in 0..1
    (so its 0.05 change threshold means 5 % of the full stroke)."""
    if not full_open > 0:
        raise ValueError(f"the gripper's fully-open value must be > 0, got {full_open}")
    values = np.asarray(columns[key], dtype=np.float64).reshape(length, -1)[:, column]
    return np.clip(values / full_open, 0.0, 1.0)


def isr_params(settings, **overrides):
    """``isr.ISRParams`` from the config's ISR settings (:class:`app.config.ISRSettings`), with
    overrides (``d_target``, ``lambda_vel``, ``lambda_acc``, ``gripper_threshold``; None keeps)."""
    import isr

    values = {"d_target": settings.d_target, "lambda_vel": settings.lambda_vel, "lambda_acc": settings.lambda_acc,
              "gripper_threshold": settings.gripper_threshold}
    values.update({k: v for k, v in overrides.items() if v is not None})
    return isr.ISRParams(gripper_merge_gap=settings.gripper_merge_gap, **values)


def keyframes_mode(name: str | None) -> str | None:
    """The config's keyframes name as ``isr.resample`` takes it ("none" -> None)."""
    return None if name in (None, "none") else name
