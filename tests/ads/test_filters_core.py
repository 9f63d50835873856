"""The one filter core against the oracle equations, its two backends against each other, tuning
that takes effect at run time, no allocation in the compiled step, and hostile samples.

The oracle is :mod:`ads.filters.equations` (broadcasting numpy, itself tested against finite
differences in test_filters_equations.py). Each step of the core is compared with the oracle's
formulas applied to the state the core started from.
"""

import math
import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from ads import rotations as r
from ads.config import DEG, SNUSAT1, SpacecraftSpec, suite
from ads.filters import FILTER_KINDS, FilterTuning, Outcome, make_filter
from ads.filters import backend as fb
from ads.filters import equations as eq
from ads.filters.layout import I_N, M_P, MATS, ROW, STATE

BACKENDS = list(fb.available())
RATES = dict(gyro=10, mag=1, sun=1)


def packed_P(f):
    n = int(f._XI[I_N])
    return np.array(f._M[M_P][:n, :n])


def xs(f, field):
    return np.array(f._X[STATE.slice(field)], dtype=float)


def started(kind, backend, consider, rng, dyn_rate=None, spacecraft=SNUSAT1):
    """A filter initialised at a random attitude, with a random (consistent) covariance built
    by a few steps of real measurements."""
    tu = FilterTuning.from_suite(suite("default", **RATES), consider_mag_bias=consider)
    f = make_filter(kind, tu, spacecraft=spacecraft, backend=backend)
    q0 = r.random_quat(rng)
    g = rng.normal(size=3) * 0.02
    f.propagate(0.0, g)
    f.initialize(0.0, q0, bias_B=rng.normal(size=3) * 1e-4,
                 omega_B=dyn_rate if dyn_rate is not None else None)
    mag_I = rng.normal(size=3) * 2e-5
    sun_I = r.quat_normalize(rng.normal(size=4))[1:]
    sun_I = sun_I / np.linalg.norm(sun_I)
    for k in range(1, 6):
        t = 0.1 * k
        f.propagate(t, g + rng.normal(size=3) * 1e-4)
        f.update_mag(t, r.rotate_inverse(f.q_ib, mag_I) * (1 + 1e-3 * rng.normal()), mag_I)
        f.update_sun(t, r.rotate_inverse(f.q_ib, sun_I), sun_I)
    return f, g, mag_I, sun_I


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("consider", [False, True], ids=["plain", "consider"])
@pytest.mark.parametrize("seed", range(3))
def test_gyro_driven_propagation_is_the_oracle(backend, consider, seed):
    rng = np.random.default_rng(seed)
    f, g, *_ = started("conventional", backend, consider, rng)
    q, b, t0, gp = xs(f, "q_ib"), xs(f, "bias_B"), f.t_s, xs(f, "g_last")
    P = packed_P(f)
    n_est = 6
    g1 = g + rng.normal(size=3) * 0.01
    dt = 0.1
    assert f.propagate(t0 + dt, g1) is Outcome.PROPAGATED
    w_mid = 0.5 * (gp + g1) - b
    tu = f.tuning
    Phi = eq.transition_conventional(w_mid, dt)
    Q = eq.process_noise_conventional(dt, tu.gyro_arw_rad_sqrt_s ** 2, tu.gyro_rrw_rad_s_sqrt_s ** 2)
    want = (eq.consider_propagate(P, Phi, Q) if consider
            else eq.symmetrize(Phi @ P @ Phi.T + Q))
    assert P.shape == (9, 9) if consider else (6, 6)
    np.testing.assert_allclose(packed_P(f), want, rtol=1e-12, atol=1e-24)
    np.testing.assert_allclose(f.q_ib, eq.propagate_quat(q, w_mid, dt), atol=1e-15)
    np.testing.assert_allclose(f.omega_B, g1 - b, atol=1e-15)
    assert f.n == n_est


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("consider", [False, True], ids=["plain", "consider"])
@pytest.mark.parametrize("full_inertia", [False, True], ids=["principal", "products"])
@pytest.mark.parametrize("seed", range(3))
def test_dynamics_step_with_eq7_update_is_the_oracle(backend, consider, full_inertia, seed):
    """Euler RK4 (full inertia tensor), Phi/Qd of eq. (11), the eq.-(7) update (Joseph form,
    Schmidt gain with the consider block), the error-state reset: each against the oracle."""
    rng = np.random.default_rng(10 + seed)
    sc = SNUSAT1
    if full_inertia:
        R = r.rotmat(r.random_quat(rng))
        sc = SpacecraftSpec(J_kg_m2=tuple(map(tuple, R @ np.diag([0.003, 0.007, 0.008]) @ R.T)))
    w0 = rng.normal(size=3) * (0.05 if seed else 1e-5)     # seed 0: the small-angle series
    f, g, *_ = started("dynamics", backend, consider, rng, dyn_rate=w0, spacecraft=sc)
    q, b, w = xs(f, "q_ib"), xs(f, "bias_B"), xs(f, "omega_dy_B")
    P = packed_P(f)
    n = 9
    dt = 0.1
    g1 = w + b + rng.normal(size=3) * 1e-4          # a gyro sample close to the model
    tu = f.tuning
    J = sc.J
    assert f.propagate(f.t_s + dt, g1) is Outcome.FUSED
    w1 = eq.euler_rk4(w, dt, J)
    w_mid = 0.5 * (w + w1)
    Phi = eq.transition_dynamics(w_mid, dt, J)
    Q = eq.process_noise_dynamics(dt, tu.gyro_rrw_rad_s_sqrt_s ** 2, tu.q_dy_rad2_s3)
    Pp = eq.consider_propagate(P, Phi, Q) if consider else eq.symmetrize(Phi @ P @ Phi.T + Q)
    y = g1 - b - w1
    Rm = tu.gyro_dyn_sigma_rad_s ** 2 * np.eye(3)
    if consider:
        Ha = eq.augment_jacobian(eq.H_GYRO_DYN)
        K, S = eq.consider_gain(Pp, Ha, Rm, n)
        P_want = eq.joseph(Pp, K, Ha, Rm)
    else:
        K, S = eq.kalman_gain(Pp, eq.H_GYRO_DYN, Rm)
        P_want = eq.joseph(Pp, K, eq.H_GYRO_DYN, Rm)
    dx = K @ y
    assert f.estimate().nis == pytest.approx(float(eq.nis(y, S)), rel=1e-9)
    np.testing.assert_allclose(packed_P(f), P_want, rtol=1e-9, atol=1e-22)
    q_prop = eq.propagate_quat(q, w_mid, dt)
    np.testing.assert_allclose(f.q_ib, eq.reset_attitude(q_prop, dx[:3]), atol=1e-14)
    np.testing.assert_allclose(f.bias_B, b + dx[3:6], atol=1e-16)
    np.testing.assert_allclose(f.omega_dy_B, w1 - dx[6:9], atol=1e-15)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("consider", [False, True], ids=["plain", "consider"])
