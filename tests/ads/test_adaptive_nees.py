"""Consistency of adaptive noise (issue 12, item 4): the NEES of the adaptive filter started on
noise specs 3x off, against the chi-square band of the NEES tests of test_filters_beyond.py.

20 runs of the first 300 s of the ``pass`` scenario (default grade, physical torques; sun to
119.85 s, then eclipse), the hybrid with the flight configuration (magnetometer bias
considered), all runs of a tuning in one batch (:func:`ads.study.batched.evaluate`,
``nees_rows``; its NEES is tested equal to the single-run filter's in test_study_batched.py).
At each time the mean over the runs of ``dx P^-1 dx`` for ``[dtheta, dbias]`` (6 dof) and for
``dtheta`` alone (3 dof), against the two-sided 95 % band of chi2(N dof) / N.

What holds: from the white-noise specs (gyro ARW, sun and magnetometer noise) 3x too large,
the adaptive filter is inside its band in the sun and through the eclipse (the same filter
without adaptation is below it: pessimistic). From them 3x too small it is inside by the end of
the sunlit arc but not from the start: the first 20 samples of each sensor are fused at the
configured R before the estimate takes over (``adapt_diff``: the level is applied from 20
samples on), so the first 2 s at R / 9 collapse P on the gyro bias, and the filter carries
that overconfidence through the eclipse (strict xfail below). What adaptation does not reach,
by construction: the bias-type specs (gyro rate random walk, the magnetometer's residual-bias
prior), whose errors leave the band either way (docs/filters.md, "Adaptive noise").
"""

from dataclasses import replace

import numpy as np
import pytest
from scipy import stats

from ads.sim.truth import simulate_batch
from ads.study import batched as B
from ads.study.campaign import RunSeed

SCN = {"name": "pass", "grade": "default", "duration_s": 300.0}
ROOT = 12
N = 20
T_SUN = (60.0, 110.0)
T_ECLIPSE = (150.0, 200.0, 250.0, 295.0)
T_ALL = (30.0,) + T_SUN + T_ECLIPSE
WHITE = ("gyro_arw_rad_sqrt_s", "gyro_dyn_sigma_rad_s", "sun_sigma_rad", "mag_sigma_T")
BAND = {dof: stats.chi2.ppf([0.025, 0.975], dof * N) / N for dof in (6, 3)}


@pytest.fixture(scope="module")
def sim():
    return simulate_batch(B.make_scenario(SCN), [RunSeed(ROOT, i).sequence() for i in range(N)])


@pytest.fixture(scope="module")
def nees(sim):
    """``nees(fields, factor, adaptive) -> {6: {t: mean}, 3: {t: mean}}``, cached."""
    base = B.tuning_for(SCN, consider_mag_bias=True)
    rows = np.searchsorted(sim.t, T_ALL)
    assert not sim.eclipse[0][rows[:3]].any() and sim.eclipse[0][rows[3:]].all()
    cache = {}

    def run(fields, factor, adaptive=True):
        key = (fields, factor, adaptive)
        if key not in cache:
            tu = replace(base, adaptive=adaptive, **{f: getattr(base, f) * factor for f in fields})
            res = B.evaluate(SCN, ROOT, range(N), [("hybrid", (None,))], sim=sim,
                             consider_mag_bias=True, nees_rows=rows,
                             tuning_overrides={f: getattr(tu, f) for f in fields + ("adaptive",)}
                             )["hybrid"]
            assert not np.isnan(res["nees"]).any()
            cache[key] = {dof: dict(zip(T_ALL, np.mean(res[name][0], axis=0)))
                          for dof, name in ((6, "nees"), (3, "nees_att"))}
        return cache[key]

    return run


def inside(means, times):
    """The times (of ``times``) at which a mean NEES is outside its band, with the value."""
    return {(dof, t): round(float(means[dof][t]), 2) for dof in (6, 3) for t in times
            if not BAND[dof][0] <= means[dof][t] <= BAND[dof][1]}


def test_right_specs_the_nees_is_inside_its_band_with_and_without_adaptation(nees):
    """The reference: the flight tuning is consistent on this scenario (measured 6 dof 5.0-6.8,
    3 dof 2.6-3.9 against [4.58, 7.61] and [2.02, 4.16])."""
    for adaptive in (False, True):
        assert inside(nees((), 1.0, adaptive), T_ALL) == {}, adaptive


def test_from_white_noise_specs_3x_too_large_the_adaptive_nees_is_inside_its_band(nees):
    """Measured (6 dof / 3 dof): sun 6.87 / 2.99 at 60 s, 5.36 / 2.88 at 110 s; eclipse
    6.10-6.67 / 3.13-3.82. Without adaptation the same specs are pessimistic (2.65-3.30 in the
    sun, below the band)."""
    assert inside(nees(WHITE, 3.0), T_ALL) == {}
    fixed = nees(WHITE, 3.0, adaptive=False)
    assert all(fixed[6][t] < BAND[6][0] for t in T_SUN), fixed


def test_from_white_noise_specs_3x_too_small_the_adaptive_nees_comes_into_its_band_in_the_sun(
        nees):
    """Overconfident at first (6 dof 20.7 at 30 s: the first 20 samples fused at R / 9), inside
    by the end of the sunlit arc (5.96 / 2.94 at 110 s). Without adaptation: 165 / 101."""
    m = nees(WHITE, 1 / 3)
    assert m[6][30.0] > 2 * BAND[6][1]
    assert inside(m, (110.0,)) == {}
    assert nees(WHITE, 1 / 3, adaptive=False)[6][110.0] > 10 * BAND[6][1]


@pytest.mark.xfail(strict=True, reason="the warm-up's overconfidence carries into the eclipse: "
                   "3 dof 4.48, 4.68, 4.41 at 150, 200, 295 s (top 4.16), 6 dof 7.90 at 200 s "
                   "(top 7.61); inside at 250 s")
def test_from_white_noise_specs_3x_too_small_the_adaptive_nees_is_inside_its_band_in_eclipse(
        nees):
    assert inside(nees(WHITE, 1 / 3), T_ECLIPSE) == {}


@pytest.mark.parametrize("field, factor, side", [("gyro_rrw_rad_s_sqrt_s", 1 / 3, "above"),
                                                 ("gyro_rrw_rad_s_sqrt_s", 3.0, "below"),
                                                 ("mag_bias_sigma_T", 1 / 3, "above")])
def test_bias_type_specs_off_are_not_adapted_and_the_nees_leaves_its_band(nees, field, factor,
                                                                           side):
    """The cause of what adaptation cannot fix: the rate random walk and the residual-bias prior
    are not white noise, the second differences do not see them, and with them off the eclipse
    NEES (6 dof) is out of its band at every time, overconfident when they are too small,
    pessimistic when the RRW is too large (measured at 150-295 s: 19.5-29.2 / 3.05-3.61 /
    20.8-34.7 against [4.58, 7.61]). The prior 3x too large stays inside on this pass (4.9-5.7)
    but costs eclipse accuracy on the 3U (docs/filters.md)."""
    m = nees((field,), factor)[6]
    lo, hi = BAND[6]
    assert all((m[t] > hi) if side == "above" else (m[t] < lo) for t in T_ECLIPSE), m
