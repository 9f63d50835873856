"""The study's batch of runs against the single-run filter, seed by seed.

Every filter of the study runs in ONE mixed batch (conventional, bias-aided, dynamics-aided at
two Q_dy, hybrid, fused) over the same simulated runs, with and without the consider block;
each run is then fed sample by sample through the single-run filter's ``step`` (the flight
loop's entry) and the estimates must agree to 1e-12 at every step: one core, two faces. The
scenario is ``paper-1000s`` shortened to 400 s, so each run covers the TRIAD start, 300 s of sun
and 100 s after the sun loss (every mode switch).
"""

import numpy as np
import pytest

from ads.rotations import attitude_error_angle
from ads.sim.truth import simulate, simulate_batch
from ads.study import batched as B
from ads.study.campaign import RunSeed

SCN = {"name": "paper-1000s", "tau_Nm": 5e-7, "duration_s": 400.0}
ROOT = 11
RUNS = (0, 1, 2)
SPECS = (("conventional", (None,)), ("bias-aided", (None,)), ("dynamics", (1e-9, 1e-3)),
         ("hybrid", (1e-5,)), ("fused", (1e-7,)))


@pytest.fixture(scope="module")
def sim():
    return simulate_batch(B.make_scenario(SCN), [RunSeed(ROOT, i).sequence() for i in RUNS])


@pytest.fixture(scope="module", params=[False, True], ids=["plain", "consider"])
def batch(sim, request):
    return request.param, B.evaluate(SCN, ROOT, RUNS, SPECS, record=True, sim=sim,
                                     consider_mag_bias=request.param)


def test_batch_simulation_is_the_single_run_simulation(sim):
    one = simulate(B.make_scenario(SCN), RunSeed(ROOT, 1).sequence())
    for field in ("gyro_B", "mag_B", "sun_B", "q_ib", "omega_B"):
        # Same numbers up to floating-point reassociation inside the vectorised simulator.
        np.testing.assert_allclose(getattr(sim, field)[1], getattr(one, field), rtol=1e-9,
                                   atol=1e-14, err_msg=field)


@pytest.mark.parametrize("name, q_dy", [(n, q) for n, qs in SPECS for q in qs])
def test_batched_equals_single_run(sim, batch, name, q_dy):
    consider, batch = batch
    over = {} if q_dy is None else {"q_dy_rad2_s3": q_dy}
    tuning = B.tuning_for(SCN, consider_mag_bias=consider, **over)
    j = dict(SPECS)[name].index(q_dy)
    res = batch[name]
    for r in range(len(RUNS)):
        q1, w1, _, _, f = B.run_single(name, tuning, sim, r)
        qb, wb = res["q_ib"][j, r], res["omega_B"][j, r]
        ok = np.isfinite(q1[:, 0])
        assert ok.sum() > 3900 and np.array_equal(ok, np.isfinite(qb[:, 0]))
        # q and -q are one attitude; compare the rotation between them and the components.
        assert np.max(attitude_error_angle(q1[ok], qb[ok])) < 1e-12
        np.testing.assert_allclose(qb[ok], q1[ok], atol=1e-12, rtol=0)
        np.testing.assert_allclose(wb[ok], w1[ok], atol=1e-12, rtol=0)
        e1 = np.degrees(attitude_error_angle(sim.q_ib[r], q1[ok]))
        assert np.max(e1[sim.eclipse[r][ok]]) == pytest.approx(res["max_deg"][j, r], abs=1e-9)
        assert f.counters["resets"] == res["resets"][j, r]
        assert sum(f.counters["rejected"].values()) == res["rejected"][j, r]


def test_filters_differ_so_the_comparison_means_something(batch):
    consider, batch = batch
    m = {n: batch[n]["max_deg"] for n, _ in SPECS}
    assert not np.allclose(m["conventional"][0], m["bias-aided"][0])
    assert not np.allclose(m["dynamics"][0], m["dynamics"][1])   # Q_dy matters
    assert batch["bias-aided"]["rejected"].sum() > 0              # its eq.-(6) aid gets gated


def test_the_consider_block_changes_the_study(sim):
    on = B.evaluate(SCN, ROOT, RUNS, SPECS[:1], sim=sim, consider_mag_bias=True)
    off = B.evaluate(SCN, ROOT, RUNS, SPECS[:1], sim=sim, consider_mag_bias=False)
    assert not np.allclose(on["conventional"]["max_deg"], off["conventional"]["max_deg"])


def test_unknown_filter_and_bad_q_dy_raise():
    from ads.filters import BatchedFilter

    tu = B.tuning_for(SCN)
    with pytest.raises(ValueError, match="unknown filter"):
        BatchedFilter("kalman", tu, 2)
    with pytest.raises(ValueError, match="q_dy"):
        BatchedFilter("dynamics", tu, 2, q_dy=[-1.0, 1.0])


def test_a_stuck_gyro_axis_in_a_batch_is_handled_as_in_flight(sim):
    """The batch runs the flight's stuck-axis handling (the old batched mirror refused such
    data): an axis frozen for 60 s is flagged in the runs that have it, and only there."""
    import copy

    s2 = copy.copy(sim)
    g = np.array(sim.gyro_B)
    g[1, 1000:1600, 2] = g[1, 1000, 2]
    s2.gyro_B = g
    res = B.evaluate(SCN, ROOT, RUNS, (("hybrid", (None,)),), sim=s2)
    assert res["hybrid"]["stuck_events"][0].tolist() == [0, 1, 0]


def test_batched_nees_is_the_single_run_filters_nees(sim):
    """The batch's NEES (``nees_rows``) against the single-run filter's own covariance, run by
    run; the extra block boundaries at those rows leave the estimates unchanged."""
    from ads import rotations as rot
    from ads.filters import make_filter

    rows = (0, 150, 399, 400, 2345, 3999)
    spec = (("hybrid", (None,)),)
    plain = B.evaluate(SCN, ROOT, RUNS, spec, sim=sim, consider_mag_bias=True)["hybrid"]
    res = B.evaluate(SCN, ROOT, RUNS, spec, sim=sim, consider_mag_bias=True,
                     nees_rows=rows)["hybrid"]
    np.testing.assert_array_equal(res["max_deg"], plain["max_deg"])
    tu = B.tuning_for(SCN, consider_mag_bias=True)
    for r in range(len(RUNS)):
        f = make_filter("hybrid", tu)
        for k in range(rows[-1] + 1):
            sun = bool(sim.sun_row[k]) and bool(np.all(np.isfinite(sim.sun_B[r, k])))
            mag = bool(sim.mag_row[k])
            f.step(float(sim.t[k]), gyro_B=sim.gyro_B[r, k],
                   mag_B=sim.mag_B[r, k] if mag else None, mag_I=sim.mag_I[r, k] if mag else None,
                   sun_B=sim.sun_B[r, k] if sun else None, sun_I=sim.sun_I[r, k] if sun else None,
                   sun_valid=sun or not sim.sun_row[k])
            if k not in rows:
                continue
            j = rows.index(k)
            if not f.initialized:
                assert np.isnan(res["nees"][0, r, j]) and np.isnan(res["nees_att"][0, r, j])
                continue
            dx = np.r_[rot.small_angle_error(sim.q_ib[r, k], f.q_ib), sim.bias_B[r, k] - f.bias_B]
            P = f.covariance()[:6, :6]
            assert res["nees"][0, r, j] == pytest.approx(dx @ np.linalg.solve(P, dx), rel=1e-9)
            assert res["nees_att"][0, r, j] == pytest.approx(
                dx[:3] @ np.linalg.solve(P[:3, :3], dx[:3]), rel=1e-9)
