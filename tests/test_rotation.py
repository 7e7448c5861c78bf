"""Attitude kernels (SPEC §1.7) against scipy.spatial.transform.Rotation and against each other."""

from __future__ import annotations

import inspect
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from insgps_cli import rotation as R

DEG = math.pi / 180.0
N = 500
_SCALAR_FIRST = "scalar_first" in inspect.signature(Rotation.as_quat).parameters


def _sp_quat_wxyz(rot):
    if _SCALAR_FIRST:
        return rot.as_quat(scalar_first=True)
    return rot.as_quat()[..., [3, 0, 1, 2]]


def _sp_from_wxyz(q):
    return Rotation.from_quat(np.asarray(q)[..., [1, 2, 3, 0]])


@pytest.fixture(scope="module")
def euler():
    rng = np.random.default_rng(1234)
    roll = rng.uniform(-math.pi, math.pi, N)
    pitch = rng.uniform(-math.pi / 2 + 1e-3, math.pi / 2 - 1e-3, N)
    yaw = rng.uniform(-math.pi, math.pi, N)
    return roll, pitch, yaw


@pytest.fixture(scope="module")
def quats():
    rng = np.random.default_rng(99)
    q = rng.normal(size=(N, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _same_quat(a, b, atol):
    """Equal up to the sign ambiguity q ~ -q."""
    a, b = np.atleast_2d(a), np.atleast_2d(b)
    sign = np.where(np.sum(a * b, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    np.testing.assert_allclose(a, sign * b, rtol=0, atol=atol)


# --- Euler / DCM / quaternion against scipy -------------------------------------------------------
def test_euler_to_dcm_vs_scipy(euler):
    roll, pitch, yaw = euler
    ref = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=-1)).as_matrix()
    np.testing.assert_allclose(R.euler_to_dcm(roll, pitch, yaw), ref, rtol=0, atol=1e-14)


def test_euler_to_dcm_is_rz_ry_rx():
    r, p, y = 0.3, -0.4, 2.5
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    np.testing.assert_allclose(R.euler_to_dcm(r, p, y), rz @ ry @ rx, atol=1e-15)
    # body x axis (nose) in NED: pitch up (p > 0) gives a negative down component
    nose = R.euler_to_dcm(0.0, 0.2, 0.0) @ np.array([1.0, 0, 0])
    assert nose[2] < 0


def test_euler_to_quat_vs_scipy(euler):
    roll, pitch, yaw = euler
    ref = _sp_quat_wxyz(Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=-1)))
    _same_quat(R.euler_to_quat(roll, pitch, yaw), ref, 1e-14)


def test_quat_to_dcm_vs_scipy(quats):
    np.testing.assert_allclose(R.quat_to_dcm(quats), _sp_from_wxyz(quats).as_matrix(), rtol=0, atol=1e-14)


def test_quat_to_dcm_is_rotation_and_sign_invariant(quats):
    c = R.quat_to_dcm(quats)
    np.testing.assert_allclose(np.einsum("nji,njk->nik", c, c), np.broadcast_to(np.eye(3), c.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(c), 1.0, atol=1e-14)
    np.testing.assert_allclose(R.quat_to_dcm(-quats), c, atol=0)


def test_quat_rotates_vectors_like_hamilton_sandwich(quats):
    rng = np.random.default_rng(4)
    x = rng.normal(size=(N, 3))
    xq = np.concatenate([np.zeros((N, 1)), x], axis=-1)
    rot = R.quat_multiply(R.quat_multiply(quats, xq), R.quat_conjugate(quats))
    np.testing.assert_allclose(rot[:, 0], 0.0, atol=1e-14)
    np.testing.assert_allclose(rot[:, 1:], np.einsum("nij,nj->ni", R.quat_to_dcm(quats), x), atol=1e-13)


def test_dcm_to_quat_vs_scipy(quats):
    q = R.dcm_to_quat(R.quat_to_dcm(quats))
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-15)
    _same_quat(q, quats, 1e-14)
    _same_quat(q, _sp_quat_wxyz(Rotation.from_matrix(R.quat_to_dcm(quats))), 1e-14)


@pytest.mark.parametrize("axis", [np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0]),
                                  np.array([1.0, 1.0, 0]) / math.sqrt(2), np.array([1.0, -2.0, 3.0]) / math.sqrt(14)])
@pytest.mark.parametrize("angle", [0.0, 1e-9, 0.5, math.pi / 2, math.pi - 1e-7, math.pi])
def test_dcm_to_quat_all_branches_near_180(axis, angle):
    rot = Rotation.from_rotvec(angle * axis)
    c = rot.as_matrix()
    q = R.dcm_to_quat(c)
    np.testing.assert_allclose(R.quat_to_dcm(q), c, atol=2e-15 * 8)
    _same_quat(q, _sp_quat_wxyz(rot), 1e-14)
    assert q[0] >= 0


