"""A short workout of every entry point and branch of the filter core (compiles them all).

:func:`exercise` runs each filter kind, with and without the consider block, through
initialisation by TRIAD, sun and eclipse, the mode switches, an iterated update, a gated
outlier, invalid and flagged samples, a time gap and a re-tuning, one sample at a time and as a
log (one run and a batch). :func:`ads.filters.backend.warm_up` calls it so that a flight loop
never compiles in flight; its result is not used (the tests check behaviour).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ads.filters.layout import ROW
from ads.filters.params import FILTER_KINDS
from ads.filters.tuning import FilterTuning

__all__ = ["exercise"]


def _sky(t: float):
    q = np.array([math.cos(0.001 * t), math.sin(0.001 * t), 0.0, 0.0])
    sun_I = np.array([1.0, 0.3, 0.1]) / math.sqrt(1.1)
    mag_I = np.array([2e-5, -1e-5, 3e-5])
    from ads.rotations import rotate_inverse

    return q, sun_I, mag_I, rotate_inverse(q, sun_I), rotate_inverse(q, mag_I)


def exercise(be) -> None:
    from ads.config import suite
    from ads.filters.batch import BatchedFilter
    from ads.filters.state import prepare_inputs
    from ads.filters.filter import AttitudeFilter
    from ads.filters.core import HAS_GYRO, HAS_MAG, HAS_SUN, HAS_TAU

    base = FilterTuning.from_suite(suite("default", gyro=10, mag=5, sun=5))
    for consider in (False, True):
        tu = FilterTuning.from_suite(suite("default", gyro=10, mag=5, sun=5),
                                     consider_mag_bias=consider)
        for kind in FILTER_KINDS:
            f = AttitudeFilter(tu, kind=kind, backend=be.kind)
            g = np.array([0.002, 0.001, -0.001])
            for k in range(60):
                t = 0.1 * k
                q, sI, mI, sB, mB = _sky(t)
                sun = k < 30 or k > 50
                f.step(t, gyro_B=g, mag_B=mB if k % 2 == 0 else None,
                       mag_I=mI if k % 2 == 0 else None, sun_B=sB if sun else None,
                       sun_I=sI if sun else None, sun_valid=sun, tau_B=np.zeros(3))
                if k == 10:
                    f.update_sun(t, -sB, sI)                 # inconsistent / gated
                    f.update_mag(t, np.full(3, np.nan), mI)  # invalid
                    f.propagate(t - 1.0, g)                  # stale
                f.write_row(np.empty(ROW.size))
            f.propagate(200.0, g)                            # a gap
            f.initialize(200.0, np.array([0.9, 0.3, 0.2, 0.1]))   # far off: iterated update
            q, sI, mI, sB, mB = _sky(200.1)
            f.step(200.1, gyro_B=g, mag_B=mB, mag_I=mI, sun_B=sB, sun_I=sI)
            f.retune(replace(tu, q_dy_rad2_s3=1e-9, consider_mag_bias=not consider,
                             mag_bias_sigma_T=2e-7))
            f.force_mode("eclipse")
            f.step(200.2, gyro_B=g)
            f.reset()
            f.estimate()
            K = 20
            t = np.arange(K) * 0.1
            has = np.full(K, HAS_GYRO | HAS_MAG | HAS_SUN | HAS_TAU, dtype=np.int64)
            gy = np.tile(g, (K, 1))
            vecs = [np.tile(_sky(0.0)[i], (K, 1)) for i in (3, 4, 1, 2)]
            f.run_log(t, has, gy, np.zeros((K, 3)), vecs[1], vecs[3], vecs[0], vecs[2],
                      np.ones(K))
    bf = BatchedFilter(list(FILTER_KINDS), base, len(FILTER_KINDS), backend=be.kind)
    K = 10
    t = np.arange(K) * 0.1
    inputs = prepare_inputs(be, t, np.full(K, 7, dtype=np.int64), np.zeros((1, K, 3)),
                            np.zeros((1, K, 3)), np.tile(_sky(0)[4], (1, K, 1)),
                            np.tile(_sky(0)[2], (1, K, 1)), np.tile(_sky(0)[3], (1, K, 1)),
                            np.tile(_sky(0)[1], (1, K, 1)), np.ones((1, K)))
    bf.run(np.zeros(bf.N, dtype=np.int64), inputs, 0, K)