@pytest.mark.parametrize("seed", range(3))
def test_vector_updates_are_the_oracle(backend, consider, seed):
    rng = np.random.default_rng(20 + seed)
    f, g, mag_I, sun_I = started("conventional", backend, consider, rng)
    tu = f.tuning
    for kind in ("mag", "sun"):
        q, b = xs(f, "q_ib"), xs(f, "bias_B")
        P = packed_P(f)
        ref = mag_I if kind == "mag" else sun_I
        # a measurement 0.1 deg off the prediction (no iterated update)
        d = r.quat_from_rotvec(rng.normal(size=3) * 0.1 * DEG / math.sqrt(3))
        meas = r.rotate(d, r.rotate_inverse(q, ref)) * (1.3 if kind == "mag" else 1.0)
        nb = float(np.linalg.norm(meas))
        out = f.update_mag(f.t_s, meas, ref) if kind == "mag" else f.update_sun(f.t_s, meas, ref)
        assert out is Outcome.FUSED
        pred = eq.vector_predict(q, ref)
        y = eq.vector_residual(meas / nb, pred)
        H = eq.vector_jacobian(pred, 6)
        sigma = tu.mag_sigma_T / nb if kind == "mag" else tu.sun_sigma_rad
        Rm = sigma ** 2 * np.eye(3)
        if consider:
            Ha = eq.augment_jacobian(H, eq.mag_bias_jacobian(pred, nb) if kind == "mag" else None)
            K, S = eq.consider_gain(P, Ha, Rm, 6)
            P_want = eq.joseph(P, K, Ha, Rm)
        else:
            K, S = eq.kalman_gain(P, H, Rm)
            P_want = eq.joseph(P, K, H, Rm)
        dx = K @ y
        assert f.estimate().nis == pytest.approx(float(eq.nis(y, S)), rel=1e-9)
        np.testing.assert_allclose(packed_P(f), P_want, rtol=1e-9, atol=1e-24)
        np.testing.assert_allclose(f.q_ib, eq.reset_attitude(q, dx[:3]), atol=1e-14)
        np.testing.assert_allclose(f.bias_B, b + dx[3:6], atol=1e-16)
        if consider:
            assert np.all(dx[6:] == 0.0)        # the consider states are never estimated


