"""How a kept subset looks: spacing, pauses, gripper events, geometric fidelity, information per segment."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from isr.keyframes import gripper_event_frames
from isr.params import ISRParams
from isr.resample import DEFAULT_PARAMS, prepare

PAUSE_STEP_M = 0.002


@dataclass(frozen=True)
class ResampleSummary:
    n_total: int
    n_kept: int
    kept_ratio: float
    mean_step_m: float  # mean chord between consecutive kept frames
    spacing_cv: float  # std / mean of those chords (0 = perfectly even spacing)
    pause_fraction: float  # share of kept steps shorter than pause_step_m
    max_deviation_m: float  # farthest raw frame from the polyline through the kept frames
    n_gripper_events: int
    gripper_event_retention: float | None  # share of gripper changes with a kept frame within one frame
    segment_info_mean: float  # λ_vel·chord + λ_acc·Σ|a| (+ λ_rot·angle) per kept segment
    segment_info_std: float
    d_target: float
    segment_info_over_target: float  # segment_info_mean / d_target (1.0 = on target)

    def as_dict(self) -> dict:
        return asdict(self)


def _check_indices(indices, n: int) -> np.ndarray:
    idx = np.asarray(indices)
    if idx.ndim != 1 or (idx.size and not np.issubdtype(idx.dtype, np.integer)):
        raise ValueError(f"indices must be a 1-D integer array, got shape {idx.shape} dtype {idx.dtype}")
    idx = idx.astype(np.int64)
    if idx.size and (idx[0] < 0 or idx[-1] >= n):
        raise ValueError(f"indices must lie in [0, {n - 1}], got {idx[0]} … {idx[-1]}")
    if idx.size > 1 and np.any(np.diff(idx) <= 0):
        raise ValueError("indices must be strictly increasing")
    return idx


def max_deviation(positions: np.ndarray, indices: np.ndarray) -> float:
    """Largest distance of a raw frame between two kept frames to the segment joining them."""
    p = positions
    if indices.size < 2:
        return 0.0
    frames = np.arange(indices[0], indices[-1] + 1)
    seg = np.clip(np.searchsorted(indices, frames, side="right") - 1, 0, indices.size - 2)
    start, end = p[indices[seg]], p[indices[seg + 1]]
    axis = end - start
    length2 = np.einsum("ij,ij->i", axis, axis)
    rel = p[frames] - start
    s = np.where(length2 > 0, np.einsum("ij,ij->i", rel, axis) / np.where(length2 > 0, length2, 1.0), 0.0)
    s = np.clip(s, 0.0, 1.0)
    return float(np.max(np.linalg.norm(rel - s[:, None] * axis, axis=1)))


def gripper_retention(gripper: np.ndarray, indices: np.ndarray, threshold: float) -> tuple[int, float | None]:
    """Events are changes between i and i+1; kept within one frame means a kept k in [i−1, i+2]."""
    events = gripper_event_frames(gripper, threshold)
    if events.size == 0:
        return 0, None
    if indices.size == 0:
        return int(events.size), 0.0
    # Nearest kept frame at or after i−1; retained when it is no later than i+2.
    pos = np.searchsorted(indices, events - 1, side="left")
    ok = pos < indices.size
    retained = np.zeros(events.size, dtype=bool)
    retained[ok] = indices[pos[ok]] <= events[ok] + 2
    return int(events.size), float(retained.mean())


def summarize(
    positions,
    timestamps,
    indices,
    gripper=None,
    *,
    params: ISRParams | None = None,
    orientations=None,
    pause_step_m: float = PAUSE_STEP_M,
) -> ResampleSummary:
    """Metrics of a kept subset `indices` of the trajectory (positions in metres, timestamps in s or None).

    `params` gives the information measure and d_target for the segment-information figures and the
    gripper threshold (default `ISRParams()`).
    """
    params = DEFAULT_PARAMS if params is None else params
    if params.lambda_rot > 0 and orientations is None:
        params = params.replace(lambda_rot=0.0)
    prepared = prepare(positions, timestamps, params=params, gripper=gripper, orientations=orientations)
    p = prepared.positions
    n = prepared.n_frames
    idx = _check_indices(indices, n)
    steps = np.linalg.norm(np.diff(p[idx], axis=0), axis=1) if idx.size > 1 else np.zeros(0)
    mean_step = float(steps.mean()) if steps.size else math.nan
    spacing_cv = float(steps.std() / mean_step) if steps.size and mean_step > 0 else math.nan
    pause_fraction = float(np.mean(steps < pause_step_m)) if steps.size else math.nan

    if steps.size:
        info = params.lambda_vel * steps + params.lambda_acc * (prepared.prefix[idx[1:]] - prepared.prefix[idx[:-1]])
        if params.lambda_rot > 0:
            qa, qb = prepared.quats[idx[:-1]], prepared.quats[idx[1:]]
            sign = np.where(np.einsum("ij,ij->i", qa, qb) >= 0, 1.0, -1.0)[:, None]
            angle = 4.0 * np.arctan2(np.linalg.norm(qa - sign * qb, axis=1), np.linalg.norm(qa + sign * qb, axis=1))
            info = info + params.lambda_rot * angle
        info_mean, info_std = float(info.mean()), float(info.std())
    else:
        info_mean = info_std = math.nan

    if prepared.gripper is not None:
        n_events, retention = gripper_retention(prepared.gripper, idx, params.gripper_threshold)
    else:
        n_events, retention = 0, None

    return ResampleSummary(
        n_total=n,
        n_kept=int(idx.size),
        kept_ratio=idx.size / n if n else 0.0,
        mean_step_m=mean_step,
        spacing_cv=spacing_cv,
        pause_fraction=pause_fraction,
        max_deviation_m=max_deviation(p, idx),
        n_gripper_events=n_events,
        gripper_event_retention=retention,
        segment_info_mean=info_mean,
        segment_info_std=info_std,
        d_target=params.d_target,
        segment_info_over_target=info_mean / params.d_target if steps.size else math.nan,
    )
