"""Adaptive bias random walk (issue 12, item 4): the gyro's rate random walk estimated from the
filter's own bias increments (``ads.filters.core.adapt_rrw``), on the 3U of
docs/examples/cubesat-3u.toml with the magnetometer bias estimated, one orbit (5492 s, eclipse
1660-3830 s).

What is checked:
* started on an RRW 3x too small or 3x too large, the RRW in use at the end of the orbit is
  that of the filter started on the right one, within 10 % (the estimate of one run's own drift:
  its truth is the run's realised random walk, not the spec);
* with the magnetometer bias only considered, the RRW is left as configured (its increments
  would carry the unestimated bias: docs/filters.md, "Adaptive noise");
* over 8 runs with every noise spec 3x off either way (ARW, RRW, sun and magnetometer noise,
  the residual-bias prior), the adaptive filter's eclipse max error is within 15 % of the
  filter with the right specs, and its NEES inside the 95 % band once the RRW is measured.
"""

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from ads.flight import config as fc
from ads.flight.app import filter_tuning
from ads.flight.spacecraft import sensor_suite, spacecraft_spec
from ads.sim.truth import simulate_batch
from ads.study import batched as B
from ads.study.campaign import RunSeed

REPO = Path(__file__).resolve().parents[2]
N = 8
SCALED = ("gyro_arw_rad_sqrt_s", "gyro_dyn_sigma_rad_s", "sun_sigma_rad", "mag_sigma_T",
          "gyro_rrw_rad_s_sqrt_s", "mag_bias_sigma_T")


@pytest.fixture(scope="module")
def orbit():
    cfg = fc.load(REPO / "docs" / "examples" / "cubesat-3u.toml")
    suite, body = sensor_suite(cfg), spacecraft_spec(cfg)
    scn = {"name": "orbit", "spacecraft": body, "sensors": suite, "gyro_hz": suite.gyro.rate_hz,
           "mag_hz": suite.mag.rate_hz, "sun_hz": suite.sun.rate_hz}
    sim = simulate_batch(B.make_scenario(scn), [RunSeed(7, i).sequence() for i in range(N)])
    right = dataclasses.replace(filter_tuning(cfg), estimate_mag_bias=True)
    return scn, body, sim, right


def test_the_rrw_in_use_comes_to_the_same_level_from_specs_3x_off(orbit):
    """Measured (sigma in use over the right spec, runs 0 / 1): from / 3 0.948 / 0.799, right
    0.991 / 0.822, from x 3 1.041 / 0.875."""
    scn, body, sim, right = orbit
    rrw = right.gyro_rrw_rad_s_sqrt_s
    for run in (0, 1):
        got = {}
        for k in (1 / 3, 1.0, 3.0):
            tu = dataclasses.replace(right, adaptive=True, gyro_rrw_rad_s_sqrt_s=rrw * k)
            f = B.run_single("hybrid", tu, sim, run, spacecraft=body)[-1]
            got[k] = f.rrw_scale * k
        assert 0.7 < got[1.0] < 1.3, got
        for k in (1 / 3, 3.0):
            assert got[k] == pytest.approx(got[1.0], rel=0.10), (run, got)
    # only considered: the RRW stays as configured
    tu = dataclasses.replace(right, adaptive=True, estimate_mag_bias=False,
                             gyro_rrw_rad_s_sqrt_s=rrw * 3.0)
    assert B.run_single("hybrid", tu, sim, 0, spacecraft=body)[-1].rrw_scale == 1.0


