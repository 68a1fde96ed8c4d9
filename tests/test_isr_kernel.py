"""The numba kernel against a plain double-loop oracle written here from the method notes.

The oracle recomputes everything itself: dt, v, a (np.diff style, local mean interval, padding), |a| with
np.linalg.norm, S with np.cumsum (the library uses np.cumsum too; both are a sequential float64
accumulation, checked below), the chord as sqrt of the sum of squares in coordinate order, and the DP
scanning k upward keeping the first minimum (strict <). The kernel must return the same indices.
"""

import itertools
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from isr import ISRParams, resample
from isr.resample import as_quaternions, information_prefix

pytestmark = pytest.mark.batch  # CPU-bound, no clock to keep: it yields the CPU to the real-time tests

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ---------------------------------------------------------------------------- the oracle
def oracle_prefix(p, t, rate_invariant=False):
    n = len(p)
    if n <= 2:
        terms = np.zeros(n)
    else:
        dt = np.ones(n - 1) if t is None else np.maximum(np.diff(t), 1e-9)
        v = np.diff(p, axis=0) / dt[:, None]
        a_inner = (v[1:] - v[:-1]) / ((dt[:-1] + dt[1:]) / 2)[:, None]
        a = np.vstack([a_inner[:1], a_inner, a_inner[-1:]])
        terms = np.linalg.norm(a, axis=1)
        if rate_invariant:
            terms = terms * np.append(dt, dt[-1])
    return np.concatenate([[0.0], np.cumsum(terms)])


def oracle_angle(q, a, b):
    dot = 0.0
    for j in range(4):
        dot += q[a, j] * q[b, j]
    sign = 1.0 if dot >= 0.0 else -1.0
    minus = plus = 0.0
    for j in range(4):
        d = q[a, j] - sign * q[b, j]
        s = q[a, j] + sign * q[b, j]
        minus += d * d
        plus += s * s
    return 4.0 * math.atan2(math.sqrt(minus), math.sqrt(plus))


def oracle_segment_cost(p, S, params, k, i, quats=None):
    squared = 0.0
    for d in range(p.shape[1]):
        diff = p[i, d] - p[k, d]
        squared += diff * diff
    info = params.lambda_vel * math.sqrt(squared) + params.lambda_acc * (S[i] - S[k])
    if params.lambda_rot > 0:
        info += params.lambda_rot * oracle_angle(quats, k, i)
    r = info - params.d_target
    return r * r


def oracle_dp(p, S, params, lowest=None, max_span=None, quats=None):
    """Plain O(T²) double loop; `lowest[i]` restricts k (constraints), `max_span` bands it."""
    n = len(p)
    if n == 0:
        return [], 0.0
    C = [0.0] * n
    prev = [-1] * n
    for i in range(1, n):
        lo = 0 if lowest is None else lowest[i]
        if max_span is not None:
            lo = max(lo, i - max_span)
        best, best_k = None, None
        for k in range(lo, i):
            value = C[k] + oracle_segment_cost(p, S, params, k, i, quats)
            if best is None or value < best:
                best, best_k = value, k
        C[i], prev[i] = best, best_k
    path = [n - 1]
    while path[-1] != 0:
        path.append(prev[path[-1]])
    return path[::-1], C[-1]


def oracle_reference_forced(g, threshold=0.05, gap=20):
    forced = set()
    for i in range(len(g) - 1):
        if abs(g[i + 1] - g[i]) > threshold:
            forced.update((i, i + 1))
    frames = sorted(forced)
    out, start = [], None
    for j, f in enumerate(frames):
        if start is None:
            start = f
        if j == len(frames) - 1 or frames[j + 1] - f > gap:
            out.extend(range(start, f + 1))
            start = None
    return out


def oracle_events(g, threshold=0.05):
    forced = set()
    for i in range(len(g) - 1):
        if abs(g[i + 1] - g[i]) > threshold:
            forced.update((i, i + 1))
    return sorted(forced)


def lowest_from_forced(n, forced):
    anchors = sorted(set(forced) | {0, n - 1})
    lowest = [0] * n
    for i in range(1, n):
        lowest[i] = max(a for a in anchors if a < i)
    return lowest


