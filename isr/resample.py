"""`resample`: choose the recorded frames whose consecutive gaps carry equal "information".

Method (isr_algorithm.md): with dt_j = max(t_{j+1} − t_j, 1e-9) (dt = 1 without timestamps), forward
velocities v_i, accelerations a_i = (v_i − v_{i−1}) / ((dt_{i−1} + dt_i)/2) padded a_0 = a_1,
a_{T−1} = a_{T−2} (all zero for T ≤ 2), and the prefix sum S[j+1] = S[j] + |a_j| (np.cumsum: a
sequential float64 accumulation, identical to a Python loop), the DP minimises

    Σ_segments (λ_vel·‖p_i − p_k‖ + λ_acc·(S[i] − S[k]) − d_target)²

over subsets of frames that contain 0 and T−1. The chord is sqrt of the sum of squared coordinate
differences in coordinate order, the square is r·r, and ties go to the smallest k. See isr/_kernel.py
for the exact kernel and its pruning proof.

Bit-identity is with these operations, which the test oracle mirrors step by step. A port that
computes the chord through a BLAS dot product (np.linalg.norm of one vector) or squares with libm
pow (Python's `x ** 2`) can differ in the last bit of a cost, which changes an index only when two
candidates tie to within one ulp.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from isr import _kernel
from isr.keyframes import constrained_forced_frames, reference_forced_frames
from isr.params import KEYFRAME_MODES, ISRParams, ISRResult, KeyframeMode

MIN_DT_S = 1e-9
DEFAULT_PARAMS = ISRParams()


# ---------------------------------------------------------------------------- input checking
def _first_bad_frame(array: np.ndarray) -> int | None:
    if array.shape[0] == 0:
        return None
    finite = np.isfinite(array).reshape(array.shape[0], -1).all(axis=1)
    bad = np.flatnonzero(~finite)
    return int(bad[0]) if bad.size else None


def _check_finite(name: str, array: np.ndarray) -> None:
    bad = _first_bad_frame(array)
    if bad is not None:
        raise ValueError(f"{name} contains NaN or inf at frame {bad}")


def as_positions(positions) -> np.ndarray:
    p = np.ascontiguousarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] < 1:
        raise ValueError(f"positions must have shape (T, D) with D >= 1, got shape {np.shape(positions)}")
    _check_finite("positions", p)
    return p


def as_per_frame(name: str, values, positions: np.ndarray) -> np.ndarray:
    v = np.ascontiguousarray(values, dtype=np.float64)
    n = positions.shape[0]
    if v.shape != (n,):
        raise ValueError(
            f"{name} has shape {v.shape} but positions has shape {positions.shape}; expected ({n},)"
        )
    _check_finite(name, v)
    return v


def as_timestamps(timestamps, positions: np.ndarray) -> np.ndarray | None:
    if timestamps is None:
        return None
    t = as_per_frame("timestamps", timestamps, positions)
    not_after = np.flatnonzero(np.diff(t) <= 0)
    if not_after.size:
        j = int(not_after[0])
        raise ValueError(
            f"timestamps must increase: frame {j + 1} (t={t[j + 1]!r}) is not after frame {j} (t={t[j]!r})"
        )
    return t


def quaternions_from_matrices(rotations: np.ndarray) -> np.ndarray:
    """(T, 3, 3) rotation matrices → (T, 4) unit quaternions (w, x, y, z), Shepperd's stable branch choice."""
    r = rotations
    n = r.shape[0]
    trace = r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2]
    # Pick, per frame, the largest of 4w², 4x², 4y², 4z² so the square root is well conditioned.
    candidates = np.stack([trace, r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]], axis=1)
    branch = np.argmax(candidates, axis=1)
    q = np.empty((n, 4))
    for b in range(4):
        m = branch == b
        if not np.any(m):
            continue
        rm = r[m]
        if b == 0:
            s = np.sqrt(np.maximum(1.0 + trace[m], 0.0)) * 2.0
            q[m] = np.stack([0.25 * s, (rm[:, 2, 1] - rm[:, 1, 2]) / s,
                             (rm[:, 0, 2] - rm[:, 2, 0]) / s, (rm[:, 1, 0] - rm[:, 0, 1]) / s], axis=1)
        elif b == 1:
            s = np.sqrt(np.maximum(1.0 + rm[:, 0, 0] - rm[:, 1, 1] - rm[:, 2, 2], 0.0)) * 2.0
            q[m] = np.stack([(rm[:, 2, 1] - rm[:, 1, 2]) / s, 0.25 * s,
                             (rm[:, 0, 1] + rm[:, 1, 0]) / s, (rm[:, 0, 2] + rm[:, 2, 0]) / s], axis=1)
        elif b == 2:
            s = np.sqrt(np.maximum(1.0 + rm[:, 1, 1] - rm[:, 0, 0] - rm[:, 2, 2], 0.0)) * 2.0
            q[m] = np.stack([(rm[:, 0, 2] - rm[:, 2, 0]) / s, (rm[:, 0, 1] + rm[:, 1, 0]) / s,
                             0.25 * s, (rm[:, 1, 2] + rm[:, 2, 1]) / s], axis=1)
        else:
            s = np.sqrt(np.maximum(1.0 + rm[:, 2, 2] - rm[:, 0, 0] - rm[:, 1, 1], 0.0)) * 2.0
            q[m] = np.stack([(rm[:, 1, 0] - rm[:, 0, 1]) / s, (rm[:, 0, 2] + rm[:, 2, 0]) / s,
                             (rm[:, 1, 2] + rm[:, 2, 1]) / s, 0.25 * s], axis=1)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def as_quaternions(orientations, positions: np.ndarray) -> np.ndarray:
    """Orientations as (T, 3, 3) rotation matrices or (T, 4) quaternions (x, y, z, w) → unit quaternions.

    Only angles between quaternions are used, so the component order inside the result does not matter.
    """
    o = np.ascontiguousarray(orientations, dtype=np.float64)
    n = positions.shape[0]
    if o.shape == (n, 3, 3):
        _check_finite("orientations", o)
        gram = np.einsum("tji,tjk->tik", o, o)
        off = np.abs(gram - np.eye(3)).reshape(n, -1).max(axis=1) if n else np.zeros(0)
        bad = np.flatnonzero((off > 1e-6) | (np.linalg.det(o) <= 0)) if n else np.zeros(0, int)
        if bad.size:
            raise ValueError(f"orientations: frame {int(bad[0])} is not a rotation matrix")
        return np.ascontiguousarray(quaternions_from_matrices(o)) if n else np.zeros((0, 4))
    if o.shape == (n, 4):
        _check_finite("orientations", o)
        norms = np.linalg.norm(o, axis=1)
        bad = np.flatnonzero(norms < 1e-12)
        if bad.size:
            raise ValueError(f"orientations: quaternion at frame {int(bad[0])} has zero norm")
        return np.ascontiguousarray(o / norms[:, None])
    raise ValueError(
        f"orientations has shape {o.shape} but positions has shape {positions.shape}; "
        f"expected ({n}, 3, 3) rotation matrices or ({n}, 4) quaternions"
    )


