"""The ISR dynamic programme, compiled with numba.

The float operations and their order are those of the plain double loop (tests/test_isr_kernel.py has
it as an oracle), so the kernel returns the same indices bit for bit:

    acc   = λ_acc · (S[i] − S[k])
    chord = sqrt(Σ_d (p[i,d] − p[k,d])²)            (coordinates summed in order, starting from 0.0)
    info  = λ_vel · chord + acc   [+ λ_rot · angle(k, i)]
    r     = info − d_target
    value = C[k] + r · r

Scanning k downward from i−1, a candidate is taken when `value <= best`, so among equal values the
smallest k wins (the reference's "strict < scanning upward").

Pruning (exact). S is a prefix sum of non-negative terms, so it is non-decreasing, and every float
operation above is monotone; hence for k' ≤ k, once q(k) = λ_acc·(S[i] − S[k]) − d_target ≥ 0,
    value(k') ≥ C[k'] + q(k)·q(k) ≥ q(k)·q(k)
in floating point as well (the bound of the method notes, C ≥ 0). Since C[0] = 0 that bound alone needs
q(k)² > best ≈ C[i], and C[i] grows along the trajectory, so the scanned window would grow like
sqrt(C[i]). The kernel therefore also keeps the minimum of C per block of BLOCK frames: for k' in the
block of k, value(k') ≥ blockmin + q(k)²; for k' in an earlier block b, value(k') ≥ blockmin[b] + q(top_b)²
with top_b the block's last frame. The scan stops only when every one of these bounds is strictly
greater than the best value found (earlier blocks are checked until q(top_b)² alone exceeds it), so no
candidate that could win or tie is skipped, and the window stays about one or two kept segments long.
With λ_acc = 0 there is no bound; `max_span` then limits k to i − max_span (a banded DP: approximate).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def quaternion_angle(quats: np.ndarray, a: int, b: int) -> float:
    """Rotation angle (rad) between unit quaternions a and b; atan2 form, accurate near 0 and π."""
    dot = 0.0
    for j in range(4):
        dot += quats[a, j] * quats[b, j]
    sign = 1.0 if dot >= 0.0 else -1.0
    minus = 0.0
    plus = 0.0
    for j in range(4):
        d = quats[a, j] - sign * quats[b, j]
        s = quats[a, j] + sign * quats[b, j]
        minus += d * d
        plus += s * s
    return 4.0 * math.atan2(math.sqrt(minus), math.sqrt(plus))


@njit(cache=True)
def segment_info(positions, prefix, lambda_vel, lambda_acc, quats, lambda_rot, k, i):
    """λ_vel·chord + λ_acc·(S[i] − S[k]) [+ λ_rot·angle]: the information of the segment k → i."""
    acc = lambda_acc * (prefix[i] - prefix[k])
    squared = 0.0
    for d in range(positions.shape[1]):
        diff = positions[i, d] - positions[k, d]
        squared += diff * diff
    info = lambda_vel * math.sqrt(squared) + acc
    if lambda_rot > 0.0:
        info += lambda_rot * quaternion_angle(quats, k, i)
    return info


BLOCK = 32


@njit(cache=True)
def _earlier_blocks_exceed(block_min, prefix, s_i, lambda_acc, d_target, first_block, best):
    """True when every k' in blocks first_block, first_block−1, …, 0 has value > best (see module doc)."""
    for b in range(first_block, -1, -1):
        top = (b + 1) * BLOCK - 1
        q = lambda_acc * (s_i - prefix[top]) - d_target
        q2 = q * q
        if q2 > best:
            return True  # this and every earlier block: block_min >= 0 and q only grows
        if block_min[b] + q2 <= best:
            return False
    return True


@njit(cache=True)
def isr_dp(positions, prefix, lambda_vel, lambda_acc, d_target, quats, lambda_rot, lowest_k, max_span):
    """Optimal costs C, back-pointers prev and the number of (k, i) pairs evaluated.

    `lowest_k[i]` is the smallest k allowed for i (the last forced frame before i; all zeros for the
    unconstrained DP). `max_span` > 0 additionally restricts k ≥ i − max_span.
    """
    n = positions.shape[0]
    n_dims = positions.shape[1]
    use_rot = lambda_rot > 0.0
    prune = lambda_acc > 0.0
    cost = np.empty(n)
    prev = np.full(n, -1, dtype=np.int64)
    block_min = np.full(n // BLOCK + 1, np.inf)
    evaluated = 0
    if n == 0:
        return cost, prev, evaluated
    cost[0] = 0.0
    block_min[0] = 0.0
    for i in range(1, n):
        lo = lowest_k[i]
        if max_span > 0 and i - max_span > lo:
            lo = i - max_span
        s_i = prefix[i]
        best = np.inf
        best_k = i - 1
        for k in range(i - 1, lo - 1, -1):
            acc = lambda_acc * (s_i - prefix[k])
            if prune:
                q = acc - d_target
                if q >= 0.0:
                    b = k // BLOCK
                    if block_min[b] + q * q > best and _earlier_blocks_exceed(
                        block_min, prefix, s_i, lambda_acc, d_target, b - 1, best
                    ):
                        break
            squared = 0.0
            for d in range(n_dims):
                diff = positions[i, d] - positions[k, d]
                squared += diff * diff
            info = lambda_vel * math.sqrt(squared) + acc
            if use_rot:
                info += lambda_rot * quaternion_angle(quats, k, i)
            r = info - d_target
            value = cost[k] + r * r
            evaluated += 1
            if value <= best:
                best = value
                best_k = k
        cost[i] = best
        prev[i] = best_k
        b_i = i // BLOCK
        if best < block_min[b_i]:
            block_min[b_i] = best
    return cost, prev, evaluated


@njit(cache=True)
def backtrack(prev):
    """Indices of the optimal path, 0 … T−1, from the back-pointers."""
    n = prev.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    path = np.empty(n, dtype=np.int64)
    count = 0
    i = n - 1
    while i >= 0:
        path[count] = i
        count += 1
        i = prev[i]
    return path[:count][::-1].copy()


@njit(cache=True)
def path_cost(positions, prefix, lambda_vel, lambda_acc, d_target, quats, lambda_rot, indices):
    """The ISR objective of a given kept set, accumulated left to right like the DP's C."""
    total = 0.0
    for j in range(1, indices.shape[0]):
        r = segment_info(positions, prefix, lambda_vel, lambda_acc, quats, lambda_rot, indices[j - 1], indices[j]) - d_target
        total = total + r * r
    return total
