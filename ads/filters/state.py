"""Containers of the filter core: fresh run state and log inputs, in each backend's form.

The compiled core takes numpy arrays (contiguous float64, int64 flags); the numpy path takes
Python lists for the state (its scalar code is several times faster on them) and nested lists
for the inputs. Both faces (:mod:`ads.filters.filter`, :mod:`ads.filters.batch`) build their
containers here.
"""

from __future__ import annotations

import numpy as np

from ads.filters.la_numpy import new_mats
from ads.filters.layout import MATS, N_BLOCKS, NP, NX, NXI, block_position

__all__ = ["new_state", "prepare_inputs", "canonical_covariance"]


def new_state(be, n_runs: int | None = None):
    """Fresh containers (X, XI, M) of one run (``n_runs`` None) or of a stack of runs, in the
    form the backend wants (arrays compiled, lists on the numpy path)."""
    if be.compiled:
        lead = () if n_runs is None else (n_runs,)
        return (np.zeros(lead + (NX,)), np.zeros(lead + (NXI,), dtype=np.int64),
                np.zeros(lead + (MATS.size, NP, NP)))

    def one():
        # M: the matrices, then the numpy primitives' cache of views (ads.filters.la_numpy)
        return [0.0] * NX, [0] * NXI, new_mats()

    if n_runs is None:
        return one()
    runs = [one() for _ in range(n_runs)]
    return [r[0] for r in runs], [r[1] for r in runs], [r[2] for r in runs]


def prepare_inputs(be, T, HAS, G, TAU, MB, MI, SB, SI, SV):
    """Inputs of run_rows in the backend's form: contiguous float64 (``HAS`` int64) arrays for
    the compiled path, nested lists for the numpy one. Shapes: ``T``, ``HAS`` (K,); vectors
    (n_sim, K, 3); ``SV`` (n_sim, K)."""
    f = (lambda a: np.ascontiguousarray(a, dtype=np.float64)) if be.compiled else \
        (lambda a: np.asarray(a, dtype=np.float64).tolist())
    has = np.ascontiguousarray(HAS, dtype=np.int64)
    return (f(T), has if be.compiled else has.tolist(), f(G), f(TAU), f(MB), f(MI), f(SB), f(SI),
            f(SV))


def canonical_covariance(P, mask: int) -> np.ndarray:
    """The packed covariance ``P`` (the core's ``M[M_P]``, active blocks first) in the canonical
    block layout :data:`ads.filters.layout.ERR` (NP, NP): every block at its ERR offset, inactive
    blocks zero, the consider block and its cross-covariance included (a new array). ``mask``:
    the run's active set (``XI[I_ACTIVE]``)."""
    P = np.asarray(P, dtype=float)
    out = np.zeros((NP, NP))
    for a in range(N_BLOCKS):
        pa = block_position(mask, a)
        if pa < 0:
            continue
        for b in range(N_BLOCKS):
            pb = block_position(mask, b)
            if pb >= 0:
                out[3 * a:3 * a + 3, 3 * b:3 * b + 3] = P[pa:pa + 3, pb:pb + 3]
    return out
