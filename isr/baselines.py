"""Resamplers to compare ISR with; each returns an `ISRResult` (method names the baseline).

`cost` is the ISR objective of the baseline's kept frames under `params` (default `ISRParams()`), so a
baseline and `resample` can be compared on the same objective.
"""

from __future__ import annotations

import numpy as np

from isr.params import ISRParams, ISRResult
from isr.resample import DEFAULT_PARAMS, as_positions, kept_cost, prepare


def _result(method: str, positions: np.ndarray, indices: np.ndarray, timestamps, params: ISRParams | None,
            orientations=None) -> ISRResult:
    params = DEFAULT_PARAMS if params is None else params
    prepared = prepare(positions, timestamps, params=params, orientations=orientations)
    n = prepared.n_frames
    cost = kept_cost(prepared, params, indices)
    return ISRResult(indices=indices, cost=cost, kept_ratio=(indices.size / n) if n else 0.0, n_total=n,
                     params=params, keyframes=None, dp_indices=indices, kept_cost=cost, method=method)


def _with_last(indices: np.ndarray, n: int) -> np.ndarray:
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    return np.union1d(indices, [n - 1]).astype(np.int64)


def uniform(positions, step: int = 3, timestamps=None, *, params: ISRParams | None = None,
            include_last: bool = True) -> ISRResult:
    """Every `step`-th frame (the paper's baseline is step = 3), plus the last frame by default."""
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 1:
        raise ValueError(f"step must be an integer >= 1, got {step!r}")
    p = as_positions(positions)
    n = p.shape[0]
    indices = np.arange(0, n, step, dtype=np.int64)
    if include_last:
        indices = _with_last(indices, n)
    return _result(f"uniform_{step}x", p, indices, timestamps, params)


def equal_chord(positions, delta_m: float = 0.005, timestamps=None, *,
                params: ISRParams | None = None) -> ISRResult:
    """Frame-subset arc-length warping: keep the next frame at chord distance ≥ delta_m from the last kept.

    One forward pass; pauses collapse to a single frame. The last frame is always kept.
    """
    if not (delta_m > 0 and np.isfinite(delta_m)):
        raise ValueError(f"delta_m must be > 0, got {delta_m!r}")
    p = as_positions(positions)
    n = p.shape[0]
    kept = [0] if n else []
    last = 0
    threshold = delta_m * delta_m
    for i in range(1, n):
        diff = p[i] - p[last]
        if diff @ diff >= threshold:
            kept.append(i)
            last = i
    indices = _with_last(np.array(kept, dtype=np.int64), n)
    return _result("equal_chord", p, indices, timestamps, params)


def _segment_distances(p: np.ndarray, a: int, b: int) -> np.ndarray:
    """Distance of frames a+1 … b−1 to the segment p[a] → p[b]."""
    inner = p[a + 1:b]
    axis = p[b] - p[a]
    length2 = float(axis @ axis)
    rel = inner - p[a]
    if length2 == 0.0:
        return np.linalg.norm(rel, axis=1)
    s = np.clip(rel @ axis / length2, 0.0, 1.0)
    return np.linalg.norm(rel - s[:, None] * axis, axis=1)


def douglas_peucker(positions, epsilon_m: float = 0.005, timestamps=None, *,
                    params: ISRParams | None = None) -> ISRResult:
    """AWE-style waypoints: keep frames until every recorded point lies within epsilon_m of the polyline.

    Douglas–Peucker on recorded frames (recursive splitting at the farthest point, done with a stack).
    """
    if not (epsilon_m >= 0 and np.isfinite(epsilon_m)):
        raise ValueError(f"epsilon_m must be >= 0, got {epsilon_m!r}")
    p = as_positions(positions)
    n = p.shape[0]
    if n <= 2:
        return _result("douglas_peucker", p, np.arange(n, dtype=np.int64), timestamps, params)
    keep = np.zeros(n, dtype=bool)
    keep[0] = keep[n - 1] = True
    stack = [(0, n - 1)]
    while stack:
        a, b = stack.pop()
        if b - a < 2:
            continue
        dist = _segment_distances(p, a, b)
        far = int(np.argmax(dist))
        if dist[far] > epsilon_m:
            mid = a + 1 + far
            keep[mid] = True
            stack.append((a, mid))
            stack.append((mid, b))
    return _result("douglas_peucker", p, np.flatnonzero(keep).astype(np.int64), timestamps, params)


__all__ = ["uniform", "equal_chord", "douglas_peucker"]
