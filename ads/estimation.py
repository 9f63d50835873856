"""A filter over a whole sensor log: the pieces ``ads estimate`` and replay share.

Below both :mod:`ads.commands.estimate` and :mod:`replay.reestimate` (packages point down):
sensor rates and references of a log, the one feeding of a log to a filter
(:func:`run_log`: each row's gyro, then magnetometer, then sun sample, through the filter core in
one compiled call), the estimate CSV writer and the error statistics against truth columns.

The estimate CSV (docs/conventions.md): one row per log row, the columns of
:data:`ESTIMATE_COLUMNS` — ``t`` then the estimate row :data:`ads.filters.ROW` with ``mode`` as
its name (``init``, ``sun``, ``eclipse``); NaN cells are written empty.
"""

from __future__ import annotations

import math

import numpy as np

from ads.filters import MODE_NAMES, ROW
from ads.filters.core import HAS_GYRO, HAS_MAG, HAS_SUN, HAS_TAU

__all__ = ["ESTIMATE_COLUMNS", "SUN_GAP_S", "TRUTH_NORM_TOL", "TruthError", "rates_from",
           "references", "log_inputs", "run_log", "write_estimates", "sun_invalid_rows",
           "truth_rows", "error_stats"]

#: CSV name of each vector field of the estimate row (the contract's short names)
_CSV_PREFIX = {"q_ib": "q", "omega_B": "w", "bias_B": "bias", "domega_B": "dw",
               "sigma_att": "sigma_att"}
_NUMERIC_FIELDS = tuple(f for f in ROW.fields if f in _CSV_PREFIX)
ESTIMATE_COLUMNS = (("t",) + tuple(f"{_CSV_PREFIX[f]}_{e}" for f in _NUMERIC_FIELDS
                                   for e in (("w", "x", "y", "z") if ROW.width(f) == 4
                                             else ("x", "y", "z")))
                    + ("mode", "nis", "rejected")
                    + tuple(f"noise_{e}" for e in ("sun", "mag", "gyro")) + ("qdy_scale", "rrw_scale"))
SUN_GAP_S = 2.0   # sun judged invalid after this long without a valid sun sample (no eclipse column)
_MODE = ROW.offset("mode")
# A truth quaternion whose norm is further than this from 1 is not a rotation: refused. Truth
# written by ``ads sim`` is unit to 1e-11 (12 digits); 4 written digits still give 1e-4.
TRUTH_NORM_TOL = 1e-3


class TruthError(ValueError):
    """Truth quaternion columns that are not rotations (zero or non-unit rows): statistics
    against them would be meaningless, so none are made."""


def rates_from(meta: dict, t) -> dict:
    """Sensor rates (Hz) from the log's ``# rates_hz: gyro=.. mag=.. sun=..`` line, else from t."""
    rates = {}
    text = meta.get("rates_hz", "")
    for part in text.split():
        if "=" in part:
            k, v = part.split("=", 1)
            try:
                rates[k] = float(v)
            except ValueError:
                pass
    if "gyro" not in rates and len(t) > 1:
        dt = np.diff(t)
        dt = dt[dt > 0]
        if dt.size:
            rates["gyro"] = 1.0 / float(np.median(dt))
    return {k: v for k, v in rates.items()
            if k in ("gyro", "mag", "sun") and math.isfinite(v) and v > 0}


