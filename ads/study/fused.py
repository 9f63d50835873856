"""The study's own variant: a filter that FUSES the gyro and the dynamics for the rate.

Why a fourth design
-------------------
The paper's dynamics-aided filter (eq. 11) propagates the attitude with the Euler-equation rate
``omega_dy`` and lets the gyro in only through the measurement (7). That throws away the gyro's
best property, a short-term rate far better than any model of a 2 kg body whose disturbance is
1e-7..1e-6 N m against J = 0.003 kg m^2, and makes ``Q_dy`` a compromise: small enough for the
dynamics to help, large enough to follow the disturbance. The conventional MEKF keeps the gyro in
propagation but never learns anything about its bias in eclipse except through the
magnetometer. The variant here keeps both:

* attitude and bias propagated with the gyro exactly as the conventional MEKF (eq. 3,
  :func:`ads.filters.equations.transition_conventional`, ARW/RRW process noise);
* beside them the Euler rate ``omega_dy`` (RK4 of eq. 8) and its error ``domega`` with F33 of
  eq. (11-6) and the PSD ``q_dy`` (:func:`ads.filters.equations.transition_dynamics`' rate block),
  not coupled into the attitude;
* every gyro sample fused through eq. (7), ``omega_gy - b - omega_dy = dbias - domega + n``
  (:data:`ads.filters.equations.H_GYRO_DYN`), so the dynamics watch the bias: a bias drift shows
  as a gyro-vs-dynamics residual that ``q_dy`` does not explain;
* sun and magnetometer as in (12)/(13), the same gate, Joseph update and multiplicative reset.

In the limit ``q_dy -> inf`` the rate state is free and the filter is the conventional MEKF; with
a small ``q_dy`` it is the bias-aided filter of eq. (6) done with a proper rate-error state, so the
disturbance's effect on the rate goes into ``domega`` rather than into the bias (the paper's
criticism of eq. 6). Its best ``q_dy`` should therefore never lose to the conventional filter by
more than the Monte Carlo noise, and win where the gyro bias drifts and the disturbance is small.

Approximation (stated, not hidden): the gyro noise of a sample enters both the attitude
propagation and the eq.-(7) residual; the filter treats the two as independent, so it is slightly
overconfident when it leans on eq. (7).

The batched form is :class:`ads.study.batched.BatchedFilter` with filter name ``"fused"`` (one
batch can mix it with the paper's filters); :class:`FusedFilter` is its single-run API, the
``N = 1`` case of the same code, with the method names of :mod:`ads.filters`.
"""

from __future__ import annotations

import numpy as np

from ads.config import SNUSAT1, SpacecraftSpec
from ads.filters import FilterTuning

__all__ = ["FusedFilter"]


class FusedFilter:
    """Single-run form of the fused gyro + dynamics filter (module docstring).

    API as :class:`ads.filters.mekf.AttitudeFilter`: ``propagate``, ``update_mag``,
    ``update_sun``, and the state ``q_ib`` (body -> ECI), ``omega_B`` (rad/s), ``bias_B`` (rad/s),
    ``P`` (9 x 9, blocks ATT, BIAS, DOMEGA), ``initialized``, ``counters``.
    """

    name = "fused"

    def __init__(self, tuning: FilterTuning, spacecraft: SpacecraftSpec = SNUSAT1):
        from ads.study.batched import BatchedFilter

        self._b = BatchedFilter("fused", tuning, 1, spacecraft=spacecraft)

    def propagate(self, t_s: float, gyro_B) -> None:
        self._b.propagate(t_s, np.asarray(gyro_B, dtype=float)[None])

    def update_mag(self, t_s: float, mag_B, mag_I) -> None:
        self._b.update_mag(t_s, np.asarray(mag_B, float)[None], np.asarray(mag_I, float)[None])

    def update_sun(self, t_s: float, sun_B, sun_I, valid: bool = True) -> None:
        self._b.update_sun(t_s, np.asarray(sun_B, float)[None], np.asarray(sun_I, float)[None],
                           np.array([bool(valid)]))

    @property
    def initialized(self) -> bool:
        return bool(self._b.initialized[0])

    @property
    def q_ib(self) -> np.ndarray:
        return self._b.q_ib[0]

    @property
    def omega_B(self) -> np.ndarray:
        self._b.refresh_omega()
        return self._b.omega_B[0]

    @property
    def bias_B(self) -> np.ndarray:
        return self._b.bias_B[0]

    @property
    def P(self) -> np.ndarray:
        return self._b.P[0]

    @property
    def counters(self) -> dict:
        b = self._b
        return {"resets": int(b.resets[0]), "fused": int(b.fused[0]),
                "rejected": {k: int(v[0]) for k, v in b.rejected.items()}}
