"""The study's runs: simulated batches through the filter that flies, many runs at once.

:func:`evaluate` is the study's workhorse: simulate a block of runs once
(:func:`ads.sim.truth.simulate_batch`), run every filter configuration over the same
measurements with :class:`ads.filters.BatchedFilter` (the one filter core, every run of every
configuration in one compiled loop), and return per-run error metrics (and, optionally, time
series). :func:`run_single` is the same for one run through the single-run face
(:class:`ads.filters.AttitudeFilter`), fed in the same order; the two are tested equal.

The configuration is the flight one unless told otherwise: the tuning of
:func:`tuning_for` (the grade's datasheet noise), with the magnetometer-bias consider block as
``consider_mag_bias`` says (``ads study ... --consider-mag-bias`` / ``--no-consider-mag-bias``),
stuck-axis handling and every robustness check of the core, the known control torque when the
scenario has one (the built-in ones have none).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np

from ads.filters import FILTER_KINDS, BatchedFilter, FilterTuning, ROW, check_kind, make_filter
from ads.filters.tuning import Q_DY_DEFAULT, Q_DY_DIPOLE_DEFAULT
from ads.filters import uses_q_dy as _uses_q_dy
from ads.filters.state import prepare_inputs
from ads.filters.core import HAS_GYRO, HAS_MAG, HAS_SUN
from ads.filters.layout import ERR
from ads.rotations import attitude_error_angle, small_angle_error

__all__ = ["FILTER_NAMES", "uses_q_dy", "check_filter_name", "evaluate", "run_single",
           "scenario_params", "steps_of", "make_scenario", "tuning_for", "with_gyro",
           "sim_inputs"]

#: The variants beyond the paper (docs/filters.md): a kind of the core with tuning options.
VARIANTS: dict[str, tuple[str, dict]] = {
    "hybrid+dipole": ("hybrid", {"estimate_dipole": True}),
    "hybrid+magb": ("hybrid", {"estimate_mag_bias": True}),
    "hybrid+both": ("hybrid", {"estimate_dipole": True, "estimate_mag_bias": True}),
    "hybrid+fdir": ("hybrid", {"gyro_fdir": True}),
    "hybrid+all": ("hybrid", {"estimate_dipole": True, "estimate_mag_bias": True,
                              "gyro_fdir": True}),
}
#: Filters the study knows: every kind of the core (``fused`` is this project's variant) and
#: the variants.
FILTER_NAMES = tuple(FILTER_KINDS) + tuple(VARIANTS)
_Q = ROW.slice("q_ib")
_W = ROW.slice("omega_B")
_MODE = ROW.offset("mode")
_B = ROW.slice("bias_B")
#: the NEES's error entries in the canonical covariance: [dtheta, dbias], and dtheta alone
_NEES6 = np.r_[ERR.slice("att"), ERR.slice("bias")]
_NEES3 = np.r_[ERR.slice("att")]
BLOCK_ROWS = 400     # time rows per compiled call (bounds the estimate buffer: N x 400 x 19)


def resolve(name: str, tuning: FilterTuning) -> tuple[str, FilterTuning]:
    """The kind and tuning of a study filter name (a kind, or a variant of :data:`VARIANTS`).
    A dipole variant on the default Q_dy takes the dipole default (ads.filters.tuning)."""
    if name in VARIANTS:
        kind, over = VARIANTS[name]
        if over.get("estimate_dipole") and tuning.q_dy_rad2_s3 == Q_DY_DEFAULT:
            over = {**over, "q_dy_rad2_s3": Q_DY_DIPOLE_DEFAULT}
        return kind, replace(tuning, **over)
    check_kind(name)
    return name, tuning


def uses_q_dy(name: str) -> bool:
    """True for the filters whose result depends on ``q_dy`` (the ones with a dynamics state)."""
    return _uses_q_dy(VARIANTS[name][0] if name in VARIANTS else name)


def check_filter_name(name: str) -> None:
    if name not in VARIANTS:
        check_kind(name)


# --- scenario, tuning ---------------------------------------------------------------------------
def scenario_params(params: dict) -> dict:
    """Normalise a scenario description ``{"name": ..., overrides...}`` (plain, picklable)."""
    p = dict(params)
    p.setdefault("name", "paper-1000s")
    p.setdefault("grade", "default")
    make_scenario(p)  # validates now, in the parent, with a clear error
    return p


def make_scenario(params: dict):
    from ads.sim.scenarios import get_scenario

    kw = {k: v for k, v in params.items() if k not in ("name", "gyro_grade")}
    return get_scenario(params["name"], **kw)


def steps_of(params: dict) -> int:
    s = make_scenario(params)
    return int(round(s.duration_s * s.gyro_hz))


def tuning_for(params: dict, consider_mag_bias: bool = False, **overrides) -> FilterTuning:
    """The filters' tuning matched to the scenario's sensors (its grade, or its own
    ``sensors``; what ``ads estimate`` does)."""
    s = make_scenario(params)
    return FilterTuning.from_suite(s.sensor_suite(),
                                   consider_mag_bias=consider_mag_bias, **overrides)


def with_gyro(tuning: FilterTuning, gyro) -> FilterTuning:
    """``tuning`` with the gyro noise of a :class:`ads.config.GyroSpec` (rate from the tuning)."""
    rate_hz = (tuning.gyro_dyn_sigma_rad_s / tuning.gyro_arw_rad_sqrt_s) ** 2
    return replace(tuning, gyro_arw_rad_sqrt_s=gyro.arw_rad_sqrt_s,
                   gyro_rrw_rad_s_sqrt_s=gyro.rrw_rad_s_sqrt_s,
                   gyro_dyn_sigma_rad_s=gyro.white_sigma_rad_s(rate_hz),
                   p0_bias_rad_s=max(gyro.bias_init_sigma_rad_s, 1e-6))


# --- the feeding of a simulated batch ------------------------------------------------------------
def sim_inputs(sim, be=None):
    """The core's inputs of a batch simulation (run axis first): which samples each row has
    (gyro every row, the magnetometer and the sun on their own rows), the sun's valid flag (a
    head that sees no sun gives NaN), and the vectors. ``be``: a backend (None: the default)."""
    from ads.filters import backend

    be = be or backend.get()
    t = np.asarray(sim.t, dtype=float)
    K = t.size
    has = np.full(K, HAS_GYRO, dtype=np.int64)
    has[np.asarray(sim.mag_row, dtype=bool)] |= HAS_MAG
    has[np.asarray(sim.sun_row, dtype=bool)] |= HAS_SUN
    sun = np.asarray(sim.sun_B, dtype=float)
    valid = np.all(np.isfinite(sun), axis=-1).astype(float)
    g = np.asarray(sim.gyro_B, dtype=float)
    tau = getattr(sim, "tau_ctrl_B", None)
    tau = np.zeros_like(g) if tau is None else np.asarray(tau, dtype=float)
    return prepare_inputs(be, t, has, g, tau, sim.mag_B, sim.mag_I, sun, sim.sun_I, valid)


def run_single(name: str, tuning: FilterTuning, sim, run: int, backend: str | None = None,
               spacecraft=None):
    """The single-run filter over run ``run`` of a batch simulation, one sample at a time
    through :meth:`ads.filters.AttitudeFilter.step` (the flight loop's entry).

    Returns ``(q_ib (K, 4), omega_B (K, 3), bias_B (K, 3), sigma_att (K, 3), filter)``, NaN
    before initialisation.
    """
    kw = {} if spacecraft is None else {"spacecraft": spacecraft}
    kind, tuning = resolve(name, tuning)
    f = make_filter(kind, tuning, backend=backend, **kw)
    K = sim.t.shape[0]
    q = np.full((K, 4), np.nan)
    w = np.full((K, 3), np.nan)
    b = np.full((K, 3), np.nan)
    s = np.full((K, 3), np.nan)
    G, MB, MI = sim.gyro_B[run], sim.mag_B[run], sim.mag_I[run]
    SB, SI = sim.sun_B[run], sim.sun_I[run]
    row = np.empty(ROW.size)
    for k in range(K):
        t = float(sim.t[k])
        mag = sim.mag_row[k]
        sun = sim.sun_row[k]
        valid = bool(np.all(np.isfinite(SB[k]))) if sun else True
        f.step(t, gyro_B=G[k], mag_B=MB[k] if mag else None, mag_I=MI[k] if mag else None,
               sun_B=SB[k] if (sun and valid) else None, sun_I=SI[k] if (sun and valid) else None,
               sun_valid=valid)
        if f.initialized:
            f.write_row(row)
            q[k], w[k], b[k] = row[_Q], row[_W], row[ROW.slice("bias_B")]
            s[k] = row[ROW.slice("sigma_att")]
    return q, w, b, s, f


def _nees(f, rows, q_true, bias_true):
    """NEES of every run of ``f`` after the row ``rows`` (N, ROW.size) against the truth
    ``q_true`` (N, 4), ``bias_true`` (N, 3): ``(dx P^-1 dx for [dtheta, dbias] (6 dof),
    for dtheta alone (3 dof))``, each (N,), NaN where the filter is not initialised."""
    init = rows[:, _MODE] != 0
    q_est = np.where(init[:, None], rows[:, _Q], [1.0, 0.0, 0.0, 0.0])
    dx = np.zeros((rows.shape[0], ERR.size))          # the error in the canonical layout
    dx[:, ERR.slice("att")] = small_angle_error(q_true, q_est)
    dx[:, ERR.slice("bias")] = bias_true - rows[:, _B]
    P = f.covariance()
    out = []
    for idx in (_NEES6, _NEES3):
        Pi = P[:, idx[:, None], idx[None, :]]
        e = dx[:, idx]
        ok = init & np.all(np.isfinite(Pi), axis=(1, 2)) & np.all(np.isfinite(e), axis=1)
        Pi = np.where(ok[:, None, None], Pi, np.eye(idx.size))
        e = np.where(ok[:, None], e, 0.0)
        v = np.einsum("ni,ni->n", e, np.linalg.solve(Pi, e[..., None])[..., 0])
        out.append(np.where(ok, v, np.nan))
    return tuple(out)


def _run_group(configs, base: FilterTuning, sim, windows: dict, progress, record,
               spacecraft=None, nees_rows=()) -> dict:
    """Run the configurations ``[(filter, q_dy or None), ...]`` over every run of ``sim`` in one
    batch (run ``c * n + r`` is configuration ``c`` on simulated run ``r``); metrics per config
    and per window (``windows``: name -> (n, K) bool mask of the rows the metric covers), and
    the NEES of every run after each row of ``nees_rows``."""
    n, K = sim.gyro_B.shape[:2]
    reps = len(configs)
    N = n * reps
    kinds, tunings = [], []
    for name, q in configs:
        kind, tu = resolve(name, base)
        if q is not None:
            tu = replace(tu, q_dy_rad2_s3=float(q))
        kinds += [kind] * n
        tunings += [tu] * n
    kw = {} if spacecraft is None else {"spacecraft": spacecraft}
    f = BatchedFilter(kinds, tunings, N, **kw)
    inputs = sim_inputs(sim, f._be)
    sim_of = np.tile(np.arange(n), reps)
    wins = {w: np.asarray(m, dtype=bool)[sim_of] for w, m in windows.items()}
    mx = {w: np.zeros(N) for w in wins}
    ss = {w: np.zeros(N) for w in wins}
    if record:
        err_ts = np.full((N, K), np.nan)
        werr_ts = np.full((N, K), np.nan)
        q_ts = np.full((N, K, 4), np.nan)
        w_ts = np.full((N, K, 3), np.nan)
    q_true_all = np.asarray(sim.q_ib)
    w_true_all = np.asarray(sim.omega_B)
    nees_rows = np.unique(np.asarray(nees_rows, dtype=np.int64))
    if nees_rows.size and (nees_rows[0] < 0 or nees_rows[-1] >= K):
        raise ValueError(f"NEES rows outside 0..{K - 1}")
    nees6 = np.full((N, nees_rows.size), np.nan)
    nees3 = np.full((N, nees_rows.size), np.nan)
    # (the truth's gyro bias only where a NEES is asked for: a stacked regime batch has none)
    bias_true_all = np.asarray(sim.bias_B) if nees_rows.size else None
    # blocks of at most BLOCK_ROWS rows, each NEES row the last of its block
    stops = np.union1d(np.r_[BLOCK_ROWS:K:BLOCK_ROWS, K], nees_rows + 1)
    starts = np.r_[0, stops[:-1]]
    out = np.empty((N, BLOCK_ROWS, ROW.size))
    for k0, k1 in zip(starts.tolist(), stops.tolist()):
        kb = k1 - k0
        rows = f.run(sim_of, inputs, k0, kb, out=out)[:, :kb]
        j = np.searchsorted(nees_rows, k1 - 1)
        if j < nees_rows.size and nees_rows[j] == k1 - 1:
            nees6[:, j], nees3[:, j] = _nees(f, rows[:, -1], q_true_all[sim_of, k1 - 1],
                                            bias_true_all[sim_of, k1 - 1])
        q_est = rows[..., _Q]
        init = rows[..., _MODE] != 0
        q_true = q_true_all[sim_of, k0:k0 + kb]
        e = np.where(init, attitude_error_angle(q_true, q_est), math.pi)
        e = np.degrees(np.where(np.isfinite(e), e, math.pi))
        for w, win in wins.items():
            wk = win[:, k0:k0 + kb]
            mx[w] = np.maximum(mx[w], np.max(np.where(wk, e, 0.0), axis=1))
            ss[w] = ss[w] + np.sum(np.where(wk, e * e, 0.0), axis=1)
        if record:
            err_ts[:, k0:k0 + kb] = e
            w_est = rows[..., _W]
            werr_ts[:, k0:k0 + kb] = np.degrees(np.linalg.norm(
                w_est - w_true_all[sim_of, k0:k0 + kb], axis=-1))
            q_ts[:, k0:k0 + kb] = np.where(init[..., None], q_est, np.nan)
            w_ts[:, k0:k0 + kb] = np.where(init[..., None], w_est, np.nan)
        if progress is not None:
            progress(N * kb)
    res = {"rejected": sum(f.counter(f"rejected_{s}") for s in ("sun", "mag", "gyro")
                           ).reshape(reps, n),
           "resets": f.counter("resets").reshape(reps, n),
           "numeric": f.counter("numeric").reshape(reps, n),
           "stuck_events": f.counter("stuck_events").reshape(reps, n)}
    for w, win in wins.items():
        tag = "" if w == "eclipse" else f"@{w}"
        res["max_deg" + tag] = mx[w].reshape(reps, n)
        res["rms_deg" + tag] = np.sqrt(ss[w] / np.maximum(win.sum(axis=1), 1)).reshape(reps, n)
    if nees_rows.size:
        res["nees"] = nees6.reshape(reps, n, -1)
        res["nees_att"] = nees3.reshape(reps, n, -1)
    if record:
        res["err_deg"] = err_ts.reshape(reps, n, K)
        res["werr_deg_s"] = werr_ts.reshape(reps, n, K)
        res["q_ib"] = q_ts.reshape(reps, n, K, 4)
        res["omega_B"] = w_ts.reshape(reps, n, K, 3)
    return res


def evaluate(scenario: dict, seed_root: int, run_indices: Sequence[int], specs: Sequence,
             progress: Callable[[int], None] | None = None, record: bool = False,
             tuning_overrides: dict | None = None, sim=None, windows: dict | None = None,
             consider_mag_bias: bool = False, spacecraft=None, nees_rows=()) -> dict:
    """Simulate runs ``run_indices`` of the campaign ``seed_root`` once and run every filter spec.

    Parameters
    ----------
    scenario : dict ``{"name": "paper-1000s", "tau_Nm": ..., "grade": ..., ...}`` (fields of
        :class:`ads.sim.scenarios.Scenario`).
    specs : sequence of ``(filter_name, q_dy_values)``; ``q_dy_values`` is ``(None,)`` for a
        filter without Q_dy. All values of every filter run side by side in one batch.
    record : also return the time series of the attitude error (deg) and the rate error (deg/s).
    tuning_overrides : fields of :class:`FilterTuning` to override (e.g. a gyro grade's noise).
    sim : an already simulated batch (``SimResult`` with the run axis first) to use instead.
    windows : extra metric windows, name -> ``(t_start_s, t_end_s)``: rows of the sun-lost mask
        inside ``[t_start, t_end)``; their metrics come as ``"max_deg@name"``/``"rms_deg@name"``.
    consider_mag_bias : the magnetometer-bias consider block (the flight configuration) or not
        (the paper's form).
    spacecraft : the body of the filters' dynamics model (None: the simulated one).
    nees_rows : rows after which to take each run's NEES against the truth: ``"nees"``
        ``[dtheta, dbias]`` (6 dof) and ``"nees_att"`` ``dtheta`` (3 dof), (n_q, n, len(rows))
        in the order of the sorted unique rows, NaN where a run is not initialised.

    Returns
    -------
    ``{filter: {"max_deg": (n_q, n), "rms_deg": (n_q, n), "rejected": (n_q, n), "resets":
    (n_q, n), ...[, "err_deg": (n_q, n, K), "werr_deg_s": (n_q, n, K), "q_ib": (n_q, n, K, 4),
    "omega_B": (n_q, n, K, 3)][, "nees": (n_q, n, R), "nees_att": (n_q, n, R)]}}`` plus ``"_t"`` and ``"_eclipse"`` (K,)/(n, K) when ``record``.
    Errors are over the rows where the sun is lost (``SimResult.eclipse``: geometric eclipse or
    the scenario's sun loss).
    """
    from ads.sim.truth import simulate_batch
    from ads.study.campaign import RunSeed

    if sim is None:
        scn = make_scenario(scenario)
        sim = simulate_batch(scn, [RunSeed(seed_root, i).sequence() for i in run_indices])
    base = tuning_for(scenario, consider_mag_bias=consider_mag_bias, **(tuning_overrides or {}))
    window = np.asarray(sim.eclipse, dtype=bool)            # (n, K)
    masks = {"eclipse": window}
    t = np.asarray(sim.t)
    for w, (a, b) in (windows or {}).items():
        masks[w] = window & ((t >= a) & (t < b))[None, :]
    out: dict = {}
    configs = [(name, q) for name, q_values in specs for q in tuple(q_values)]
    res = _run_group(configs, base, sim, masks, progress, record,
                     spacecraft=spacecraft or sim.scenario.spacecraft, nees_rows=nees_rows)
    for name, q_values in specs:
        rows = [configs.index((name, q)) for q in tuple(q_values)]
        out[name] = {key: val[rows] for key, val in res.items()}
    if record:
        out["_t"] = np.asarray(sim.t)
        out["_eclipse"] = window
    return out