def test_from_every_spec_3x_off_the_adaptive_filter_is_within_15_percent_and_consistent(orbit):
    """Eclipse max error, mean of the 8 runs, and the mean NEES of [dtheta, dbias] (6 dof) every
    20 s from 2000 s (the RRW measured from 900 s on) against the band of chi2(6 N) / N.
    Measured: right specs 0.359 deg, NEES inside at 97 % of the times; adaptive from / 3 0.375
    (+4 %), 81 %; from x 3 0.366 (+2 %), 93 %; the same specs without adaptation 2.605 and
    0.604 deg, inside at none of the times."""
    scn, body, sim, right = orbit
    t = np.asarray(sim.t)
    times = np.arange(2000.0, t[-1], 20.0)
    rows = np.searchsorted(t, times)
    lo, hi = stats.chi2.ppf([0.025, 0.975], 6 * N) / N
    fields = {f.name for f in dataclasses.fields(right)} - {"consider_mag_bias"}

    def run(k, adaptive):
        tu = dataclasses.replace(right, adaptive=adaptive,
                                 **{f: getattr(right, f) * k for f in SCALED})
        res = B.evaluate(scn, 7, range(N), [("hybrid", (None,))], sim=sim, spacecraft=body,
                         tuning_overrides={f: getattr(tu, f) for f in fields},
                         consider_mag_bias=tu.consider_mag_bias, nees_rows=rows)["hybrid"]
        nees = np.mean(res["nees"][0], axis=0)
        return float(np.mean(res["max_deg"][0])), float(np.mean((nees >= lo) & (nees <= hi)))

    ref, ref_inside = run(1.0, False)
    assert ref_inside >= 0.9
    for k in (1 / 3, 3.0):
        err, inside = run(k, True)
        assert err <= 1.15 * ref and inside >= 0.75, (k, err, ref, inside)
    # the same specs without adaptation: out of the band (overconfident / pessimistic)
    assert run(1 / 3, False)[1] < 0.2 and run(3.0, False)[1] < 0.2


def test_the_numpy_path_adapts_the_rrw_as_the_compiled_core_does(orbit):
    """The same core on both bindings (ads/filters/backend.py): after the orbit from RRW x 3,
    the RRW in use and the attitude agree to rounding."""
    from ads.filters import backend

    if "compiled" not in backend.available():
        pytest.skip("Numba not installed: only the numpy path runs here")
    scn, body, sim, right = orbit
    tu = dataclasses.replace(right, adaptive=True,
                             gyro_rrw_rad_s_sqrt_s=right.gyro_rrw_rad_s_sqrt_s * 3.0)
    out = {kind: B.run_single("hybrid", tu, sim, 0, backend=kind, spacecraft=body)
           for kind in ("compiled", "numpy")}
    fc_, fn = out["compiled"][-1], out["numpy"][-1]
    assert fc_.rrw_scale != 1.0
    assert fn.rrw_scale == pytest.approx(fc_.rrw_scale, rel=1e-9)
    np.testing.assert_allclose(out["numpy"][0][-1], out["compiled"][0][-1], atol=1e-9)


def test_a_bias_jump_the_fdir_relearns_is_not_read_as_random_walk():
    """The stress scenario (default grade) for 1800 s, the hybrid with every option and
    adaptive noise: its +0.5 deg/s bias jump at 450 s falls in the first measured RRW interval
    (300-600 s). The FDIR detects it and re-learns the bias; the interval starts again after
    that, so the RRW in use stays near the spec (measured 1.22x at the end) instead of going
    to the bound (10x, before the interval was restarted)."""
    from ads.filters import make_filter
    from ads.sim.scenarios import get_scenario
    from ads.sim.truth import simulate

    from .test_filters_beyond import step_all

    sim = simulate(get_scenario("stress", duration_s=1800.0), seed=5, keep_heads=False)
    kind, tu = B.resolve("hybrid+all", B.tuning_for({"name": "stress", "grade": "default"},
                                                    consider_mag_bias=True))
    tu = dataclasses.replace(tu, adaptive=True)
    assert tu.estimate_mag_bias and tu.gyro_fdir
    f = make_filter(kind, tu)
    for k in range(sim.t.size):
        step_all(f, sim, k)
    assert f.counters["gyro_bias_jumps"] == 1 and f.counters["resets"] == 0
    assert f.rrw_scale != 1.0 and f.rrw_scale < 2.0, f.rrw_scale