def test_dcm_to_quat_uses_every_shepperd_branch():
    """Rotations by ~180° about x, y, z select the three non-trace branches; small ones the trace branch."""
    cases = {0: [0.1, 0.2, -0.1], 1: [math.pi - 1e-3, 0.01, 0.02], 2: [0.01, math.pi - 1e-3, -0.02],
             3: [0.02, -0.01, math.pi - 1e-3]}
    for branch, rv in cases.items():
        c = Rotation.from_rotvec(rv).as_matrix()
        cand = [np.trace(c), c[0, 0], c[1, 1], c[2, 2]]
        assert int(np.argmax(cand)) == branch
        _same_quat(R.dcm_to_quat(c), _sp_quat_wxyz(Rotation.from_rotvec(rv)), 1e-14)


def test_dcm_to_quat_batch_shape():
    c = np.broadcast_to(np.eye(3), (2, 5, 3, 3))
    q = R.dcm_to_quat(c)
    assert q.shape == (2, 5, 4)
    np.testing.assert_allclose(q[..., 0], 1.0)


def test_dcm_to_euler_round_trip(euler):
    roll, pitch, yaw = euler
    r2, p2, y2 = R.dcm_to_euler(R.euler_to_dcm(roll, pitch, yaw))
    np.testing.assert_allclose(r2, roll, atol=1e-12)
    np.testing.assert_allclose(p2, pitch, atol=1e-12)
    np.testing.assert_allclose(y2, yaw, atol=1e-12)
    r3, p3, y3 = R.quat_to_euler(R.euler_to_quat(roll, pitch, yaw))
    np.testing.assert_allclose(np.stack([r3, p3, y3]), np.stack([roll, pitch, yaw]), atol=1e-12)


def test_dcm_to_euler_vs_scipy(quats):
    r, p, y = R.quat_to_euler(quats)
    ref = _sp_from_wxyz(quats).as_euler("ZYX")
    np.testing.assert_allclose(y, ref[:, 0], atol=1e-10)
    np.testing.assert_allclose(p, ref[:, 1], atol=1e-10)
    np.testing.assert_allclose(r, ref[:, 2], atol=1e-10)


def test_spec_example_attitude_round_trips():
    e = np.array([17.2, -11.5, 57.3]) * DEG
    for back in (R.dcm_to_euler(R.euler_to_dcm(*e)), R.quat_to_euler(R.euler_to_quat(*e)),
                 R.dcm_to_euler(R.quat_to_dcm(R.dcm_to_quat(R.euler_to_dcm(*e))))):
        np.testing.assert_allclose(np.array(back) / DEG, [17.2, -11.5, 57.3], atol=1e-12)


@pytest.mark.parametrize("pitch", [math.pi / 2, -math.pi / 2])
@pytest.mark.parametrize("roll,yaw", [(0.0, 0.0), (0.0, 1.0), (0.4, -2.0), (-1.2, 3.0), (2.5, 0.3)])
def test_gimbal_lock(pitch, roll, yaw):
    c = R.euler_to_dcm(roll, pitch, yaw)
    r2, p2, y2 = R.dcm_to_euler(c)
    assert float(r2) == 0.0
    assert float(p2) == pytest.approx(pitch, abs=1e-7)
    assert -math.pi < float(y2) <= math.pi
    np.testing.assert_allclose(R.euler_to_dcm(r2, p2, y2), c, atol=1e-12)


def test_gimbal_lock_in_a_batch_leaves_regular_entries_alone():
    roll = np.array([0.3, 0.3, 0.3])
    pitch = np.array([math.pi / 2, 0.2, -math.pi / 2])
    yaw = np.array([1.0, 1.0, 1.0])
    c = R.euler_to_dcm(roll, pitch, yaw)
    r2, p2, y2 = R.dcm_to_euler(c)
    assert r2[0] == 0.0 and r2[2] == 0.0
    assert r2[1] == pytest.approx(0.3, abs=1e-14) and y2[1] == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_allclose(R.euler_to_dcm(r2, p2, y2), c, atol=1e-12)


