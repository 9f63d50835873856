"""Consistency of adaptive noise (issue 12, item 4): the NEES of the adaptive filter started on
noise specs 3x off, against the chi-square band of the NEES tests of test_filters_beyond.py.

20 runs of the first 300 s of the ``pass`` scenario (default grade, physical torques; sun to
119.85 s, then eclipse), the hybrid with the flight configuration (magnetometer bias
considered), all runs of a tuning in one batch (:func:`ads.study.batched.evaluate`,
``nees_rows``; its NEES is tested equal to the single-run filter's in test_study_batched.py).
At each time the mean over the runs of ``dx P^-1 dx`` for ``[dtheta, dbias]`` (6 dof) and for
``dtheta`` alone (3 dof), against the two-sided 95 % band of chi2(N dof) / N.

What holds: from the white-noise specs (gyro ARW, sun and magnetometer noise) 3x too large or
3x too small, the adaptive filter is inside its band at every time, from 5 s into the run through
the eclipse. Before a sensor's level is measured its variance is the bound (100x), and until 20
samples are in, the 95 % upper confidence bound of the mean (``adapt_level``): a filter started
on specs too small is not overconfident while it learns. (With the configured level used for
the first 20 samples, as first built, the 6-dof NEES from specs / 3 was 54 at 5 s and 20.7 at
30 s, and the eclipse 3-dof NEES 4.41-4.68 against a top of 4.16.) Without adaptation the same
specs leave the band both ways. What adaptation does not reach, by construction: the bias-type
specs (gyro rate random walk, the magnetometer's residual-bias prior), whose errors leave the
band either way (docs/filters.md, "Adaptive noise").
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
T_START = (5.0, 30.0)
T_ALL = T_START + T_SUN + T_ECLIPSE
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
    n_lit = len(T_START + T_SUN)
    assert not sim.eclipse[0][rows[:n_lit]].any() and sim.eclipse[0][rows[n_lit:]].all()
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
    """Measured (6 dof / 3 dof): 6.65 / 3.55 at 5 s, 6.73 / 2.85 at 60 s, 5.36 / 2.89 at
    110 s; eclipse 5.64-6.66 / 3.11-3.83. Without adaptation the same specs are pessimistic (2.65-3.30 in the
    sun, below the band)."""
    assert inside(nees(WHITE, 3.0), T_ALL) == {}
    fixed = nees(WHITE, 3.0, adaptive=False)
    assert all(fixed[6][t] < BAND[6][0] for t in T_SUN), fixed


def test_from_white_noise_specs_3x_too_small_the_adaptive_nees_is_inside_its_band_throughout(
        nees):
    """Measured (6 dof / 3 dof): 6.63 / 3.54 at 5 s, 6.25 / 3.24 at 30 s, 5.37 / 2.90 at 110 s;
    eclipse 5.64-6.67 / 3.12-3.83. Without adaptation: 165 / 101 at 110 s."""
    assert inside(nees(WHITE, 1 / 3), T_ALL) == {}
    assert nees(WHITE, 1 / 3, adaptive=False)[6][110.0] > 10 * BAND[6][1]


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
