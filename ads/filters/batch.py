"""The batch face of the filter core: many runs of the filters advanced by one compiled call.

:class:`BatchedFilter` holds ``N`` runs with a leading run axis on every array of
:mod:`ads.filters.layout` and feeds them logs (a Monte Carlo block of simulated runs) through
:func:`ads.filters.core.run_rows` — the same step as the single-run filter, so the study measures
the filter that flies. Runs may differ in kind and tuning (a sweep's Q_dy values and filters side
by side in one batch); run ``r`` reads the input series ``sim_of[r]``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ads.config import SNUSAT1, SpacecraftSpec
from ads.filters import backend as _backend
from ads.filters.layout import I_ACTIVE, I_CNT, I_INIT, COUNTERS, M_P, PARAMS, ROW, STATE
from ads.filters.params import pack_params
from ads.filters.la_numpy import core_mats
from ads.filters.state import canonical_covariance, new_state, prepare_inputs
from ads.filters.tuning import FilterTuning

__all__ = ["BatchedFilter", "prepare_inputs"]


class BatchedFilter:
    """``N`` runs: ``kinds`` (one name or N names), ``tunings`` (one or N FilterTunings).

    ``q_dy``: scalar or (N,) overriding the tunings' ``q_dy_rad2_s3`` per run (None: keep).
    """

    def __init__(self, kinds, tunings, n_runs: int, q_dy=None,
                 spacecraft: SpacecraftSpec = SNUSAT1, backend: str | None = None):
        N = int(n_runs)
        kinds = [kinds] * N if isinstance(kinds, str) else list(kinds)
        tunings = [tunings] * N if isinstance(tunings, FilterTuning) else list(tunings)
        if len(kinds) != N or len(tunings) != N:
            raise ValueError(f"{len(kinds)} kinds and {len(tunings)} tunings for {N} runs")
        if q_dy is not None:
            qd = np.broadcast_to(np.asarray(q_dy, dtype=float), (N,))
            if not np.all(np.isfinite(qd)) or np.any(qd < 0):
                raise ValueError("q_dy must be finite and >= 0")
            from dataclasses import replace
            tunings = [replace(t, q_dy_rad2_s3=float(q)) for t, q in zip(tunings, qd)]
        self.N = N
        self.kinds = kinds
        self.tunings = tunings
        self._be = be = _backend.get(backend)
        packed: dict = {}
        rows = []
        for k, t in zip(kinds, tunings):
            key = (k, t)
            if key not in packed:
                packed[key] = pack_params(t, k, spacecraft)
            rows.append(packed[key])
        self._PV = np.asarray(rows, dtype=np.float64) if be.compiled else [list(r) for r in rows]
        self._X, self._XI, self._M = new_state(be, N)
        # what the core is called with (the numpy path: la_numpy.core_mats, the same buffers)
        self._Mc = self._M if be.compiled else [core_mats(m) for m in self._M]
        for r in range(N):
            be.reset_state(self._X[r], self._XI[r], self._Mc[r], self._PV[r])

    @property
    def backend(self) -> str:
        return self._be.kind

    def run(self, sim_of, inputs, k0: int, kb: int, out: np.ndarray | None = None,
            runs: Sequence[int] | None = None) -> np.ndarray:
        """Advance runs ``runs`` (default all) over rows ``k0 .. k0 + kb - 1`` of ``inputs``
        (from :func:`prepare_inputs`); returns the estimate rows (len(runs), kb, ROW.size)."""
        be = self._be
        runs = np.arange(self.N, dtype=np.int64) if runs is None else np.asarray(runs, np.int64)
        if out is None:
            out = np.empty((len(runs), kb, ROW.size))
        sim_of = np.asarray(sim_of, dtype=np.int64)
        if be.compiled:
            be.run_rows(self._X, self._XI, self._Mc, self._PV, runs, sim_of, *inputs, out[:, :kb],
                        k0)
        else:
            be.run_rows(self._X, self._XI, self._Mc, self._PV, runs.tolist(), sim_of.tolist(),
                        *inputs, out[:, :kb], k0)
        return out

    def state(self, field: str) -> np.ndarray:
        """A STATE field of every run, (N, width)."""
        sl = STATE.slice(field)
        return np.array([np.asarray(x[sl], dtype=float) for x in self._X]) if not self._be.compiled \
            else np.array(self._X[:, sl])

    @property
    def initialized(self) -> np.ndarray:
        return np.array([bool(xi[I_INIT]) for xi in self._XI])

    def covariance(self, runs: Sequence[int] | None = None) -> np.ndarray:
        """The covariance of runs ``runs`` (default all) in the canonical block layout
        :data:`ads.filters.layout.ERR`, (len(runs), NP, NP): as
        :meth:`ads.filters.AttitudeFilter.covariance`, per run."""
        runs = range(self.N) if runs is None else runs
        return np.array([canonical_covariance(self._M[r][M_P], int(self._XI[r][I_ACTIVE]))
                         for r in runs])

    def counter(self, name: str) -> np.ndarray:
        """A cumulative counter of every run, (N,) int."""
        o = I_CNT + COUNTERS.offset(name)
        return np.array([int(xi[o]) for xi in self._XI])

    def param(self, name: str) -> np.ndarray:
        o = PARAMS.offset(name)
        return np.array([float(pv[o]) for pv in self._PV])
