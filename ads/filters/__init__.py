"""The paper's attitude filters, sample-driven, with one API for the flight loop, replay and studies.

Filters (names for :func:`make_filter` and ``ads estimate --filter``):

* ``conventional`` — :class:`ConventionalMEKF`, paper 2.1 (6 states, gyro-driven, sun + mag).
* ``bias-aided`` — :class:`BiasAidedMEKF`, the eq.-(6) baseline (bias-only gyro-minus-dynamics aid
  in eclipse).
* ``dynamics`` — :class:`DynamicsAidedFilter`, paper 2.2 (9 states, Euler's equation, eq. 7, H of
  (12)/(13)).
* ``hybrid`` — :class:`HybridFilter`, paper Fig. 1 (conventional with the sun, dynamics-aided
  without).

The common API (every filter; time always comes in as an argument, no clocks, no I/O)::

    f = make_filter("hybrid", FilterTuning.from_suite(ads.config.suite("default")))
    f.initialize(t_s, q_ib, bias_B=None, omega_B=None)   # optional: else automatic from the
                                                         # first consistent sun + mag pair (TRIAD)
    f.propagate(t_s, gyro_B, tau_ctrl_B=None)   # one gyro sample (rad/s, body); known control
                                                # torque (N m, body); dynamics mode also fuses eq. 7
    f.update_sun(t_s, sun_B, sun_I, valid=True) # unit vectors, body and ECI -> bool fused
    f.update_mag(t_s, mag_B, mag_I)             # T, body and ECI (normalised inside) -> bool fused
    f.estimate() -> ads.samples.Estimate        # q_ib, omega_B, bias_B, domega_B, P, mode, nis ...
    f.write_row(out)                            # the same into a preallocated (19,) float row
    f.force_mode("sun" | "eclipse" | None)      # ground command
    f.counters                                  # steps, fused, resets, stuck_events,
                                                # sun_inconsistent, time_skipped, mode_switches,
                                                # rejected{sun,mag,gyro}, nan_skipped{sun,mag,gyro}
    f.mode                                      # "init", "sun" or "eclipse" (see each class)

Bad samples (NaN, out of order, gated out, inconsistent) are counted and skipped, never raised;
bad arguments to :func:`make_filter`/:class:`FilterTuning` raise ``ValueError``.
The equations themselves are pure broadcasting functions in :mod:`ads.filters.equations`, for the
batched (vectorised over runs) Monte Carlo filter.
"""

from __future__ import annotations

from ads.config import SNUSAT1, SpacecraftSpec
from ads.filters.mekf import (AttitudeFilter, BiasAidedMEKF, ConventionalMEKF, DynamicsAidedFilter,
                              HybridFilter, MODE_CODES)
from ads.filters.tuning import Q_DY_DEFAULT, FilterTuning, chi2_quantile

FILTERS: dict[str, type[AttitudeFilter]] = {
    "conventional": ConventionalMEKF,
    "bias-aided": BiasAidedMEKF,
    "dynamics": DynamicsAidedFilter,
    "hybrid": HybridFilter,
}

__all__ = ["make_filter", "FILTERS", "FilterTuning", "Q_DY_DEFAULT", "chi2_quantile", "MODE_CODES",
           "AttitudeFilter", "ConventionalMEKF", "BiasAidedMEKF", "DynamicsAidedFilter",
           "HybridFilter"]


def make_filter(name: str, tuning: FilterTuning | None = None, spacecraft: SpacecraftSpec = SNUSAT1,
                fast: bool = True) -> AttitudeFilter:
    """A filter by name (see the module docstring). ``tuning`` defaults to the default grade.

    ``fast``: use the compiled single-run kernels when available (identical results to the
    broadcasting equations; tested).
    """
    try:
        cls = FILTERS[name]
    except KeyError:
        raise ValueError(f"unknown filter {name!r}; known: {', '.join(FILTERS)}") from None
    if tuning is None:
        tuning = FilterTuning.from_suite()
    return cls(tuning, spacecraft, fast=fast)
