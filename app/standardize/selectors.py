"""Which frames of an episode a standardized copy keeps: selectors (episode -> kept indices + figures)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path

import numpy as np

from app.datasets.features import EE_POS_KEY, GRIPPER_STATE_COLUMN, STATE_KEY
from app.datasets.reader import EpisodeData
from app.standardize.signals import DEFAULT_GRIPPER_MAX_M, episode_times, gripper_openness

# ── selection ───────────────────────────────────────────────────────────────────────────


@dataclass(frozen=True)
class Selection:
    """Frames to keep (sorted unique int64 indices into the episode) and JSON-able figures."""

    indices: np.ndarray
    info: dict = field(default_factory=dict)


Selector = Callable[[EpisodeData], Selection]


def validated_indices(indices, length: int) -> np.ndarray:
    array = np.asarray(indices)
    if array.ndim != 1 or array.size == 0:
        raise ValueError(f"selection must be a non-empty 1-D array of frame indices, got shape {array.shape}")
    if not np.issubdtype(array.dtype, np.integer):
        raise ValueError(f"selection indices must be integers, got dtype {array.dtype}")
    array = array.astype(np.int64)
    if np.any(np.diff(array) <= 0):
        raise ValueError("selection indices must be sorted and unique")
    if array[0] < 0 or array[-1] >= length:
        raise ValueError(f"selection indices must lie in [0, {length}), got {array[0]}..{array[-1]}")
    return array


def _jsonable(value):
    if is_dataclass(value) and not isinstance(value, type):
        return _jsonable(asdict(value))
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    return value


def every_nth_selector(n: int) -> Selector:
    """Time-uniform downsampling (the usual 'keep every n-th frame'), last frame always kept."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")

    def select(episode: EpisodeData) -> Selection:
        indices = np.arange(0, episode.length, n, dtype=np.int64)
        if indices[-1] != episode.length - 1:
            indices = np.append(indices, episode.length - 1)
        return Selection(indices, {"selector": "every_nth", "n": n})

    return select


def default_isr_selector(
    params=None,
    *,
    keyframes: str | None = "constrained",
    position_key: str = EE_POS_KEY,
    gripper_key: str | None = STATE_KEY,
    gripper_column: int = GRIPPER_STATE_COLUMN,
    gripper_max_m: float = DEFAULT_GRIPPER_MAX_M,
    use_capture_times: bool = True,
) -> Selector:
    """ISR on the end-effector path (`position_key`, metres).

    The gripper signal is the opening in metres (`gripper_key[:, gripper_column]`) divided by
    `gripper_max_m`, so ISR's 0.05 change threshold means 5 % of the full stroke.

    Timestamps: :func:`app.standardize.signals.episode_times` (the recorder's tick times when
    `use_capture_times` and they are usable, else ``frame_index / fps``); the choice is recorded
    per episode.
    """
    import isr

    if params is None:
        params = isr.ISRParams()
    if gripper_max_m <= 0:
        raise ValueError(f"gripper_max_m must be > 0, got {gripper_max_m}")

    def select(episode: EpisodeData) -> Selection:
        positions = np.asarray(episode.columns[position_key], dtype=np.float64).reshape(episode.length, -1)
        gripper = None
        if gripper_key is not None:
            gripper = gripper_openness(episode.columns, gripper_key, gripper_column, episode.length, gripper_max_m)
        timestamps, time_source = episode_times(episode.columns, episode.length, episode.fps,
                                                use_capture_times=use_capture_times)
        result = isr.resample(positions, timestamps, params=params, gripper=gripper, keyframes=keyframes)
        info = {
            "selector": "isr",
            "params": _jsonable(params),
            "keyframes": keyframes,
            "position_key": position_key,
            "gripper": None if gripper_key is None else f"{gripper_key}[:, {gripper_column}] / {gripper_max_m}",
            "timestamps": time_source,
            "cost": float(result.cost),
            "kept_ratio": float(result.kept_ratio),
        }
        forced = getattr(result, "forced_indices", None)
        if forced is not None:
            info["forced_frames"] = int(len(forced))
        return Selection(np.asarray(result.indices, dtype=np.int64), info)

    return select


