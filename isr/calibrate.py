"""Dataset-level choice of d_target: keep a target share of all frames.

The paper tunes λ per task by hand. With the λ weights fixed, the kept count falls (stepwise, and not
strictly monotonically) as d_target grows, so a bisection on log d_target finds a value that keeps
`target_ratio` of all frames of a set of episodes, counted over the whole set (long episodes weigh more).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from isr.params import ISRParams, KeyframeMode
from isr.resample import DEFAULT_PARAMS, prepare, solve


@dataclass(frozen=True)
class CalibrationResult:
    params: ISRParams  # the input params with the chosen d_target
    target_ratio: float
    achieved_ratio: float  # kept frames / total frames over all episodes
    episode_ratios: tuple[float, ...]
    iterations: int
    converged: bool  # |achieved − target| <= tolerance

    @property
    def d_target(self) -> float:
        return self.params.d_target

    def as_dict(self) -> dict:
        out = asdict(self)
        out["params"] = self.params.as_dict()
        out["episode_ratios"] = list(self.episode_ratios)
        return out


def calibrate(
    trajectories: Sequence,
    target_ratio: float,
    *,
    timestamps: Sequence | None = None,
    grippers: Sequence | None = None,
    orientations: Sequence | None = None,
    params: ISRParams | None = None,
    keyframes: KeyframeMode = None,
    tolerance: float = 0.005,
    max_iterations: int = 50,
    d_bounds: tuple[float, float] = (1e-5, 10.0),
) -> CalibrationResult:
    """Pick d_target so the episodes keep `target_ratio` of their frames overall.

    trajectories: a sequence of (T_e, D) position arrays; timestamps / grippers / orientations: matching
    sequences (or None). Only d_target changes; the λ weights and options of `params` are kept.
    `keyframes` defaults to None because forced gripper frames do not depend on d_target; pass the mode
    you will resample with to calibrate the final kept share including them.
    """
    params = DEFAULT_PARAMS if params is None else params
    if not (0.0 < target_ratio <= 1.0):
        raise ValueError(f"target_ratio must be in (0, 1], got {target_ratio!r}")
    if tolerance < 0:
        raise ValueError(f"tolerance must be >= 0, got {tolerance!r}")
    lo, hi = d_bounds
    if not (0 < lo < hi and math.isfinite(hi)):
        raise ValueError(f"d_bounds must satisfy 0 < low < high < inf, got {d_bounds!r}")
    episodes = list(trajectories)
    if not episodes:
        raise ValueError("calibrate needs at least one trajectory")
    for name, seq in (("timestamps", timestamps), ("grippers", grippers), ("orientations", orientations)):
        if seq is not None and len(seq) != len(episodes):
            raise ValueError(f"{name} has {len(seq)} entries but trajectories has {len(episodes)}")
    prepared = [
        prepare(
            episodes[e],
            None if timestamps is None else timestamps[e],
            params=params,
            gripper=None if grippers is None else grippers[e],
            orientations=None if orientations is None else orientations[e],
        )
        for e in range(len(episodes))
    ]
    total_frames = sum(p.n_frames for p in prepared)
    if total_frames == 0:
        raise ValueError("calibrate needs at least one frame")

    def evaluate(d_target: float) -> tuple[float, tuple[float, ...]]:
        trial = params.replace(d_target=d_target)
        kept = [solve(p, trial, keyframes)[0].n_kept for p in prepared]
        ratios = tuple(k / p.n_frames if p.n_frames else 0.0 for k, p in zip(kept, prepared))
        return sum(kept) / total_frames, ratios

    best: tuple[float, float, tuple[float, ...]] | None = None  # (|error|, d, ratios)
    iterations = 0
    log_lo, log_hi = math.log(lo), math.log(hi)
    achieved_by_d: dict[float, float] = {}
    while iterations < max_iterations:
        d_mid = math.exp(0.5 * (log_lo + log_hi))
        achieved, ratios = evaluate(d_mid)
        achieved_by_d[d_mid] = achieved
        iterations += 1
        error = abs(achieved - target_ratio)
        if best is None or error < best[0]:
            best = (error, d_mid, ratios)
        if error <= tolerance:
            break
        # A larger d_target keeps fewer frames.
        if achieved > target_ratio:
            log_lo = math.log(d_mid)
        else:
            log_hi = math.log(d_mid)
    assert best is not None
    error, d_best, ratios = best
    return CalibrationResult(
        params=params.replace(d_target=d_best),
        target_ratio=float(target_ratio),
        achieved_ratio=achieved_by_d[d_best],
        episode_ratios=ratios,
        iterations=iterations,
        converged=error <= tolerance,
    )


def kept_ratio_curve(trajectories: Sequence, d_targets: Sequence[float], **kwargs) -> np.ndarray:
    """Overall kept ratio for each d_target (for plots and for choosing a target by eye)."""
    params = kwargs.pop("params", None) or DEFAULT_PARAMS
    timestamps = kwargs.pop("timestamps", None)
    if kwargs:
        raise TypeError(f"unexpected arguments: {sorted(kwargs)}")
    prepared = [prepare(traj, None if timestamps is None else timestamps[e], params=params)
                for e, traj in enumerate(trajectories)]
    total = sum(p.n_frames for p in prepared)
    out = []
    for d in d_targets:
        trial = params.replace(d_target=float(d))
        out.append(sum(solve(p, trial, None)[0].n_kept for p in prepared) / total)
    return np.array(out)
