"""The paper's attitude filters and this project's variants: one core, two faces.

Filters by kind (:data:`FILTER_KINDS`; names for :func:`make_filter` and ``ads estimate
--filter``):

* ``conventional`` — paper 2.1 (6 states, gyro-driven, sun + mag).
* ``bias-aided`` — the eq.-(6) baseline (bias-only gyro-minus-dynamics aid in eclipse).
* ``dynamics`` — paper 2.2 (9 states, Euler's equation, eq. 7, H of (12)/(13)).
* ``hybrid`` — paper Fig. 1 (conventional with the sun, dynamics-aided without).
* ``fused`` — this project's variant: gyro-propagated attitude with the Euler rate beside it.

Where things are:

* :mod:`ads.filters.core` — the step, written once (restricted Python, compiled by Numba when
  installed, plain Python + numpy otherwise); :mod:`ads.filters.backend` binds it.
* :mod:`ads.filters.layout` — every packed array by name (state, error-state blocks, tuning
  record, counters, estimate row, modes, outcomes).
* :class:`AttitudeFilter` (:mod:`ads.filters.filter`) — one run: flight loop, ``ads estimate``,
  replay. :class:`BatchedFilter` (:mod:`ads.filters.batch`) — N runs: the study.
* :mod:`ads.filters.equations` — the same equations as broadcasting numpy functions: the oracle,
  tested against finite differences; the core is tested against it.
* :class:`FilterTuning` (:mod:`ads.filters.tuning`), :func:`pack_params` (:mod:`.params`).

Time always comes in as an argument; no clocks, no I/O. Bad samples (NaN, out of range, out of
order, gated out, inconsistent, numerically refused) are counted and skipped, never raised; bad
arguments to :func:`make_filter` / :class:`FilterTuning` raise ``ValueError``.
"""

from __future__ import annotations

from ads.config import SNUSAT1, SpacecraftSpec
from ads.filters.batch import BatchedFilter
from ads.filters.filter import AttitudeFilter, StepReport
from ads.filters.layout import MODE_CODES, MODE_NAMES, ROW, Mode, Outcome
from ads.filters.params import FILTER_KINDS, check_kind, pack_params, uses_q_dy
from ads.filters.tuning import Q_DY_DEFAULT, FilterTuning, chi2_quantile

#: the paper's four filters (``ads estimate --filter``, the flight loop); FILTER_KINDS adds the
#: study's variants
PAPER_FILTERS = ("conventional", "bias-aided", "dynamics", "hybrid")

__all__ = ["make_filter", "warm_up", "FILTER_KINDS", "PAPER_FILTERS", "FilterTuning",
           "Q_DY_DEFAULT", "chi2_quantile", "MODE_CODES", "MODE_NAMES", "Mode", "Outcome", "ROW",
           "AttitudeFilter", "BatchedFilter", "StepReport", "pack_params", "uses_q_dy",
           "check_kind"]


def make_filter(name: str, tuning: FilterTuning | None = None,
                spacecraft: SpacecraftSpec = SNUSAT1, backend: str | None = None) -> AttitudeFilter:
    """A filter by kind (module docstring). ``tuning`` defaults to the default grade.

    ``backend``: ``"compiled"`` (Numba), ``"numpy"``, or None (compiled when installed; the
    two give the same results, tested).
    """
    check_kind(name)
    if tuning is None:
        tuning = FilterTuning.from_suite()
    return AttitudeFilter(tuning, spacecraft, kind=name, backend=backend)


def warm_up(backend: str | None = None) -> float:
    """Compile (or load from the cache) every compiled entry point of the filter core now, by
    running a small filter through each kind, mode and branch (:mod:`ads.filters.exercise`);
    returns the seconds it took. After it returns no filter step compiles anything (the flight
    loop calls it before it opens a transport; the cache: :mod:`ads.filters.backend`)."""
    import time

    from ads.filters import backend as _b
    from ads.filters.exercise import exercise

    t0 = time.perf_counter()
    exercise(_b.get(backend))
    return time.perf_counter() - t0