def references(log, epoch_arg=None):
    """(sun_I, mag_I) arrays (K, 3): the log's reference columns or the onboard models.

    The models are those of the header's ``[mission]`` table when it has one (the flight
    configuration at the head of a raw log ``samples_NNNN.csv``: built as ``ads fly`` builds
    them, ``ads.flight.app.onboard_reference``), else of its ``# epoch``/``# orbit``/``# field``
    lines (``ads simulate``); ``epoch_arg`` replaces the epoch of either.
    """
    if log.has_reference:
        return log.sun_I, log.mag_I
    from ads.models.environment import OnboardReference, parse_epoch

    meta = dict(log.meta)
    if epoch_arg:
        meta["epoch"] = epoch_arg
    if any(k.startswith("config.mission.") for k in meta):
        from ads.flight import config as fc
        from ads.flight.app import onboard_reference
        from ads.flight.spacecraft import table_from_meta

        table = table_from_meta(meta)
        if epoch_arg:
            parse_epoch(epoch_arg)
            table["mission"]["epoch_utc"] = epoch_arg
        ref = onboard_reference(fc.from_dict(table, source=f"{log.path} header"))
    elif "epoch" not in meta:
        raise ValueError("the log has no sun_ref_*/mag_ref_* columns and no '# epoch' line: "
                         "give --epoch for the onboard models")
    else:
        parse_epoch(meta["epoch"])  # a clear error for a bad epoch
        ref = OnboardReference.from_meta(meta)
    sun_I, mag_I, _ = ref.at(log.t)
    sun_I = np.asarray(sun_I, dtype=float).reshape(len(log.t), 3)
    mag_I = np.asarray(mag_I, dtype=float).reshape(len(log.t), 3)
    sun_I = log.sun_I if log.sun_I is not None else sun_I
    mag_I = log.mag_I if log.mag_I is not None else mag_I
    return sun_I, mag_I


def log_inputs(log, sun_I, mag_I):
    """``(t, has, gyro, tau, mag_B, mag_I, sun_B, sun_I, sun_valid)`` of a sensor log for the
    core: a row carries a sample of a sensor when any of its cells is a number (an all-empty
    group is no sample; a partly empty one is a broken sample, counted by the filter)."""
    t = np.asarray(log.t, dtype=float)
    K = t.size
    G, M, S = (np.asarray(a, dtype=float) for a in (log.gyro_B, log.mag_B, log.sun_B))
    has = np.zeros(K, dtype=np.int64)
    has[np.any(np.isfinite(G), axis=1)] |= HAS_GYRO
    has[np.any(np.isfinite(M), axis=1)] |= HAS_MAG
    has[np.any(np.isfinite(S), axis=1)] |= HAS_SUN
    tau = log.tau_B
    if tau is not None:
        tau = np.asarray(tau, dtype=float)
        has[np.all(np.isfinite(tau), axis=1)] |= HAS_TAU
    else:
        tau = np.zeros((K, 3))
    return (t, has, G, tau, M, np.asarray(mag_I, dtype=float), S, np.asarray(sun_I, dtype=float),
            np.ones(K))


def run_log(log, filt, sun_I, mag_I) -> np.ndarray:
    """Feed every row of ``log`` to ``filt`` (gyro, then magnetometer, then sun: the one order of
    :func:`ads.filters.core.step`); returns the (K, ROW.size) estimate rows."""
    return filt.run_log(*log_inputs(log, sun_I, mag_I))


def write_estimates(path: str, t, rows, header_meta: dict) -> None:
    """The estimate CSV (module docstring; NaN written as an empty cell).

    Formatting is the cost here (a 24-hour 10 Hz log has 864,000 rows): one ``%`` format per row
    from ``tolist()`` and one ``str.replace`` per block to blank the NaNs, about 3 us a row.
    """
    nnum = len(ESTIMATE_COLUMNS) - 9          # the vector fields, which lead the row
    assert ROW.offset(_NUMERIC_FIELDS[-1]) + ROW.width(_NUMERIC_FIELDS[-1]) == nnum
    nis, rej, mode = ROW.offset("nis"), ROW.offset("rejected"), _MODE
    ns = slice(ROW.offset("noise_scale"), ROW.offset("rrw_scale") + 1)
    fmt = "%.9f," + "%.10g," * nnum + "%s,%.6g,%d,%.4g,%.4g,%.4g,%.4g,%.4g"
    with open(path, "w", encoding="utf-8", newline="") as f:
        for k, v in header_meta.items():
            f.write(f"# {k}: {v}\n")
        f.write(",".join(ESTIMATE_COLUMNS) + "\n")
        K = len(t)
        block = 50000
        for a in range(0, K, block):
            b = min(K, a + block)
            num = np.column_stack([t[a:b], rows[a:b, :nnum]]).tolist()
            names = [MODE_NAMES[int(c)] for c in rows[a:b, mode].tolist()]
            nv = rows[a:b, nis].tolist()
            rj = rows[a:b, rej].astype(np.int64).tolist()
            nz = rows[a:b, ns].tolist()
            text = "\n".join([fmt % (*r, m, e, j, *z)
                              for r, m, e, j, z in zip(num, names, nv, rj, nz)])
            f.write(text.replace("nan", "") + "\n")


