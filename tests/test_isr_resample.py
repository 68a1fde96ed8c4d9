"""isr.resample: API, edge cases, bad input and the optional extensions."""

import dataclasses
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import isr
from isr import ISRParams, ISRResult, resample

pytestmark = pytest.mark.batch  # CPU-bound, no clock to keep: it yields the CPU to the real-time tests


def human_like(n, fps=30.0, seed=0):
    """Pauses, slow approaches and fast transits, like a teleoperated episode."""
    rng = np.random.default_rng(seed)
    speeds = np.repeat(rng.choice([0.0, 0.02, 0.25], size=n // 20 + 1, p=[0.3, 0.4, 0.3]), 20)[:n]
    heading = np.cumsum(rng.normal(0, 0.05, (n, 3)), axis=0)
    direction = np.stack([np.cos(heading[:, 0]), np.sin(heading[:, 0]), 0.3 * np.sin(heading[:, 1])], axis=1)
    steps = direction * speeds[:, None] / fps + rng.normal(0, 2e-5, (n, 3))
    return np.cumsum(steps, axis=0), np.arange(n) / fps


# ---------------------------------------------------------------------------- API and contract
def test_defaults_and_contract():
    assert ISRParams() == ISRParams(d_target=0.05, lambda_vel=1.0, lambda_acc=0.01)
    p, t = human_like(400)
    r = isr.resample(p, t)
    assert isinstance(r, ISRResult)
    assert r.indices.dtype == np.int64 and r.indices[0] == 0 and r.indices[-1] == 399
    assert np.all(np.diff(r.indices) > 0)
    assert r.kept_ratio == r.indices.size / 400 and r.n_total == 400
    assert r.keyframes == "reference" and r.params == ISRParams()
    assert r.cost >= 0 and r.cost == r.kept_cost
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.cost = 1.0
    with pytest.raises(ValueError):
        r.indices[0] = 5  # read-only array
    d = r.as_dict()
    assert d["n_kept"] == r.n_kept and d["params"]["d_target"] == 0.05


def test_isr_does_not_import_app_drivers_or_lerobot():
    import subprocess

    code = "import isr, isr.kinematics, sys; print(sorted(m for m in sys.modules if m.split('.')[0] in ('app', 'drivers', 'sim_drivers', 'lerobot')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


@pytest.mark.parametrize("keyframes", ["reference", "constrained", None])
def test_tiny_inputs(keyframes):
    g = None if keyframes is None else np.zeros(0)
    r0 = resample(np.zeros((0, 3)), gripper=g, keyframes=keyframes)
    assert r0.indices.tolist() == [] and r0.kept_ratio == 0.0 and r0.cost == 0.0
    r1 = resample(np.ones((1, 3)), np.array([0.5]), gripper=None if g is None else [1.0], keyframes=keyframes)
    assert r1.indices.tolist() == [0] and r1.kept_ratio == 1.0
    p2 = np.array([[0, 0, 0], [0.01, 0, 0]], float)
    r2 = resample(p2, [0.0, 0.1], gripper=None if g is None else [1.0, 0.0], keyframes=keyframes)
    assert r2.indices.tolist() == [0, 1]
    assert r2.cost == pytest.approx((0.01 - 0.05) ** 2)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(2, 80), seed=st.integers(0, 10_000), mode=st.sampled_from(["reference", "constrained", None]))
def test_endpoints_always_kept(n, seed, mode):
    rng = np.random.default_rng(seed)
    p = rng.normal(0, 0.1, (n, 3))
    g = (rng.random(n) < 0.5).astype(float)
    r = resample(p, gripper=g, keyframes=mode)
    assert r.indices[0] == 0 and r.indices[-1] == n - 1


def test_list_and_float32_inputs_are_accepted():
    p, t = human_like(100)
    base = resample(p, t)
    assert resample(p.tolist(), t.tolist()).indices.tolist() == base.indices.tolist()
    assert resample(p.astype(np.float32)).n_total == 100


# ---------------------------------------------------------------------------- bad input
def test_nan_or_inf_names_the_first_bad_frame():
    p = np.zeros((10, 3))
    p[6, 1] = np.nan
    p[8, 0] = np.inf
    with pytest.raises(ValueError, match=r"positions contains NaN or inf at frame 6"):
        resample(p)
    t = np.arange(10.0)
    t[4] = np.inf
    with pytest.raises(ValueError, match=r"timestamps contains NaN or inf at frame 4"):
        resample(np.zeros((10, 3)), t)
    g = np.zeros(10)
    g[2] = np.nan
    with pytest.raises(ValueError, match=r"gripper contains NaN or inf at frame 2"):
        resample(np.zeros((10, 3)), gripper=g)


def test_wrong_shapes_state_both_shapes():
    with pytest.raises(ValueError, match=r"\(10,\)"):
        resample(np.zeros(10))
    with pytest.raises(ValueError, match=r"\(2, 3, 4\)"):
        resample(np.zeros((2, 3, 4)))
    with pytest.raises(ValueError, match=r"timestamps has shape \(9,\) but positions has shape \(10, 3\)"):
        resample(np.zeros((10, 3)), np.arange(9.0))
    with pytest.raises(ValueError, match=r"gripper has shape \(11,\) but positions has shape \(10, 3\)"):
        resample(np.zeros((10, 3)), gripper=np.zeros(11))
    with pytest.raises(ValueError, match=r"timestamps has shape \(10, 1\) but positions has shape \(10, 3\)"):
        resample(np.zeros((10, 3)), np.zeros((10, 1)))
    with pytest.raises(ValueError, match=r"orientations has shape \(10, 3\) but positions has shape \(10, 3\)"):
        resample(np.zeros((10, 3)), params=ISRParams(lambda_rot=0.1), orientations=np.zeros((10, 3)))


def test_non_increasing_timestamps_name_the_frame():
    t = np.array([0.0, 0.1, 0.2, 0.2, 0.4])
    with pytest.raises(ValueError, match=r"frame 3 .* is not after frame 2"):
        resample(np.zeros((5, 3)), t)
    with pytest.raises(ValueError, match=r"frame 1 "):
        resample(np.zeros((3, 3)), [1.0, 0.5, 2.0])


@pytest.mark.parametrize(
    "kwargs",
    [
        {"d_target": 0.0},
        {"d_target": -0.1},
        {"lambda_vel": -1.0},
        {"lambda_acc": -0.01},
        {"lambda_rot": -0.5},
        {"d_target": float("nan")},
        {"lambda_acc": float("inf")},
        {"gripper_threshold": -0.05},
        {"gripper_merge_gap": -1},
        {"gripper_merge_gap": 2.5},
        {"constrained_forced": "all"},
        {"d_target": "0.05"},
    ],
)
def test_bad_params_raise(kwargs):
    with pytest.raises(ValueError):
        ISRParams(**kwargs)


def test_bad_options_raise():
    p = np.zeros((5, 3))
    with pytest.raises(ValueError, match="keyframes"):
        resample(p, keyframes="gripper")
    with pytest.raises(ValueError, match="max_span"):
        resample(p, max_span=0)
    with pytest.raises(ValueError, match="needs timestamps"):
        resample(p, params=ISRParams(rate_invariant=True))
    with pytest.raises(ValueError, match="needs orientations"):
        resample(p, params=ISRParams(lambda_rot=0.1))
    bad_rot = np.tile(np.eye(3), (5, 1, 1))
    bad_rot[3] *= 2
    with pytest.raises(ValueError, match="frame 3 is not a rotation"):
        resample(p, params=ISRParams(lambda_rot=0.1), orientations=bad_rot)
    with pytest.raises(ValueError, match="ISRParams"):
        resample(p, params={"d_target": 0.05})


# ---------------------------------------------------------------------------- gripper modes
def grasp_episode():
    p, t = human_like(300, seed=3)
    p[100:170] = p[100]  # the arm holds still while the gripper works
    g = np.ones(300)
    g[110], g[111:120] = 0.75, 0.5  # two fast steps (events at 109, 110), a hold ...
    g[120:] = 0.0  # ... and the final close (event at 119): one cluster 109 … 120
    g[150] = 0.2  # a twitch 29 frames later (events 149, 150): a second cluster
    return p, t, g


def test_reference_fills_clusters_constrained_does_not():
    p, t, g = grasp_episode()
    ref = resample(p, t, gripper=g, keyframes="reference")
    con = resample(p, t, gripper=g, keyframes="constrained")
    pure = resample(p, t, keyframes=None)
    assert ref.forced_indices.tolist() == list(range(109, 121)) + [149, 150, 151]
    assert set(ref.forced_indices) <= set(ref.indices)
    assert ref.dp_indices.tolist() == pure.indices.tolist()
    assert con.forced_indices.tolist() == [109, 110, 111, 119, 120, 149, 150, 151]
    assert set(con.forced_indices) <= set(con.indices)
    assert con.n_kept < ref.n_kept  # no every-frame block while the arm holds still
    # Constrained cost is the optimum under the constraints: no worse than the reference's union.
    assert con.cost <= ref.kept_cost
    assert pure.cost <= con.cost


def test_reference_merge_gap_expands_whole_range():
    p, t, g = grasp_episode()
    wide = resample(p, t, gripper=g, params=ISRParams(gripper_merge_gap=30), keyframes="reference")
    assert wide.forced_indices.tolist() == list(range(109, 152))


def test_constrained_endpoints_option():
    p, t, g = grasp_episode()
    params = ISRParams(constrained_forced="endpoints")
    r = resample(p, t, gripper=g, params=params, keyframes="constrained")
    assert r.forced_indices.tolist() == [109, 120, 149, 151]
    assert {109, 120, 149, 151} <= set(r.indices.tolist())
    merged = resample(p, t, gripper=g, params=params.replace(gripper_merge_gap=30), keyframes="constrained")
    assert merged.forced_indices.tolist() == [109, 151]


def test_gripper_threshold_parameter():
    p, t, g = grasp_episode()
    r = resample(p, t, gripper=g, params=ISRParams(gripper_threshold=0.5), keyframes="constrained")
    assert r.forced_indices.size == 0


# ---------------------------------------------------------------------------- options
def test_lambda_acc_zero_without_span_is_the_full_dp_and_span_is_banded():
    p, t = human_like(500, seed=5)
    params = ISRParams(lambda_acc=0.0, d_target=0.02)
    full = resample(p, t, params=params, keyframes=None)
    banded = resample(p, t, params=params, keyframes=None, max_span=400)
    assert banded.indices.tolist() == full.indices.tolist()  # span wider than any segment: same answer
    narrow = resample(p, t, params=params, keyframes=None, max_span=3)
    assert np.all(np.diff(narrow.indices) <= 3) and narrow.cost >= full.cost
    assert narrow.max_span == 3


def smooth_motion(fps, seconds=8.0):
    t = np.arange(int(seconds * fps)) / fps
    p = np.stack([0.15 * np.sin(1.3 * t), 0.1 * np.cos(2.1 * t), 0.05 * np.sin(0.7 * t)], axis=1)
    return p, t


def test_rate_invariant_keeps_similar_counts_across_frame_rates():
    # Acceleration-dominated setting so the frame-rate dependence shows.
    plain = ISRParams(d_target=0.05, lambda_vel=0.2, lambda_acc=0.01)
    invariant = ISRParams(d_target=0.05, lambda_vel=0.2, lambda_acc=0.01 * 30, rate_invariant=True)
    counts_plain, counts_invariant = [], []
    for fps in (15, 30, 60):
        p, t = smooth_motion(fps)
        counts_plain.append(resample(p, t, params=plain, keyframes=None).n_kept)
        counts_invariant.append(resample(p, t, params=invariant, keyframes=None).n_kept)
    spread = lambda c: max(c) / min(c)  # noqa: E731
    assert spread(counts_plain) > 2.0
    assert spread(counts_invariant) < 1.25
    # At 30 Hz, lambda_ri = 30 × lambda_paper reproduces the paper's setting almost exactly.
    assert abs(counts_invariant[1] - counts_plain[1]) <= 0.05 * counts_plain[1] + 1


def test_orientation_term_keeps_frames_of_a_wrist_turn_in_place():
    n = 120
    t = np.arange(n) / 30.0
    p = np.zeros((n, 3))
    p[:, 0] = np.linspace(0, 0.1, n)
    p[40:80] = p[40]  # the flange stays put while the wrist turns
    angle = np.clip((np.arange(n) - 40) / 40, 0, 1) * np.pi / 2
    rot = np.zeros((n, 3, 3))
    rot[:, 0, 0] = np.cos(angle)
    rot[:, 0, 1] = -np.sin(angle)
    rot[:, 1, 0] = np.sin(angle)
    rot[:, 1, 1] = np.cos(angle)
    rot[:, 2, 2] = 1.0
    without = resample(p, t, params=ISRParams(d_target=0.01), keyframes=None, orientations=rot)
    with_rot = resample(p, t, params=ISRParams(d_target=0.01, lambda_rot=0.05), keyframes=None, orientations=rot)
    inside = lambda r: int(np.sum((r.indices > 40) & (r.indices < 80)))  # noqa: E731
    assert inside(without) <= 1
    assert inside(with_rot) >= 5
    # Quaternions (x, y, z, w) give the same answer as the matrices.
    quat = np.stack([np.zeros(n), np.zeros(n), np.sin(angle / 2), np.cos(angle / 2)], axis=1)
    same = resample(p, t, params=ISRParams(d_target=0.01, lambda_rot=0.05), keyframes=None, orientations=quat)
    assert same.n_kept == with_rot.n_kept


def test_quaternion_conversion_round_trip():
    from isr.resample import quaternions_from_matrices

    rng = np.random.default_rng(0)
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    r = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], axis=1)
    back = quaternions_from_matrices(r)
    np.testing.assert_allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-12)