# --- rotation vectors -----------------------------------------------------------------------------
def _rotvecs():
    rng = np.random.default_rng(77)
    axes = rng.normal(size=(N, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    ang = rng.uniform(0, math.pi, N)
    ang[:40] = np.geomspace(1e-15, 1e-3, 40)            # near zero (incl. below the 1e-12 switch)
    ang[40:80] = math.pi - np.geomspace(1e-12, 1e-3, 40)  # near pi
    return axes * ang[:, None]


def test_rotvec_to_quat_vs_scipy():
    rv = _rotvecs()
    q = R.rotvec_to_quat(rv)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-15)
    _same_quat(q, _sp_quat_wxyz(Rotation.from_rotvec(rv)), 1e-15 * 4)


def test_quat_to_rotvec_vs_scipy():
    rv = _rotvecs()
    back = R.quat_to_rotvec(R.rotvec_to_quat(rv))
    # angles < pi: the log is unique, so the rotation vector comes back
    np.testing.assert_allclose(back, rv, rtol=0, atol=1e-12)
    ref = Rotation.from_rotvec(rv).as_rotvec()
    np.testing.assert_allclose(back, ref, rtol=0, atol=1e-12)
    assert np.all(np.linalg.norm(back, axis=-1) <= math.pi + 1e-12)


def test_quat_to_rotvec_tiny_angle_is_linear():
    for a in (1e-13, 1e-10, 1e-7):
        rv = np.array([a, -2 * a, 0.5 * a])
        np.testing.assert_allclose(R.quat_to_rotvec(R.rotvec_to_quat(rv)), rv, rtol=1e-9, atol=0)
    np.testing.assert_array_equal(R.quat_to_rotvec(np.array([1.0, 0, 0, 0])), [0.0, 0.0, 0.0])


def test_quat_to_rotvec_at_exactly_pi_and_of_negated_quat():
    q = np.array([0.0, 0.0, 1.0, 0.0])  # 180 deg about y
    rv = R.quat_to_rotvec(q)
    assert np.linalg.norm(rv) == pytest.approx(math.pi, abs=1e-15)
    np.testing.assert_allclose(R.rotvec_to_dcm(rv), R.quat_to_dcm(q), atol=1e-15)
    # -q is the same rotation: same (short) rotation vector
    q2 = R.rotvec_to_quat(np.array([0.1, -0.3, 0.2]))
    np.testing.assert_allclose(R.quat_to_rotvec(-q2), [0.1, -0.3, 0.2], atol=1e-15)


def test_rotvec_to_dcm_vs_scipy_and_rodrigues():
    rv = _rotvecs()
    c = R.rotvec_to_dcm(rv)
    np.testing.assert_allclose(c, Rotation.from_rotvec(rv).as_matrix(), rtol=0, atol=1e-14)
    th = rv[200]
    a = np.linalg.norm(th)
    k = R.skew(th)
    rod = np.eye(3) + math.sin(a) / a * k + (1 - math.cos(a)) / a ** 2 * k @ k
    np.testing.assert_allclose(c[200], rod, atol=1e-14)
    np.testing.assert_allclose(R.dcm_to_rotvec(c[80:]), rv[80:], atol=1e-12)


# --- products and conversions ---------------------------------------------------------------------
def test_quat_multiply_dcm_homomorphism_and_scipy(quats):
    p, q = quats, np.roll(quats, 7, axis=0)
    pq = R.quat_multiply(p, q)
    np.testing.assert_allclose(R.quat_to_dcm(pq), R.quat_to_dcm(p) @ R.quat_to_dcm(q), atol=1e-14)
    ref = _sp_quat_wxyz(_sp_from_wxyz(p) * _sp_from_wxyz(q))
    _same_quat(pq, ref, 1e-14)
    # Hamilton: i j = k (not -k)
    i, j = np.array([0.0, 1, 0, 0]), np.array([0.0, 0, 1, 0])
    np.testing.assert_array_equal(R.quat_multiply(i, j), [0.0, 0.0, 0.0, 1.0])


def test_quat_conjugate_is_inverse(quats):
    e = R.quat_multiply(quats, R.quat_conjugate(quats))
    np.testing.assert_allclose(e, np.broadcast_to([1.0, 0, 0, 0], e.shape), atol=1e-15)


def test_quat_canonical_and_normalize():
    q = np.array([[-0.5, 0.5, 0.5, 0.5], [0.5, -0.5, 0.5, 0.5]])
    np.testing.assert_array_equal(R.quat_canonical(q), [[0.5, -0.5, -0.5, -0.5], [0.5, -0.5, 0.5, 0.5]])
    np.testing.assert_allclose(np.linalg.norm(R.quat_normalize(3.0 * q), axis=-1), 1.0, atol=1e-16)


def test_xyzw_conversion_vs_scipy(quats):
    np.testing.assert_allclose(Rotation.from_quat(R.quat_to_xyzw(quats)).as_matrix(), R.quat_to_dcm(quats),
                               atol=1e-14)
    np.testing.assert_array_equal(R.quat_from_xyzw(R.quat_to_xyzw(quats)), quats)
    np.testing.assert_array_equal(R.quat_to_xyzw(np.array([1.0, 2.0, 3.0, 4.0])), [2.0, 3.0, 4.0, 1.0])
    np.testing.assert_array_equal(R.quat_from_xyzw(np.array([2.0, 3.0, 4.0, 1.0])), [1.0, 2.0, 3.0, 4.0])
    _same_quat(R.quat_from_xyzw(_sp_from_wxyz(quats).as_quat()), quats, 1e-15)


def test_skew_is_cross_product():
    rng = np.random.default_rng(2)
    u, w = rng.normal(size=(N, 3)), rng.normal(size=(N, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R.skew(u), w), np.cross(u, w), atol=1e-14)
    np.testing.assert_allclose(R.skew(u[0]) + R.skew(u[0]).T, 0.0, atol=0)


def test_wrap_angle_range():
    a = np.array([-3 * math.pi, -math.pi, -math.pi + 1e-12, 0.0, math.pi, 3 * math.pi, 7.0, -7.0, 100.0])
    w = R.wrap_angle(a)
    assert np.all(w > -math.pi) and np.all(w <= math.pi)
    assert R.wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert R.wrap_angle(math.pi) == pytest.approx(math.pi)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-13)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-13)
    assert R.wrap_angle(7.0) == pytest.approx(7.0 - 2 * math.pi, abs=1e-15)
    assert R.wrap_angle(0.25) == 0.25