def test_the_hybrid_switch_is_the_oracle_augmentation():
    rng = np.random.default_rng(5)
    f, g, *_ = started("hybrid", "numpy", True, rng)
    from ads.filters import core

    P6 = packed_P(f)                        # [att, bias, magb]
    core.enter_dynamics(f._X, f._XI, f._M, f._PV, False, 0.0, 0.0, 0.0)
    P9 = packed_P(f)                        # [att, bias, domega, magb]
    est = eq.augment_dynamics(P6[:6, :6], f.tuning.gyro_dyn_sigma_rad_s ** 2)
    np.testing.assert_array_equal(P9[:9, :9], est)
    np.testing.assert_array_equal(P9[:9, 9:], eq.augment_cross_dynamics(P6[:6, 6:]))
    np.testing.assert_array_equal(P9[9:, 9:], P6[6:, 6:])


@pytest.fixture(scope="module")
def sim():
    from ads.sim.scenarios import get_scenario
    from ads.sim.truth import simulate_batch

    return simulate_batch(get_scenario("paper-1000s", duration_s=400.0, sun_lost_after_s=250.0),
                          [3, 4])


def assert_backends_agree(name, tu, sim):
    """Run 0 of ``sim`` through filter ``name`` on both backends, sample by sample: the same
    counters, attitude to 1e-8 deg, bias to 1e-12, P to 1e-6 relative. Returns the compiled
    run's final P and its counters."""
    from ads.study.batched import run_single

    out = {}
    for be in ("compiled", "numpy"):
        q, w, b, s, f = run_single(name, tu, sim, 0, backend=be)
        out[be] = (q, b, f.counters, f.covariance())
    (qa, ba, ca, Pa), (qb, bb, cb, Pb) = out["compiled"], out["numpy"]
    assert ca == cb
    ok = np.isfinite(qa[:, 0])
    assert np.degrees(r.attitude_error_angle(qa[ok], qb[ok])).max() < 1e-8
    np.testing.assert_allclose(ba[ok], bb[ok], atol=1e-12)
    np.testing.assert_allclose(Pa, Pb, rtol=1e-6, atol=1e-22)
    return Pa, ca


@pytest.mark.skipif("compiled" not in BACKENDS, reason="numba not installed (pip install -e '.[fast]')")
@pytest.mark.parametrize("consider", [False, True], ids=["plain", "consider"])
@pytest.mark.parametrize("name", list(FILTER_KINDS))
def test_compiled_and_numpy_backends_agree_over_a_run(sim, name, consider):
    tu = FilterTuning.from_suite(suite("default", **RATES), consider_mag_bias=consider)
    Pa, _ = assert_backends_agree(name, tu, sim)
    assert np.any(Pa[:9, 9:12] != 0.0) == consider


@pytest.mark.skipif("compiled" not in BACKENDS, reason="numba not installed (pip install -e '.[fast]')")
@pytest.mark.parametrize("name", ["dynamics", "hybrid"])
def test_the_backends_agree_on_the_gyro_update_of_a_stuck_axis(sim, name):
    """An axis frozen in eclipse leaves eq. (7) with two rows (the numpy path's 2 x 2 gain,
    not its unrolled 3 x 3 one): both backends fuse the same samples to the same numbers."""
    import copy

    s2 = copy.copy(sim)
    g = np.array(sim.gyro_B)
    g[0, 2700:3300, 1] = g[0, 2700, 1]
    s2.gyro_B = g
    _, counters = assert_backends_agree(name, FilterTuning.from_suite(suite("default", **RATES)), s2)
    assert counters["stuck_events"] >= 1 and counters["fused"] > 0