# ---------------------------------------------------------------------------- features
def acceleration_norms(positions: np.ndarray, timestamps: np.ndarray | None = None) -> np.ndarray:
    """|a_i| for every frame, exactly as the method notes compute it (no smoothing)."""
    n = positions.shape[0]
    if n <= 2:
        return np.zeros(n)
    dt = np.ones(n - 1) if timestamps is None else np.maximum(np.diff(timestamps), MIN_DT_S)
    velocity = np.diff(positions, axis=0) / dt[:, None]
    local_mean_dt = (dt[:-1] + dt[1:]) / 2
    inner = (velocity[1:] - velocity[:-1]) / local_mean_dt[:, None]
    accel = np.concatenate([inner[:1], inner, inner[-1:]], axis=0)
    return np.linalg.norm(accel, axis=1)


def information_prefix(
    positions: np.ndarray, timestamps: np.ndarray | None = None, rate_invariant: bool = False
) -> np.ndarray:
    """S (length T+1): S[0] = 0, S[j+1] = S[j] + |a_j| (· dt_j when `rate_invariant`)."""
    n = positions.shape[0]
    terms = acceleration_norms(positions, timestamps)
    if rate_invariant:
        if timestamps is None:
            raise ValueError("rate_invariant=True needs timestamps (e.g. np.arange(T) / fps)")
        if n >= 2:
            dt = np.maximum(np.diff(timestamps), MIN_DT_S)
            # Frame j's acceleration stands for the interval j → j+1, so a segment k → i integrates
            # over exactly t_k … t_i. The last term never enters a segment; it reuses the last dt.
            terms = terms * np.concatenate([dt, dt[-1:]])
    prefix = np.zeros(n + 1)
    np.cumsum(terms, out=prefix[1:])
    return prefix


@dataclass(frozen=True)
class PreparedTrajectory:
    """Validated float64 arrays the kernel works on; independent of d_target and the λ weights."""

    positions: np.ndarray
    timestamps: np.ndarray | None
    prefix: np.ndarray
    quats: np.ndarray
    gripper: np.ndarray | None

    @property
    def n_frames(self) -> int:
        return int(self.positions.shape[0])


def prepare(
    positions,
    timestamps=None,
    *,
    params: ISRParams = DEFAULT_PARAMS,
    gripper=None,
    orientations=None,
) -> PreparedTrajectory:
    """Validate the inputs and precompute the prefix sums (shared by resample, calibrate, metrics)."""
    if not isinstance(params, ISRParams):
        raise ValueError(f"params must be an ISRParams, got {type(params).__name__}")
    p = as_positions(positions)
    t = as_timestamps(timestamps, p)
    g = None if gripper is None else as_per_frame("gripper", gripper, p)
    if orientations is not None:
        quats = as_quaternions(orientations, p)
    elif params.lambda_rot > 0:
        raise ValueError("ISRParams.lambda_rot > 0 needs orientations=(T, 3, 3) or (T, 4)")
    else:
        quats = np.zeros((p.shape[0], 4))
    prefix = information_prefix(p, t, params.rate_invariant)
    return PreparedTrajectory(p, t, prefix, quats, g)