# --- error angles ---------------------------------------------------------------------------------
def test_attitude_error_phi_recovers_known_phi(quats):
    rng = np.random.default_rng(8)
    phi = rng.normal(0, 1e-3, (N, 3))
    phi[:5] = rng.normal(0, 0.5, (5, 3))  # not just small angles: phi = -Log(C_est C_true^T) exactly
    c_true = R.quat_to_dcm(quats)
    c_est = R.rotvec_to_dcm(-phi) @ c_true
    q_est = R.dcm_to_quat(c_est)
    np.testing.assert_allclose(R.attitude_error_phi(q_est, quats), phi, atol=1e-13)
    # sign convention: the estimate rotated by -phi about NED, so a positive phi_D means the estimate's yaw is low
    q_true = R.euler_to_quat(0.0, 0.0, 0.5)
    q_est = R.euler_to_quat(0.0, 0.0, 0.5 - 1e-4)
    np.testing.assert_allclose(R.attitude_error_phi(q_est, q_true), [0.0, 0.0, 1e-4], atol=1e-15)


def test_phi_to_euler_error_matrix_by_finite_differences():
    rng = np.random.default_rng(21)
    for _ in range(20):
        roll, pitch, yaw = rng.uniform(-3, 3), rng.uniform(-1.3, 1.3), rng.uniform(-3, 3)
        c_true = R.euler_to_dcm(roll, pitch, yaw)
        m = R.phi_to_euler_error_matrix(pitch, yaw)
        for k in range(3):
            phi = np.zeros(3)
            phi[k] = 1e-6
            ep = np.array(R.dcm_to_euler(R.rotvec_to_dcm(-phi) @ c_true))
            em = np.array(R.dcm_to_euler(R.rotvec_to_dcm(phi) @ c_true))
            d = R.wrap_angle(ep - em) / (2e-6)   # d(euler_est - euler_true)/d phi_k
            np.testing.assert_allclose(d, m[:, k], atol=1e-6 * max(1.0, 1 / math.cos(pitch) ** 2))


def test_phi_to_euler_level_flight_formulas():
    psi = 0.7
    m = R.phi_to_euler_error_matrix(0.0, psi)
    phi = np.array([1e-3, -2e-3, 5e-4])
    d = m @ phi
    assert d[0] == pytest.approx(-(math.cos(psi) * phi[0] + math.sin(psi) * phi[1]), abs=1e-18)
    assert d[1] == pytest.approx(math.sin(psi) * phi[0] - math.cos(psi) * phi[1], abs=1e-18)
    assert d[2] == pytest.approx(-phi[2], abs=1e-18)
    assert R.phi_to_euler_error_matrix(np.zeros(4), np.zeros(4)).shape == (4, 3, 3)


# --- scalar helpers -------------------------------------------------------------------------------
def test_scalar_helpers_equal_array_versions(quats):
    rng = np.random.default_rng(31)
    p, q = quats[:100], quats[100:200]
    for a, b in zip(p, q):
        np.testing.assert_allclose(R.quat_mul_s(*a.tolist(), *b.tolist()), R.quat_multiply(a, b), atol=1e-16)
        np.testing.assert_allclose(R.quat_to_dcm_s(*a.tolist()), R.quat_to_dcm(a).ravel(), atol=1e-16)
    rv = np.concatenate([_rotvecs()[:100], rng.normal(0, 1e-13, (5, 3)), np.zeros((1, 3))])
    for th in rv:
        qs = R.rotvec_to_quat_s(*th.tolist())
        np.testing.assert_allclose(qs, R.rotvec_to_quat(th), atol=1e-16)
        assert math.isclose(sum(x * x for x in qs), 1.0, abs_tol=1e-15)