@pytest.mark.parametrize("backend", BACKENDS)
def test_tuning_changed_at_run_time_is_the_tuning_of_the_next_step(sim, backend):
    """After ``retune`` the filter computes exactly what a filter built with the new tuning
    computes from the same state (1e-12), for Q_dy, the noise levels and the gate, in the
    dynamics mode and across the hybrid's switch; and it differs from the old tuning's."""
    from ads.study.batched import sim_inputs

    base = FilterTuning.from_suite(suite("default", **RATES), consider_mag_bias=True)
    new = replace(base, q_dy_rad2_s3=1e-6, gyro_dyn_sigma_rad_s=3 * base.gyro_dyn_sigma_rad_s,
                  mag_sigma_T=2 * base.mag_sigma_T, sun_sigma_rad=0.5 * base.sun_sigma_rad,
                  gate_prob=0.99)
    be = fb.get(backend)
    t, has, G, TAU, MB, MI, SB, SI, SV = (np.asarray(a) for a in sim_inputs(sim, be))
    split = 2300                               # 20 s before the sun is lost at 250 s
    rows = {}
    for label in ("retuned", "built", "old"):
        f = make_filter("hybrid", base, backend=backend)
        f.run_log(t[:split], has[:split], G[0, :split], TAU[0, :split], MB[0, :split],
                  MI[0, :split], SB[0, :split], SI[0, :split], SV[0, :split])
        if label == "retuned":
            f.retune(new)
        elif label == "built":
            g = make_filter("hybrid", new, backend=backend)
            for attr in ("_X", "_XI"):
                getattr(g, attr)[:] = getattr(f, attr)[:] if backend == "numpy" else getattr(f, attr)
            for i in range(len(MATS.fields)):
                g._M[i][...] = f._M[i]
            f = g
        rows[label] = f.run_log(t[split:], has[split:], G[0, split:], TAU[0, split:],
                                MB[0, split:], MI[0, split:], SB[0, split:], SI[0, split:],
                                SV[0, split:])
    np.testing.assert_allclose(rows["retuned"], rows["built"], rtol=1e-12, atol=1e-15)
    d = np.degrees(r.attitude_error_angle(rows["retuned"][:, ROW.slice("q_ib")],
                                          rows["old"][:, ROW.slice("q_ib")]))
    assert d.max() > 1e-3          # the new tuning does change the estimates
    assert {0.0, 2.0} <= set(rows["retuned"][:, ROW.offset("mode")]) | {0.0}


@pytest.mark.parametrize("backend", BACKENDS)
def test_adaptation_switched_off_at_run_time_gives_back_the_configured_levels(sim, backend):
    """``adaptive`` off by ``retune`` (the parameter ADS_ADAPTIVE): the noise levels in use are
    the configured ones from the next step on, and the filter computes what a filter built
    without adaptation computes from the same state and covariance; switched on again it starts
    afresh, pessimistic (the bound) until it has measured."""
    from ads.study.batched import sim_inputs

    base = FilterTuning.from_suite(suite("default", **RATES), consider_mag_bias=True)
    on = replace(base, adaptive=True, sun_sigma_rad=base.sun_sigma_rad / 3)
    be = fb.get(backend)
    t, has, G, TAU, MB, MI, SB, SI, SV = (np.asarray(a) for a in sim_inputs(sim, be))
    split = 1500
    args = lambda a, b: (t[a:b], has[a:b], G[0, a:b], TAU[0, a:b], MB[0, a:b], MI[0, a:b],
                         SB[0, a:b], SI[0, a:b], SV[0, a:b])
    f = make_filter("hybrid", on, backend=backend)
    f.run_log(*args(0, split))
    assert f.noise_scale[0] > 2.0                      # the sun's specs / 3, measured
    g = make_filter("hybrid", base, backend=backend)   # same state, no adaptation
    for attr in ("_X", "_XI"):
        getattr(g, attr)[:] = getattr(f, attr)[:] if backend == "numpy" else getattr(f, attr)
    for i in range(len(MATS.fields)):
        g._M[i][...] = f._M[i]
    for field in ("noise_var", "qdy_var", "rrw_var"):
        g._X[STATE.slice(field)] = [1.0] * STATE.width(field)
    f.retune(replace(on, adaptive=False, sun_sigma_rad=base.sun_sigma_rad))
    assert np.all(f.noise_scale == 1.0) and f.rrw_scale == 1.0 and f.qdy_scale == 1.0
    np.testing.assert_allclose(f.run_log(*args(split, split + 400)),
                               g.run_log(*args(split, split + 400)), rtol=1e-12, atol=1e-15)
    f.retune(on)
    assert np.all(f.noise_scale == 10.0)               # sqrt of the bound: nothing measured


