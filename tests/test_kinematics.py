"""Piper forward kinematics against the SDK's published DH test vectors (piper_can.md §4.2)."""

import time

import numpy as np
import pytest

from isr.kinematics import DEFAULT_URDF_PATH, PiperKinematics, rpy_from_rotation

pytestmark = pytest.mark.batch  # CPU-bound, no clock to keep: it yields the CPU to the real-time tests

# q (rad) -> flange (mm), flange RPY (deg), TCP at +145 mm along flange z (mm); new DH, fw >= S-V1.6-3.
FK_VECTORS = [
    ((0, 0, 0, 0, 0, 0), (56.128, 0, 213.266), (0, 85, 0), (200.576, 0, 225.904)),
    ((0.2, 0.2, -0.2, 0.3, -0.2, 0.5), (65.854, 7.898, 285.650), (68.511, 41.469, 83.347), (203.941, 27.203, 325.452)),
    ((0, 1, -1, 0, 0, 0), (218.417, 0, 433.166), (0, 85, 0), (362.865, 0, 445.803)),
    ((-0.5, 1.2, -0.8, 0.4, 0.6, -1.0), (216.599, -95.528, 275.825), (-160.696, 37.498, -159.358), (311.454, -111.017, 167.254)),
]
TOL_MM = 0.5
TOL_DEG = 0.05


@pytest.fixture(scope="module")
def kin():
    return PiperKinematics()


@pytest.mark.parametrize("q, flange_mm, rpy_deg, tcp_mm", FK_VECTORS)
def test_fk_vectors_flange_tcp_and_rpy(kin, q, flange_mm, rpy_deg, tcp_mm):
    flange = kin.ee_positions(np.array(q, float), frame="flange") * 1000
    tcp = kin.ee_positions(np.array(q, float)) * 1000
    np.testing.assert_allclose(flange, flange_mm, atol=TOL_MM)
    np.testing.assert_allclose(tcp, tcp_mm, atol=TOL_MM)
    rotation = kin.ee_poses(np.array(q, float), frame="flange")[:3, :3]
    rpy = np.degrees(rpy_from_rotation(rotation))
    # Compare angles on the circle (±180° wraps).
    diff = (rpy - np.array(rpy_deg) + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(diff, 0.0, atol=TOL_DEG)


def test_batch_matches_single_and_shapes(kin):
    qs = np.array([v[0] for v in FK_VECTORS], float)
    batch = kin.ee_positions(qs)
    assert batch.shape == (4, 3)
    for i, q in enumerate(qs):
        np.testing.assert_array_equal(batch[i], kin.ee_positions(q))
    poses = kin.ee_poses(qs)
    assert poses.shape == (4, 4, 4)
    np.testing.assert_allclose(poses[:, :3, 3], batch, atol=1e-12)
    np.testing.assert_allclose(poses[:, 3], np.tile([0, 0, 0, 1.0], (4, 1)))
    assert kin.ee_positions(np.zeros((0, 6))).shape == (0, 3)


def test_tcp_is_offset_along_flange_z(kin):
    q = np.array(FK_VECTORS[3][0], float)
    flange = kin.ee_poses(q, frame="flange")
    np.testing.assert_allclose(kin.ee_positions(q), flange[:3, 3] + 0.145 * flange[:3, 2], atol=1e-12)
    no_tool = PiperKinematics(tcp_offset_m=0.0)
    np.testing.assert_allclose(no_tool.ee_positions(q), flange[:3, 3], atol=1e-12)


def test_link_positions_order(kin):
    q = np.array(FK_VECTORS[1][0], float)
    pts = kin.link_positions(q)
    assert pts.shape == (9, 3)
    np.testing.assert_array_equal(pts[0], 0.0)
    np.testing.assert_allclose(pts[1], [0, 0, 0.123], atol=1e-12)  # joint1 origin
    np.testing.assert_allclose(pts[7], kin.ee_positions(q, frame="flange"), atol=1e-12)
    np.testing.assert_allclose(pts[8], kin.ee_positions(q), atol=1e-12)
    # joint5 has a zero offset from joint4 in the URDF, so their origins coincide.
    assert np.linalg.norm(pts[4] - pts[5]) < 1e-9


def test_bad_input(kin):
    with pytest.raises(ValueError, match=r"\(6,\) or \(T, 6\)"):
        kin.ee_positions(np.zeros((3, 5)))
    with pytest.raises(ValueError, match="frame 1"):
        kin.ee_positions(np.array([[0.0] * 6, [0, np.nan, 0, 0, 0, 0]]))
    with pytest.raises(ValueError, match="frame"):
        kin.ee_positions(np.zeros(6), frame="wrist")
    with pytest.raises(ValueError):
        kin.link_positions(np.zeros((2, 6)))
    with pytest.raises(FileNotFoundError):
        PiperKinematics(urdf_path="/nonexistent/piper.urdf")


def test_model_file_and_limits(kin):
    assert DEFAULT_URDF_PATH.is_file()
    assert kin.model.nq == 8  # six arm joints + two finger slides
    np.testing.assert_allclose(kin.joint_limits_rad[0], [-2.618, 2.618])
    np.testing.assert_allclose(kin.joint_limits_rad[2], [-2.967, 0.0])


def test_ten_thousand_frames_fast(kin):
    qs = np.random.default_rng(0).uniform(-1, 1, (10_000, 6))
    kin.ee_positions(qs[:10])
    start = time.perf_counter()
    out = kin.ee_positions(qs)
    elapsed = time.perf_counter() - start
    assert out.shape == (10_000, 3)
    assert elapsed < 0.5, f"{elapsed:.3f} s for 10 000 frames"
