"""Baselines, metrics and calibration."""

import math

import numpy as np
import pytest

import isr
from isr import ISRParams, calibrate, summarize
from isr.baselines import douglas_peucker, equal_chord, uniform
from isr.metrics import max_deviation

pytestmark = pytest.mark.batch  # CPU-bound, no clock to keep: it yields the CPU to the real-time tests


def human_like(n, fps=30.0, seed=0):
    rng = np.random.default_rng(seed)
    speeds = np.repeat(rng.choice([0.0, 0.02, 0.25], size=n // 20 + 1, p=[0.3, 0.4, 0.3]), 20)[:n]
    heading = np.cumsum(rng.normal(0, 0.05, (n, 3)), axis=0)
    direction = np.stack([np.cos(heading[:, 0]), np.sin(heading[:, 0]), 0.3 * np.sin(heading[:, 1])], axis=1)
    return np.cumsum(direction * speeds[:, None] / fps, axis=0), np.arange(n) / fps


# ---------------------------------------------------------------------------- baselines
def test_uniform():
    p, t = human_like(10)
    r = uniform(p, 3, t)
    assert r.indices.tolist() == [0, 3, 6, 9] and r.method == "uniform_3x"
    assert uniform(p, 4).indices.tolist() == [0, 4, 8, 9]
    assert uniform(p, 4, include_last=False).indices.tolist() == [0, 4, 8]
    assert isinstance(r, isr.ISRResult) and r.kept_ratio == 0.4
    assert uniform(np.zeros((0, 3))).indices.tolist() == []
    with pytest.raises(ValueError):
        uniform(p, 0)


def test_equal_chord_spacing():
    p, t = human_like(600, seed=1)
    r = equal_chord(p, 0.005, t)
    steps = np.linalg.norm(np.diff(p[r.indices], axis=0), axis=1)
    assert np.all(steps[:-1] >= 0.005)  # the final step to T−1 may be shorter
    assert r.indices[0] == 0 and r.indices[-1] == 599
    with pytest.raises(ValueError):
        equal_chord(p, 0.0)


def test_douglas_peucker_bounds_the_deviation():
    p, t = human_like(800, seed=2)
    for eps in (0.002, 0.005, 0.01):
        r = douglas_peucker(p, eps, t)
        assert max_deviation(p, r.indices) <= eps + 1e-12
        assert r.indices[0] == 0 and r.indices[-1] == 799
    coarse, fine = douglas_peucker(p, 0.01), douglas_peucker(p, 0.002)
    assert coarse.n_kept < fine.n_kept
    line = np.linspace(0, 1, 50)[:, None] * np.ones((1, 3))
    assert douglas_peucker(line, 1e-9).indices.tolist() == [0, 49]


def test_baselines_report_the_isr_objective():
    p, t = human_like(300, seed=4)
    best = isr.resample(p, t, keyframes=None)
    for r in (uniform(p, 3, t), equal_chord(p, 0.005, t), douglas_peucker(p, 0.005, t)):
        assert r.cost >= best.cost  # ISR is optimal for its own objective
        assert r.kept_cost == r.cost


# ---------------------------------------------------------------------------- metrics
def test_summarize_by_hand():
    # Straight line with a pause: kept steps of 10 mm, 10 mm and 1 mm.
    p = np.zeros((6, 3))
    p[:, 0] = [0.0, 0.005, 0.010, 0.020, 0.020, 0.021]
    g = np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])  # change between frames 2 and 3
    s = summarize(p, None, [0, 2, 3, 5], g, params=ISRParams(lambda_acc=0.0, d_target=0.01))
    assert s.n_kept == 4 and s.kept_ratio == pytest.approx(4 / 6)
    steps = np.array([0.010, 0.010, 0.001])
    assert s.mean_step_m == pytest.approx(steps.mean())
    assert s.spacing_cv == pytest.approx(steps.std() / steps.mean())
    assert s.pause_fraction == pytest.approx(1 / 3)
    assert s.max_deviation_m == pytest.approx(0.0, abs=1e-15)
    assert s.n_gripper_events == 1 and s.gripper_event_retention == 1.0
    assert s.segment_info_mean == pytest.approx(steps.mean())
    assert s.segment_info_over_target == pytest.approx(steps.mean() / 0.01)
    d = s.as_dict()
    assert d["n_kept"] == 4 and set(d) >= {"spacing_cv", "pause_fraction", "gripper_event_retention"}


def test_gripper_retention_window():
    p = np.zeros((20, 3))
    g = np.zeros(20)
    g[10:] = 1.0  # change between 9 and 10: retained by a kept frame in 8 … 11
    for kept, expected in (([0, 8, 19], 1.0), ([0, 11, 19], 1.0), ([0, 7, 19], 0.0), ([0, 12, 19], 0.0)):
        assert summarize(p, None, kept, g).gripper_event_retention == expected
    assert summarize(p, None, [0, 19]).gripper_event_retention is None


def test_max_deviation_of_a_corner():
    p = np.array([[0, 0, 0], [1, 1, 0], [2, 0, 0]], float)
    assert max_deviation(p, np.array([0, 2])) == pytest.approx(1.0)
    assert max_deviation(p, np.array([0, 1, 2])) == 0.0


def test_isr_spacing_is_more_uniform_than_uniform_sampling():
    p, t = human_like(1500, seed=6)
    r_isr = isr.resample(p, t)
    r_uni = uniform(p, 3, t)
    s_isr, s_uni = summarize(p, t, r_isr.indices), summarize(p, t, r_uni.indices)
    assert s_isr.pause_fraction < s_uni.pause_fraction
    assert s_isr.spacing_cv < s_uni.spacing_cv


def test_summarize_bad_indices():
    p = np.zeros((5, 3))
    with pytest.raises(ValueError, match="increasing"):
        summarize(p, None, [0, 3, 2])
    with pytest.raises(ValueError, match=r"\[0, 4\]"):
        summarize(p, None, [0, 5])
    with pytest.raises(ValueError, match="integer"):
        summarize(p, None, [0.0, 4.0])
    s = summarize(p, None, [0])
    assert math.isnan(s.spacing_cv) and s.max_deviation_m == 0.0


# ---------------------------------------------------------------------------- calibrate
def test_calibrate_hits_the_target_ratio():
    episodes = [human_like(n, seed=s) for n, s in ((900, 1), (600, 2), (1200, 3))]
    positions = [e[0] for e in episodes]
    stamps = [e[1] for e in episodes]
    for target in (0.2, 0.35):
        c = calibrate(positions, target, timestamps=stamps, tolerance=0.005)
        assert c.converged and abs(c.achieved_ratio - target) <= 0.005
        kept = sum(isr.resample(p, t, params=c.params, keyframes=None).n_kept for p, t in zip(positions, stamps))
        assert kept / sum(len(p) for p in positions) == pytest.approx(c.achieved_ratio)
        assert c.params.lambda_acc == 0.01 and len(c.episode_ratios) == 3
    assert calibrate(positions, 0.2, timestamps=stamps).d_target > calibrate(positions, 0.35, timestamps=stamps).d_target
    assert c.as_dict()["params"]["d_target"] == c.d_target


def test_calibrate_bad_input():
    p, t = human_like(100)
    with pytest.raises(ValueError, match="target_ratio"):
        calibrate([p], 0.0)
    with pytest.raises(ValueError, match="target_ratio"):
        calibrate([p], 1.5)
    with pytest.raises(ValueError, match="at least one"):
        calibrate([], 0.3)
    with pytest.raises(ValueError, match="timestamps has 2 entries"):
        calibrate([p], 0.3, timestamps=[t, t])