@pytest.mark.skipif("compiled" not in BACKENDS, reason="numba not installed")
def test_the_compiled_step_allocates_nothing(tmp_path):
    """Numba's runtime counts its heap allocations (NUMBA_NRT_STATS=1, in a subprocess: the
    statistics must be on before Numba starts). A whole log goes through one compiled call; a
    call of 20 rows and one of 2000 allocate the same (the wrappers of the call's array
    arguments): nothing per step, in every kind and mode."""
    code = r"""
import numpy as np
from numba.core.runtime import rtsys
from ads.filters import FilterTuning, make_filter
from ads.filters.core import HAS_GYRO, HAS_MAG, HAS_SUN
from ads.config import suite
from ads.filters.exercise import _sky

def log(k0, k1):
    t = 0.1 * np.arange(k0, k1)
    sky = [_sky(x) for x in t]
    sun = (np.arange(k0, k1) % 400) < 250
    has = np.full(t.size, HAS_GYRO | HAS_MAG | HAS_SUN, dtype=np.int64)
    sB = np.array([s[3] for s in sky]); sB[~sun] = np.nan
    return (t, has, np.tile([0.002, 0.001, -0.001], (t.size, 1)), np.zeros((t.size, 3)),
            np.array([s[4] for s in sky]), np.array([s[2] for s in sky]), sB,
            np.array([s[1] for s in sky]), sun.astype(float))

for kind in ("conventional", "dynamics", "hybrid", "fused", "bias-aided"):
    for consider in (False, True):
        f = make_filter(kind, FilterTuning.from_suite(suite("default", gyro=10, mag=10, sun=10),
                        consider_mag_bias=consider), backend="compiled")
        f.run_log(*log(0, 50))
        short, long_ = log(50, 70), log(70, 2070)
        a = rtsys.get_allocation_stats()
        f.run_log(*short)
        b = rtsys.get_allocation_stats()
        f.run_log(*long_)
        c = rtsys.get_allocation_stats()
        print(kind, consider, b.alloc - a.alloc, c.alloc - b.alloc, f.counters["mode_switches"])
"""
    env = dict(os.environ, NUMBA_NRT_STATS="1")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         timeout=900)
    assert res.returncode == 0, res.stderr
    lines = [ln.split() for ln in res.stdout.splitlines() if ln.strip()]
    assert len(lines) == 10, res.stdout
    for kind, consider, short, long_, switches in lines:
        assert int(short) == int(long_), (kind, consider, short, long_)
    # the runs went through the mode switches too (the sun is lost and found every 40 s)
    assert any(int(ln[4]) > 4 for ln in lines if ln[0] == "hybrid"), lines


