"""A full inertia tensor (products of inertia) through the chain: Euler's equation and F33 of the
filter equations, the truth simulator, the gravity-gradient torque.

Two independent checks: finite differences of the nonlinear model, and a *rotated diagonal
body* -- the same rigid body described in body axes turned by a fixed rotation C from its
principal axes (``J' = C J C^T``, ``v' = C v``) must move the same way, seen in either frame.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ads import rotations as r
from ads.config import SpacecraftSpec, check_inertia
from ads.filters import equations as eq
from ads.models.disturbance import gravity_gradient_B
from ads.sim.scenarios import get_scenario
from ads.sim.truth import _Engine, simulate

J_PRINCIPAL = np.array([0.0417, 0.0406, 0.0067])     # a 3U: long axis z
seeds = st.integers(0, 2**32 - 1)


def rotation(rng):
    q = rng.normal(size=4)
    return r.rotmat(q / np.linalg.norm(q))


def central_diff(f, x, eps):
    cols = []
    for j in range(x.size):
        e = np.zeros(x.size)
        e[j] = eps
        cols.append((f(x + e) - f(x - e)) / (2 * eps))
    return np.stack(cols, axis=-1)


@given(seeds)
@settings(max_examples=30, deadline=None)
def test_f33_full_tensor_is_the_jacobian_of_euler_equation(seed):
    rng = np.random.default_rng(seed)
    C = rotation(rng)
    J = C @ np.diag(J_PRINCIPAL * rng.uniform(0.7, 1.3, 3)) @ C.T
    w = rng.normal(size=3) * 0.3
    tau = rng.normal(size=3) * 1e-6
    fd = central_diff(lambda x: eq.euler_rhs(x, J, tau), w, 1e-6)
    np.testing.assert_allclose(eq.f33(w, J), fd, atol=1e-8)


@given(seeds)
@settings(max_examples=30, deadline=None)
def test_euler_equation_of_a_rotated_diagonal_body(seed):
    rng = np.random.default_rng(seed)
    C = rotation(rng)
    Jd = J_PRINCIPAL * rng.uniform(0.7, 1.3, 3)
    Jr = C @ np.diag(Jd) @ C.T
    w = rng.normal(size=3) * 0.3
    tau = rng.normal(size=3) * 1e-6
    np.testing.assert_allclose(eq.euler_rhs(C @ w, Jr, C @ tau), C @ eq.euler_rhs(w, Jd, tau),
                               rtol=1e-10, atol=1e-15)
    np.testing.assert_allclose(eq.f33(C @ w, Jr), C @ eq.f33(w, Jd) @ C.T, atol=1e-12)
    np.testing.assert_allclose(eq.euler_rk4(C @ w, 0.1, Jr, C @ tau),
                               C @ eq.euler_rk4(w, 0.1, Jd, tau), rtol=1e-10, atol=1e-15)


@given(seeds)
@settings(max_examples=30, deadline=None)
def test_gravity_gradient_of_a_rotated_diagonal_body(seed):
    rng = np.random.default_rng(seed)
    C = rotation(rng)
    r_hat = rng.normal(size=3)
    r_hat /= np.linalg.norm(r_hat)
    Jr = C @ np.diag(J_PRINCIPAL) @ C.T
    a = gravity_gradient_B(C @ r_hat, 6.8e6, Jr)
    b = C @ gravity_gradient_B(r_hat, 6.8e6, J_PRINCIPAL)
    np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-22)
    # and against the cross product written out with the full tensor
    np.testing.assert_allclose(a, 3 * 3.986004418e14 / 6.8e6 ** 3 * np.cross(C @ r_hat, Jr @ (C @ r_hat)),
                               rtol=1e-12)


def test_truth_simulator_moves_a_rotated_diagonal_body_the_same_way():
    """The same torque-free motion from the same initial state, integrated in principal axes
    (the diagonal path) and in turned axes (the full-tensor path): omega' = C omega and
    R(q') = R(q) C^T at every step."""
    rng = np.random.default_rng(4)
    C = rotation(rng)
    Jr = C @ np.diag(J_PRINCIPAL) @ C.T
    base = dict(duration_s=120.0, disturbance="none", field="dipole")
    e1 = _Engine(get_scenario("orbit", spacecraft=SpacecraftSpec(tuple(J_PRINCIPAL)), **base), [1])
    e2 = _Engine(get_scenario("orbit", spacecraft=SpacecraftSpec(tuple(map(tuple, Jr))), **base),
                 [1])
    assert e2._J_full is not None and e1._J_full is None
    q0 = np.array([0.3, -0.5, 0.6, 0.4])
    q0 /= np.linalg.norm(q0)
    w0 = np.radians([3.0, -2.0, 4.0])          # tumbling: the products of inertia matter
    e1.y = np.r_[q0, w0][:, None].copy()
    q2 = r.quat_from_rotmat(r.rotmat(q0) @ C.T)
    np.testing.assert_allclose(r.rotmat(q2), r.rotmat(q0) @ C.T, atol=1e-12)
    e2.y = np.r_[q2, C @ w0][:, None].copy()
    c1, c2 = e1.chunk(2400), e2.chunk(2400)
    w1, w2 = c1["omega_B"][0], c2["omega_B"][0]
    np.testing.assert_allclose(w2, w1 @ C.T, atol=1e-10)
    R1 = r.rotmat(c1["q_ib"][0])
    Rr = r.rotmat(c2["q_ib"][0])
    np.testing.assert_allclose(Rr, R1 @ C.T, atol=1e-9)


def test_truth_simulator_conserves_momentum_and_energy_with_products_of_inertia():
    rng = np.random.default_rng(9)
    C = rotation(rng)
    Jr = C @ np.diag(J_PRINCIPAL) @ C.T
    sim = simulate(get_scenario("orbit", duration_s=300.0, disturbance="none", field="dipole",
                                omega0_deg_s=5.0, spacecraft=SpacecraftSpec(tuple(map(tuple, Jr)))),
                   seed=3, keep_heads=False)
    w = sim.omega_B
    H_I = np.einsum("kij,kj->ki", r.rotmat(sim.q_ib), w @ Jr.T)
    E = 0.5 * np.einsum("ki,ij,kj->k", w, Jr, w)
    assert np.max(np.linalg.norm(H_I - H_I[0], axis=1)) / np.linalg.norm(H_I[0]) < 1e-9
    assert np.max(np.abs(E - E[0])) / E[0] < 1e-9
    # and the motion is not that of the diagonal of Jr (the products of inertia act)
    sim_d = simulate(get_scenario("orbit", duration_s=300.0, disturbance="none", field="dipole",
                                  omega0_deg_s=5.0, spacecraft=SpacecraftSpec(tuple(np.diag(Jr)))),
                     seed=3, keep_heads=False)
    assert np.max(np.abs(sim_d.omega_B - w)) > 1e-3


@pytest.mark.parametrize("J, why", [
    ([[0.01, 0.001, 0], [0.002, 0.01, 0], [0, 0, 0.01]], r"not symmetric: J\[0\]\[1\]"),
    ([[0.01, 0.02, 0], [0.02, 0.01, 0], [0, 0, 0.01]], "not positive definite"),
    ([0.001, 0.001, 0.003], "triangle inequality"),
    ([[0.01, 0], [0, 0.01]], "3 principal moments or a 3x3"),
])
def test_check_inertia_names_what_is_wrong(J, why):
    with pytest.raises(ValueError, match=why):
        check_inertia(J)


def test_a_rotated_tensor_of_a_real_body_passes_the_checks():
    rng = np.random.default_rng(2)
    C = rotation(rng)
    J = check_inertia(C @ np.diag(J_PRINCIPAL) @ C.T)
    np.testing.assert_allclose(np.linalg.eigvalsh(J), np.sort(J_PRINCIPAL), rtol=1e-12)