def sun_invalid_rows(log):
    """Rows where the sun is judged invalid: ``eclipse`` = 1 if present, else a > 2 s sun gap."""
    if log.eclipse is not None:
        return log.eclipse > 0.5
    t = log.t
    has = np.all(np.isfinite(log.sun_B), axis=1)
    idx = np.where(has, np.arange(len(t)), -1)
    last = np.maximum.accumulate(idx) if len(t) else idx
    t_last = np.where(last >= 0, t[np.maximum(last, 0)], -np.inf)
    return (t - t_last) > SUN_GAP_S


def truth_rows(q_ib, where: str = "truth") -> np.ndarray:
    """The rows of truth quaternions ``q_ib`` ``(K, 4)`` that statistics may use: ``(K,)`` bool.

    A row with any non-finite component (an empty cell: no truth that step) is skipped (False);
    the caller says how many. A finite row whose norm is not 1 within :data:`TRUTH_NORM_TOL`
    (all zeros, a scaled or garbled quaternion) raises :class:`TruthError` naming ``where``, the
    count and the first such row, since an error angle against it means nothing.
    """
    q = np.asarray(q_ib, dtype=float)
    finite = np.all(np.isfinite(q), axis=1)
    norm = np.sqrt(np.sum(np.where(finite[:, None], q, 0.0) ** 2, axis=1))
    bad = finite & (np.abs(norm - 1.0) > TRUTH_NORM_TOL)
    if bad.any():
        k = int(np.argmax(bad))
        raise TruthError(f"{where}: truth quaternion q_w, q_x, q_y, q_z not a unit quaternion in "
                         f"{int(bad.sum())} of {len(q)} rows (first: row {k + 1}, norm "
                         f"{norm[k]:.6g}): no error statistics")
    return finite


def error_stats(log, rows):
    """Error statistics (deg) over the initialised rows and the sun-invalid ones, or None.

    Only rows with a finite truth quaternion count (:func:`truth_rows`; ``truth_rows_skipped``
    says how many had none); zero or non-unit truth raises :class:`TruthError`."""
    from ads.rotations import attitude_error_angle

    if log.q_ib is None:
        return None
    has_truth = truth_rows(log.q_ib, getattr(log, "path", "") or "truth")
    ok = (rows[:, _MODE] != 0) & has_truth
    q_true = np.where(has_truth[:, None], log.q_ib, np.array([1.0, 0.0, 0.0, 0.0]))
    err = np.degrees(attitude_error_angle(q_true, rows[:, ROW.slice("q_ib")]))
    dark = sun_invalid_rows(log) & ok

    def mx(e):
        return float(np.max(e)) if e.size else float("nan")

    def rms(e):
        return float(np.sqrt(np.mean(e * e))) if e.size else float("nan")

    return {"max_deg": mx(err[ok]), "rms_deg": rms(err[ok]),
            "max_deg_sun_invalid": mx(err[dark]), "rms_deg_sun_invalid": rms(err[dark]),
            "rows_sun_invalid": int(dark.sum()), "rows": int(ok.sum()),
            "truth_rows_skipped": int((~has_truth).sum())}