@pytest.mark.parametrize("name", list(FILTER_KINDS))
def test_hostile_samples_leave_the_state_finite_and_the_filter_recovers(sim, name):
    """1e5 random and extreme samples (huge, tiny, NaN, inf, zero, out of range, times far in
    the future and the past) interleaved with a real run: the state stays finite through all
    of it, each refusal is counted, and the attitude is back under 1 deg within 120 s of clean
    data while the sun is seen."""
    from ads.study.batched import sim_inputs

    be = fb.get()
    t, has, G, TAU, MB, MI, SB, SI, SV = (np.asarray(a) for a in sim_inputs(sim, be))
    rng = np.random.default_rng(7)
    tu = FilterTuning.from_suite(suite("default", **RATES), consider_mag_bias=True)
    f = make_filter(name, tu)
    k0 = 1000
    f.run_log(t[:k0], has[:k0], G[0, :k0], TAU[0, :k0], MB[0, :k0], MI[0, :k0], SB[0, :k0],
              SI[0, :k0], SV[0, :k0])
    n_bad = 100_000
    extremes = np.array([1e308, -1e308, np.inf, -np.inf, np.nan, 0.0, 1e-308, 5e-324, 100.0,
                         -35.0, 1e6, 3.0])

    def hostile(n):
        pick = rng.integers(0, 3, size=(n, 3))
        v = np.where(pick == 0, rng.choice(extremes, size=(n, 3)),
                     np.where(pick == 1, rng.normal(size=(n, 3)) * 10 ** rng.uniform(-12, 6, (n, 1)),
                              rng.normal(size=(n, 3))))
        return v
    tt = t[k0] + np.cumsum(rng.choice([0.0, 0.05, 0.1, -5.0, 1e4, -1e4], size=n_bad,
                                      p=[.2, .35, .35, .04, .03, .03]))
    odd = rng.random(n_bad) < 0.05
    tt[odd] = rng.choice([np.nan, np.inf, -np.inf, 1e308, -1e308, 1e11], size=int(odd.sum()))
    bad_has = rng.integers(0, 16, size=n_bad)
    rows = f.run_log(tt, bad_has, hostile(n_bad), hostile(n_bad), hostile(n_bad) * 1e-5,
                     hostile(n_bad) * 1e-5, hostile(n_bad), hostile(n_bad),
                     rng.integers(0, 2, size=n_bad).astype(float))
    assert np.all(np.isfinite(rows[:, ROW.slice("q_ib")]))
    assert np.all(np.isfinite(f.covariance()))
    c = f.counters
    refused = sum(c["invalid"].values()) + c["time_skipped"] + sum(c["rejected"].values())
    assert refused > 50_000, c
    # clean data again, shifted to after the filter's (possibly far-future) time
    shift = max(0.0, f.t_s - t[k0]) + 1.0
    k1 = k0 + 1400                              # 140 s, all before the sun is lost at 250 s
    rows = f.run_log(t[k0:k1] + shift, has[k0:k1], G[0, k0:k1], TAU[0, k0:k1], MB[0, k0:k1],
                     MI[0, k0:k1], SB[0, k0:k1], SI[0, k0:k1], SV[0, k0:k1])
    q_true = sim.q_ib[0, k0:k1]
    err = np.degrees(r.attitude_error_angle(q_true, rows[:, ROW.slice("q_ib")]))
    assert np.all(np.isfinite(rows[:, ROW.slice("q_ib")]))
    assert err[-200:].max() < 1.0, (name, err[::50], c)


def test_the_compiled_core_stays_in_bounds_and_two_cold_processes_share_the_cache(tmp_path):
    """Every entry point of the compiled core run with Numba's bounds checks on (the compiled
    code has none otherwise: an out-of-bounds write corrupts the heap and crashes later, far
    from the cause), by two processes started together on an empty cache (the compile lock of
    ads.filters.backend), then a third that loads what they wrote."""
    import os
    import subprocess
    import sys

    code = ("import numpy as np, ads.filters as F\n"
            "from ads.filters import FilterTuning, make_filter\n"
            "from ads.config import suite\n"
            "F.warm_up()\n"
            "f = make_filter('hybrid', FilterTuning.from_suite(suite('default'), adaptive=True,\n"
            "                gyro_fdir=True, estimate_dipole=True, estimate_mag_bias=True,\n"
            "                consider_mag_bias=True))\n"
            "f.step(0.0, gyro_B=np.zeros(3))\n"
            "print('ok')\n")
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"), NUMBA_BOUNDSCHECK="1")
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=1200) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0 and out.strip() == "ok", err[-2000:]
    third = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                           text=True, timeout=600)
    assert third.returncode == 0 and third.stdout.strip() == "ok", third.stderr[-2000:]
    with pytest.raises(ValueError, match="at least"):
        make_filter("hybrid", FilterTuning.from_suite(suite("default"))).write_row(np.empty(19))
