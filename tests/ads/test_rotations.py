"""Attitude math against independent constructions (property tests over random rotations)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ads import rotations as r


def axis_angle_matrix(axis, angle):
    """Rodrigues' formula, written independently of ads.rotations."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


seeds = st.integers(0, 2**32 - 1)


@given(seeds)
def test_rotmat_matches_rodrigues_and_sandwich(seed):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    angle = rng.uniform(-np.pi, np.pi)
    q = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis / np.linalg.norm(axis)])
    np.testing.assert_allclose(r.rotmat(q), axis_angle_matrix(axis, angle), atol=1e-12)
    v = rng.normal(size=3)
    sandwich = r.quat_mul(r.quat_mul(q, np.concatenate([[0.0], v])), r.quat_conj(q))[1:]
    np.testing.assert_allclose(r.rotate(q, v), sandwich, atol=1e-12)
    np.testing.assert_allclose(r.rotate_inverse(q, r.rotate(q, v)), v, atol=1e-12)
    np.testing.assert_allclose(r.dcm_bi(q) @ r.rotmat(q), np.eye(3), atol=1e-12)


def test_quat_mul_composes_rotations():
    rng = np.random.default_rng(3)
    p, q = r.random_quat(rng, 2)
    np.testing.assert_allclose(r.rotmat(r.quat_mul(p, q)), r.rotmat(p) @ r.rotmat(q), atol=1e-12)


def test_known_rotation_about_z():
    # 90 deg about z takes body x onto inertial y.
    q = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(r.rotate(q, [1.0, 0, 0]), [0, 1.0, 0], atol=1e-15)


@given(seeds)
def test_rotmat_roundtrip(seed):
    q = r.random_quat(np.random.default_rng(seed))
    np.testing.assert_allclose(r.quat_from_rotmat(r.rotmat(q)), r.quat_canonical(q), atol=1e-12)


def test_quat_from_rotmat_at_180_deg():
    for axis in np.eye(3):
        q = np.concatenate([[0.0], axis])
        assert r.attitude_error_angle(q, r.quat_from_rotmat(r.rotmat(q))) < 1e-12


@given(seeds, st.floats(1e-9, 3.0))
def test_rotvec_roundtrip(seed, angle):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    theta = angle * axis / np.linalg.norm(axis)
    np.testing.assert_allclose(r.rotvec_from_quat(r.quat_from_rotvec(theta)), theta, atol=1e-12)
    np.testing.assert_allclose(r.attitude_error_angle(np.array([1.0, 0, 0, 0]), r.quat_from_rotvec(theta)), angle, rtol=1e-9, atol=1e-12)


def test_small_angle_error_is_body_frame_and_consistent():
    rng = np.random.default_rng(5)
    q_est = r.random_quat(rng)
    dtheta = np.array([0.01, -0.02, 0.005])
    q_true = r.quat_mul(q_est, r.quat_from_rotvec(dtheta))
    np.testing.assert_allclose(r.small_angle_error(q_true, q_est), dtheta, atol=1e-12)
    # The small-angle quaternion agrees with the exponential map to second order.
    assert r.attitude_error_angle(r.quat_from_small_angle(dtheta), r.quat_from_rotvec(dtheta)) < 1e-5  # third order in |dtheta|


def test_broadcasting_over_runs():
    rng = np.random.default_rng(7)
    q = r.random_quat(rng, 5)
    v = rng.normal(size=(5, 3))
    expect = np.stack([r.rotate(q[k], v[k]) for k in range(5)])
    np.testing.assert_allclose(r.rotate(q, v), expect, atol=1e-14)
    assert r.rotmat(q).shape == (5, 3, 3)
    assert r.quat_from_rotmat(r.rotmat(q)).shape == (5, 4)


@given(seeds)
@settings(max_examples=50)
def test_triad_and_davenport_recover_attitude(seed):
    rng = np.random.default_rng(seed)
    q_ib = r.random_quat(rng)
    refs = rng.normal(size=(3, 3))
    refs /= np.linalg.norm(refs, axis=1, keepdims=True)
    if abs(np.dot(refs[0], refs[1])) > 0.99:
        return
    body = r.rotate_inverse(q_ib, refs)
    assert r.attitude_error_angle(q_ib, r.triad(body[0], body[1], refs[0], refs[1])) < 1e-7
    assert r.attitude_error_angle(q_ib, r.davenport_q(body, refs)) < 1e-7


def test_davenport_weights_favour_trusted_vector():
    rng = np.random.default_rng(11)
    q_ib = r.random_quat(rng)
    refs = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    body = r.rotate_inverse(q_ib, refs)
    body[1] = r.rotate(r.quat_from_rotvec([0.05, 0, 0.05]), body[1])  # corrupt the second
    q = r.davenport_q(body, refs, w=[1e6, 1.0])
    # With the first vector trusted, it is matched almost exactly.
    assert np.degrees(np.arccos(np.clip(r.rotate_inverse(q, refs[0]) @ body[0], -1, 1))) < 1e-3


def test_triad_rejects_parallel_vectors():
    with pytest.raises(ValueError, match="non-parallel"):
        r.triad([1.0, 0, 0], [2.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0])


def test_xyzw_roundtrip():
    q = np.array([0.1, 0.2, 0.3, 0.9])
    np.testing.assert_array_equal(r.from_xyzw(r.to_xyzw(q)), q)
    assert r.to_xyzw(q)[3] == 0.1