# ---------------------------------------------------------------------------- strategies
@st.composite
def trajectories(draw, max_len=60):
    n = draw(st.integers(0, max_len))
    dims = draw(st.sampled_from([1, 2, 3]))
    kind = draw(st.sampled_from(["smooth", "grid", "still", "pauses"]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if kind == "smooth":
        p = np.cumsum(rng.normal(0, draw(st.sampled_from([0.001, 0.01, 0.05])), (n, dims)), axis=0)
    elif kind == "grid":
        # Small integer coordinates: many exactly equal chords, accelerations and costs (ties).
        p = rng.integers(-2, 3, (n, dims)).astype(float) * draw(st.sampled_from([1.0, 0.01, 0.05]))
    elif kind == "still":
        p = np.zeros((n, dims)) + rng.normal(0, 1, dims)
    else:
        steps = rng.normal(0, 0.01, (n, dims)) * (rng.random((n, 1)) < 0.4)
        p = np.cumsum(steps, axis=0)
    timing = draw(st.sampled_from(["none", "regular", "jitter", "tiny"]))
    if timing == "none":
        t = None
    elif timing == "regular":
        t = np.arange(n) / 30.0
    elif timing == "jitter":
        t = np.cumsum(rng.uniform(0.01, 0.06, n))
    else:
        # Some intervals below the 1e-9 clamp.
        t = np.cumsum(np.where(rng.random(n) < 0.3, 1e-12, 1 / 30)) + 1.0
    return p, t


params_strategy = st.builds(
    ISRParams,
    d_target=st.sampled_from([0.05, 0.01, 0.2, 1.0, 0.0371]),
    lambda_vel=st.sampled_from([1.0, 0.0, 2.5]),
    lambda_acc=st.sampled_from([0.01, 0.0, 0.03, 1e-4, 1.0]),
)


@st.composite
def grippers(draw, n):
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    levels = np.array([0.0, 0.03, 0.5, 1.0])
    g = levels[rng.integers(0, 4, n)]
    hold = rng.random(n) < draw(st.sampled_from([0.5, 0.9, 0.97]))
    for i in range(1, n):
        if hold[i]:
            g[i] = g[i - 1]
    return g


# ---------------------------------------------------------------------------- tests
def test_cumsum_is_the_sequential_loop():
    terms = np.abs(np.random.default_rng(3).standard_normal(5000)) * 1e3
    loop, s = [0.0], 0.0
    for x in terms:
        s += x
        loop.append(s)
    np.testing.assert_array_equal(np.concatenate([[0.0], np.cumsum(terms)]), np.array(loop))


@SETTINGS
@given(traj=trajectories(), rate_invariant=st.booleans())
def test_prefix_is_bit_identical_to_oracle(traj, rate_invariant):
    p, t = traj
    assume(t is not None or not rate_invariant)
    np.testing.assert_array_equal(information_prefix(p, t, rate_invariant), oracle_prefix(p, t, rate_invariant))


@SETTINGS
@given(traj=trajectories(), params=params_strategy)
def test_pure_dp_matches_oracle(traj, params):
    p, t = traj
    result = resample(p, t, params=params, keyframes=None)
    expected, expected_cost = oracle_dp(p, oracle_prefix(p, t), params)
    assert result.indices.tolist() == expected
    assert result.cost == expected_cost
    if len(p) >= 1:
        assert vectorized_oracle(np.asarray(p), oracle_prefix(p, t), params) == expected
    if len(p) >= 2:
        assert result.indices[0] == 0 and result.indices[-1] == len(p) - 1


@SETTINGS
@given(data=st.data(), traj=trajectories(), params=params_strategy)
def test_reference_keyframes_match_oracle(data, traj, params):
    p, t = traj
    g = data.draw(grippers(len(p)))
    result = resample(p, t, params=params, gripper=g, keyframes="reference")
    path, _ = oracle_dp(p, oracle_prefix(p, t), params)
    forced = oracle_reference_forced(g)
    assert result.indices.tolist() == sorted(set(path) | set(forced))
    assert result.forced_indices.tolist() == forced
    assert result.dp_indices.tolist() == path


@SETTINGS
@given(data=st.data(), traj=trajectories(), params=params_strategy)
def test_constrained_matches_restricted_oracle(data, traj, params):
    p, t = traj
    g = data.draw(grippers(len(p)))
    result = resample(p, t, params=params, gripper=g, keyframes="constrained")
    forced = oracle_events(g)
    expected, expected_cost = oracle_dp(p, oracle_prefix(p, t), params, lowest=lowest_from_forced(len(p), forced))
    assert result.indices.tolist() == expected
    assert result.cost == expected_cost
    assert set(forced) <= set(result.indices.tolist())


def brute_force_constrained(p, S, params, forced):
    """Exhaustive minimum over all kept sets that contain 0, T−1 and every forced frame."""
    n = len(p)
    must = sorted(set(forced) | {0, n - 1})
    free = [i for i in range(n) if i not in must]
    best = None
    for r in range(len(free) + 1):
        for extra in itertools.combinations(free, r):
            kept = sorted(must + list(extra))
            cost = 0.0
            for a, b in zip(kept[:-1], kept[1:]):
                cost += oracle_segment_cost(p, S, params, a, b)
            if best is None or cost < best[0]:
                best = (cost, kept)
    return best


@settings(max_examples=60, deadline=None)
@given(data=st.data(), traj=trajectories(max_len=11), params=params_strategy)
def test_constrained_is_the_brute_force_optimum(data, traj, params):
    p, t = traj
    assume(len(p) >= 2)
    g = data.draw(grippers(len(p)))
    result = resample(p, t, params=params, gripper=g, keyframes="constrained")
    S = oracle_prefix(p, t)
    best_cost, _ = brute_force_constrained(p, S, params, oracle_events(g))
    assert math.isclose(result.cost, best_cost, rel_tol=1e-9, abs_tol=1e-15)
    own = sum(oracle_segment_cost(p, S, params, a, b) for a, b in zip(result.indices[:-1], result.indices[1:]))
    assert math.isclose(own, result.cost, rel_tol=1e-12, abs_tol=1e-15)


@settings(max_examples=60, deadline=None)
@given(traj=trajectories(max_len=11), params=params_strategy)
def test_pure_dp_is_the_brute_force_optimum(traj, params):
    p, t = traj
    assume(len(p) >= 2)
    result = resample(p, t, params=params, keyframes=None)
    best_cost, _ = brute_force_constrained(p, oracle_prefix(p, t), params, [])
    assert math.isclose(result.cost, best_cost, rel_tol=1e-9, abs_tol=1e-15)


@SETTINGS
@given(traj=trajectories(), params=params_strategy, span=st.integers(1, 8))
def test_max_span_matches_banded_oracle(traj, params, span):
    p, t = traj
    result = resample(p, t, params=params, keyframes=None, max_span=span)
    expected, _ = oracle_dp(p, oracle_prefix(p, t), params, max_span=span)
    assert result.indices.tolist() == expected
    assert np.all(np.diff(result.indices) <= span)


@SETTINGS
@given(traj=trajectories(max_len=40), lambda_rot=st.sampled_from([0.01, 0.05, 0.2]), data=st.data())
def test_orientation_term_matches_oracle(traj, lambda_rot, data):
    p, t = traj
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    quats_xyzw = rng.normal(size=(len(p), 4))
    if len(p) and data.draw(st.booleans()):
        quats_xyzw[rng.random(len(p)) < 0.5] = quats_xyzw[0]  # repeated orientations: exact ties
    params = ISRParams(lambda_rot=lambda_rot)
    result = resample(p, t, params=params, keyframes=None, orientations=quats_xyzw)
    quats = as_quaternions(quats_xyzw, np.asarray(p, float))
    expected, _ = oracle_dp(p, oracle_prefix(p, t), params, quats=quats)
    assert result.indices.tolist() == expected


@SETTINGS
@given(traj=trajectories(), params=params_strategy)
def test_rate_invariant_matches_oracle(traj, params):
    p, t = traj
    assume(t is not None)
    params = params.replace(rate_invariant=True)
    result = resample(p, t, params=params, keyframes=None)
    expected, _ = oracle_dp(p, oracle_prefix(p, t, rate_invariant=True), params)
    assert result.indices.tolist() == expected


def test_exact_ties_take_the_smallest_k():
    # All points equal and no acceleration: every segment costs d², so the cheapest path is the single
    # jump 0 → T−1, and every C[i] ties over all k: prev must be 0 (smallest k) everywhere.
    p = np.zeros((30, 3))
    result = resample(p, keyframes=None)
    assert result.indices.tolist() == [0, 29]
    # Collinear equally spaced points at exactly d_target: keeping every frame is optimal with cost 0.
    line = np.arange(10.0)[:, None] * np.array([[0.25, 0.0]])
    assert resample(line, params=ISRParams(d_target=0.25, lambda_acc=0.0), keyframes=None).indices.tolist() == list(range(10))


def test_pruning_keeps_the_window_local():
    from isr.resample import prepare, solve

    def pairs_per_frame(n):
        rng = np.random.default_rng(7)
        p = np.cumsum(rng.normal(0, 0.004, (n, 3)) * (rng.random((n, 1)) < 0.6), axis=0)
        result, evaluated = solve(prepare(p, np.arange(n) / 30), ISRParams(), None)
        return evaluated / n, n / result.n_kept

    short, frames_per_segment = pairs_per_frame(2_000)
    long, _ = pairs_per_frame(40_000)
    # Work per frame is a few kept segments' worth and does not grow with T (the full DP: T/2).
    assert short < 6 * frames_per_segment
    assert long < 1.3 * short


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(150, 250), params=params_strategy)
def test_long_pausy_trajectories_match_oracle(seed, n, params):
    # Long enough that the pruning bound stops most scans early.
    rng = np.random.default_rng(seed)
    p = np.cumsum(rng.normal(0, 0.01, (n, 3)) * (rng.random((n, 1)) < 0.5), axis=0)
    t = np.cumsum(rng.uniform(0.02, 0.05, n))
    result = resample(p, t, params=params, keyframes=None)
    expected, _ = oracle_dp(p, oracle_prefix(p, t), params)
    assert result.indices.tolist() == expected


def vectorized_oracle(p, S, params):
    """The same double loop with the inner loop over k in numpy (element-wise IEEE operations in the same
    order, first minimum by np.argmin), fast enough for thousands of frames."""
    n = len(p)
    C = np.zeros(n)
    prev = np.full(n, -1)
    for i in range(1, n):
        diff = p[i] - p[:i]
        squared = diff[:, 0] * diff[:, 0]
        for d in range(1, p.shape[1]):
            squared = squared + diff[:, d] * diff[:, d]
        r = (params.lambda_vel * np.sqrt(squared) + params.lambda_acc * (S[i] - S[:i])) - params.d_target
        values = C[:i] + r * r
        prev[i] = int(np.argmin(values))
        C[i] = values[prev[i]]
    path = [n - 1]
    while path[-1] != 0:
        path.append(int(prev[path[-1]]))
    return path[::-1]


@settings(max_examples=8, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(800, 2500),
    grid=st.booleans(),
    params=st.builds(
        ISRParams,
        d_target=st.sampled_from([0.05, 0.02, 0.1]),
        lambda_vel=st.sampled_from([1.0, 0.3]),
        lambda_acc=st.sampled_from([0.01, 0.03, 1e-3]),
    ),
)
def test_thousands_of_frames_match_vectorized_oracle(seed, n, grid, params):
    # Many kernel blocks: exercises the block-minimum pruning far from frame 0.
    rng = np.random.default_rng(seed)
    moving = rng.random((n, 1)) < 0.5
    if grid:
        p = np.cumsum(rng.integers(-1, 2, (n, 3)) * moving, axis=0) * 0.004
    else:
        p = np.cumsum(rng.normal(0, 0.006, (n, 3)) * moving, axis=0)
    t = np.arange(n) / 30.0
    result = resample(p, t, params=params, keyframes=None)
    assert result.indices.tolist() == vectorized_oracle(p, oracle_prefix(p, t), params)