# ---------------------------------------------------------------------------- solving
def _forced_frames(prepared: PreparedTrajectory, params: ISRParams, keyframes: KeyframeMode) -> np.ndarray:
    if prepared.gripper is None or keyframes is None:
        return np.zeros(0, dtype=np.int64)
    if keyframes == "reference":
        return reference_forced_frames(prepared.gripper, params.gripper_threshold, params.gripper_merge_gap)
    return constrained_forced_frames(
        prepared.gripper, params.gripper_threshold, params.gripper_merge_gap, params.constrained_forced
    )


def lowest_predecessors(n: int, forced: np.ndarray) -> np.ndarray:
    """For each i, the last forced frame before i (0 if none): the DP may not jump over a forced frame."""
    anchors = np.unique(np.concatenate([[0], forced, [n - 1]])).astype(np.int64)
    slot = np.searchsorted(anchors, np.arange(n), side="left") - 1
    return anchors[np.maximum(slot, 0)]


def kept_cost(prepared: PreparedTrajectory, params: ISRParams, indices: np.ndarray) -> float:
    """The ISR objective of an arbitrary kept set (same float operations as the DP)."""
    idx = np.ascontiguousarray(indices, dtype=np.int64)
    if idx.size < 2:
        return 0.0
    return float(_kernel.path_cost(prepared.positions, prepared.prefix, params.lambda_vel, params.lambda_acc,
                                   params.d_target, prepared.quats, params.lambda_rot, idx))


def solve(
    prepared: PreparedTrajectory,
    params: ISRParams = DEFAULT_PARAMS,
    keyframes: KeyframeMode = "reference",
    max_span: int | None = None,
) -> tuple[ISRResult, int]:
    """Run the DP on prepared arrays; returns the result and the number of (k, i) pairs evaluated."""
    if keyframes not in KEYFRAME_MODES:
        raise ValueError(f"keyframes must be 'reference', 'constrained' or None, got {keyframes!r}")
    if max_span is not None and (isinstance(max_span, bool) or not isinstance(max_span, (int, np.integer))
                                 or max_span < 1):
        raise ValueError(f"max_span must be None or an integer >= 1, got {max_span!r}")
    n = prepared.n_frames
    forced = _forced_frames(prepared, params, keyframes)
    if n <= 1:
        indices = np.arange(n, dtype=np.int64)
        result = ISRResult(indices, 0.0, float(n), n, params, keyframes, forced, indices, 0.0, "isr", max_span)
        return result, 0
    constrained = keyframes == "constrained" and forced.size > 0
    lowest = lowest_predecessors(n, forced) if constrained else np.zeros(n, dtype=np.int64)
    cost, prev, evaluated = _kernel.isr_dp(
        prepared.positions, prepared.prefix, params.lambda_vel, params.lambda_acc, params.d_target,
        prepared.quats, params.lambda_rot, lowest, 0 if max_span is None else int(max_span),
    )
    dp_path = _kernel.backtrack(prev)
    indices = np.union1d(dp_path, forced) if keyframes == "reference" else dp_path
    total = float(cost[n - 1])
    final_cost = total if indices.size == dp_path.size else kept_cost(prepared, params, indices)
    result = ISRResult(
        indices=indices, cost=total, kept_ratio=indices.size / n, n_total=n, params=params,
        keyframes=keyframes, forced_indices=forced, dp_indices=dp_path, kept_cost=final_cost,
        method="isr", max_span=max_span,
    )
    return result, int(evaluated)


def resample(
    positions,
    timestamps=None,
    *,
    params: ISRParams | None = None,
    gripper=None,
    keyframes: KeyframeMode = "reference",
    orientations=None,
    max_span: int | None = None,
) -> ISRResult:
    """Information-standardized resampling of one trajectory.

    positions: (T, D) end-effector positions in metres. timestamps: (T,) seconds, strictly increasing
    (None: dt = 1 per frame, as the reference). gripper: (T,) signal for the gripper keyframes.
    keyframes: "reference" (the published rule, forced frames unioned after the DP; bit-identical to
    the method), "constrained" (gripper frames are constraints; the DP is solved exactly between them)
    or None (pure DP). orientations: (T, 3, 3) or (T, 4) (x, y, z, w), used when params.lambda_rot > 0.
    max_span: limit each segment to at most this many frames (banded DP, approximate; meant for
    lambda_acc = 0, where the exact DP has no pruning bound and costs O(T²)).
    """
    params = DEFAULT_PARAMS if params is None else params
    prepared = prepare(positions, timestamps, params=params, gripper=gripper, orientations=orientations)
    return solve(prepared, params, keyframes, max_span)[0]
