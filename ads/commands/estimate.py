"""Run one of the paper's filters over a sensor log (CSV contract of DESIGN.md).

Reads LOG.csv (with or without the optional reference and truth columns), feeds every row to the
filter in time order (gyro first: propagation, and in the dynamics mode the eq.-(7) update; then
the sun and the magnetometer samples of that row), and writes one estimate row per log row to
--out in the estimate CSV of DESIGN.md:

    t, q_w, q_x, q_y, q_z, w_x, w_y, w_z, bias_x, bias_y, bias_z, dw_x, dw_y, dw_z,
    sigma_att_x, sigma_att_y, sigma_att_z, mode, nis, rejected

``mode``: ``init`` (before the first TRIAD), ``sun`` or ``eclipse`` (the sun judged invalid: for
the hybrid, the 9-state dynamics-aided mode; for the others, which measurement set is in use).
``dw_*``: the running sum of the dynamics-rate corrections since the dynamics model started
(rad/s; see ads.filters.mekf), empty for the 6-state filters. ``nis``: of the last measurement
fused that step (empty if none); ``rejected``: measurements gated out that step.

References: the log's ``sun_ref_*``/``mag_ref_*`` columns when present, else the onboard models
(orbit + sun almanac + IGRF) from the log's ``# epoch/orbit/field`` lines or --epoch.
Errors (when the truth columns ``q_*`` are present): the rotation angle of q_true* (x) q_est,
max and RMS over the whole log (rows after initialisation) and over the rows where the sun is
invalid (``eclipse`` = 1 where that column exists, else no valid sun sample for over 2 s).

Magnetometer bias (--consider-mag-bias, the default here; --no-consider-mag-bias): the residual
hard-iron bias of the grade (ads.config MagSpec.bias_sigma_T) is carried as a Schmidt "consider"
block of the covariance (never estimated; ads.filters.equations), R of the white noise alone. It
is on by default because it is the consistent filter: with the bias folded into R as white noise
the attitude sigma is several times too small (docs/filters.md: 3-sigma coverage and NEES).
The study's paper-form filters keep it off (its batched mirror has no consider block).

Q_dy (--q-dy) is a continuous power spectral density of the unmodelled angular acceleration
J^-1 d_tau, in rad^2/s^3 per axis; ||Q_dy|| is its spectral norm (the paper's sweep spans 1e-11
.. 1e-1).
"""

from __future__ import annotations

HELP = "run a filter over a sensor log CSV; write estimates, print attitude errors"

ESTIMATE_COLUMNS = ("t", "q_w", "q_x", "q_y", "q_z", "w_x", "w_y", "w_z", "bias_x", "bias_y", "bias_z",
                    "dw_x", "dw_y", "dw_z", "sigma_att_x", "sigma_att_y", "sigma_att_z", "mode", "nis",
                    "rejected")
SUN_GAP_S = 2.0   # sun judged invalid after this long without a valid sun sample (no eclipse column)


def add_arguments(p) -> None:
    p.add_argument("log", metavar="LOG.csv", help="sensor log in the CSV contract")
    p.add_argument("--filter", default="hybrid",
                   choices=("conventional", "bias-aided", "dynamics", "hybrid"),
                   help="filter (default hybrid)")
    p.add_argument("--q-dy", type=float, default=None, metavar="X",
                   help="Q_dy as a continuous PSD of J^-1 d_tau, rad^2/s^3 per axis (||Q_dy|| = X); "
                        "default 2.8e-8 = (5e-7 N m / 0.003 kg m^2)^2 * 1 s")
    p.add_argument("--grade", default=None,
                   help="sensor grade the filter is tuned for: default | low-cost | tactical "
                        "(default: the log's '# grade' line, else default)")
    p.add_argument("--epoch", default=None,
                   help="UTC epoch (ISO 8601) of t = 0 for the onboard models when the log has no "
                        "reference columns and no '# epoch' line")
    p.add_argument("--consider-mag-bias", dest="consider_mag_bias", action="store_true",
                   default=True,
                   help="carry the magnetometer's residual bias as a Schmidt consider block of "
                        "the covariance, R of the white noise (default: on, the consistent filter)")
    p.add_argument("--no-consider-mag-bias", dest="consider_mag_bias", action="store_false",
                   help="fold the magnetometer bias into R as white noise (the paper's form; "
                        "overconfident attitude sigma)")
    p.add_argument("--out", default=None, help="write the estimate CSV here")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")


def _rates_from(meta: dict, t):
    """Sensor rates (Hz) from the log's ``# rates_hz: gyro=.. mag=.. sun=..`` line, else from t."""
    import numpy as np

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
    return {k: v for k, v in rates.items() if k in ("gyro", "mag", "sun") and v > 0}


def _references(log, epoch_arg):
    """(sun_I, mag_I) arrays (K, 3): the log's reference columns or the onboard models."""
    import numpy as np

    if log.has_reference:
        return log.sun_I, log.mag_I
    from ads.models.environment import OnboardReference, parse_epoch

    meta = dict(log.meta)
    if epoch_arg:
        meta["epoch"] = epoch_arg
    if "epoch" not in meta:
        raise ValueError("the log has no sun_ref_*/mag_ref_* columns and no '# epoch' line: "
                         "give --epoch for the onboard models")
    parse_epoch(meta["epoch"])  # a clear error for a bad epoch
    ref = OnboardReference.from_meta(meta)
    sun_I, mag_I, _ = ref.at(log.t)
    sun_I = np.asarray(sun_I, dtype=float).reshape(len(log.t), 3)
    mag_I = np.asarray(mag_I, dtype=float).reshape(len(log.t), 3)
    sun_I = log.sun_I if log.sun_I is not None else sun_I
    mag_I = log.mag_I if log.mag_I is not None else mag_I
    return sun_I, mag_I


def sun_invalid_rows(log):
    """Rows where the sun is judged invalid: ``eclipse`` = 1 if present, else a > 2 s sun gap."""
    import numpy as np

    if log.eclipse is not None:
        return log.eclipse > 0.5
    t = log.t
    has = np.all(np.isfinite(log.sun_B), axis=1)
    idx = np.where(has, np.arange(len(t)), -1)
    last = np.maximum.accumulate(idx) if len(t) else idx
    t_last = np.where(last >= 0, t[np.maximum(last, 0)], -np.inf)
    return (t - t_last) > SUN_GAP_S


def run_filter(log, filt, sun_I, mag_I):
    """Feed every row of ``log`` to ``filt``; returns the (K, 19) array of :meth:`write_row`."""
    import numpy as np

    K = len(log)
    out = np.empty((K, 19))
    T = log.t.tolist()
    G = log.gyro_B
    S = log.sun_B
    M = log.mag_B
    sun_any = np.any(np.isfinite(S), axis=1).tolist()
    mag_any = np.any(np.isfinite(M), axis=1).tolist()
    tau = log.tau_B
    propagate, upd_sun, upd_mag, write = filt.propagate, filt.update_sun, filt.update_mag, filt.write_row
    for k in range(K):
        t = T[k]
        propagate(t, G[k], None if tau is None else tau[k])
        if sun_any[k]:
            upd_sun(t, S[k], sun_I[k])
        if mag_any[k]:
            upd_mag(t, M[k], mag_I[k])
        write(out[k])
    return out


def write_estimates(path: str, t, rows, header_meta: dict) -> None:
    """The estimate CSV of DESIGN.md (NaN written as an empty cell).

    Formatting is the cost here (a 24-hour 10 Hz log has 864,000 rows): one ``%`` format per row
    from ``tolist()`` and one ``str.replace`` per block to blank the NaNs, about 3 us a row.
    """
    import numpy as np

    from ads.filters import MODE_CODES

    names = {float(v): k for k, v in MODE_CODES.items()}
    fmt = "%.9f," + "%.10g," * 16 + "%s,%.6g,%d"
    with open(path, "w", encoding="utf-8", newline="") as f:
        for k, v in header_meta.items():
            f.write(f"# {k}: {v}\n")
        f.write(",".join(ESTIMATE_COLUMNS) + "\n")
        K = len(t)
        block = 50000
        for a in range(0, K, block):
            b = min(K, a + block)
            num = np.column_stack([t[a:b], rows[a:b, :16]]).tolist()
            mode = [names[c] for c in rows[a:b, 18].tolist()]
            nis = rows[a:b, 16].tolist()
            rej = rows[a:b, 17].astype(np.int64).tolist()
            text = "\n".join([fmt % (*r, m, e, j) for r, m, e, j in zip(num, mode, nis, rej)])
            f.write(text.replace("nan", "") + "\n")


def error_stats(log, rows):
    """Error statistics (deg) over the initialised rows and the sun-invalid ones, or None."""
    import numpy as np

    from ads.rotations import attitude_error_angle

    if log.q_ib is None:
        return None
    ok = rows[:, 18] != 0
    err = np.degrees(attitude_error_angle(log.q_ib, rows[:, 0:4]))
    dark = sun_invalid_rows(log) & ok

    def mx(e):
        return float(np.max(e)) if e.size else float("nan")

    def rms(e):
        return float(np.sqrt(np.mean(e * e))) if e.size else float("nan")

    return {"max_deg": mx(err[ok]), "rms_deg": rms(err[ok]),
            "max_deg_sun_invalid": mx(err[dark]), "rms_deg_sun_invalid": rms(err[dark]),
            "rows_sun_invalid": int(dark.sum())}


def run(args) -> int:
    import json
    import math
    import time

    from ads.config import suite
    from ads.filters import FilterTuning, make_filter
    from ads.sensorlog import SensorLogError, read_log

    t0 = time.perf_counter()
    try:
        log = read_log(args.log)
    except SensorLogError as exc:
        print(f"ads estimate: {exc}")
        return 2
    if len(log) == 0:
        print(f"ads estimate: {args.log}: no data rows")
        return 2
    grade = args.grade or log.meta.get("grade", "default")
    try:
        rates = _rates_from(log.meta, log.t)
        tuning = FilterTuning.from_suite(suite(grade, **rates), q_dy=args.q_dy,
                                         consider_mag_bias=getattr(args, "consider_mag_bias", True))
        sun_I, mag_I = _references(log, args.epoch)
    except ValueError as exc:
        print(f"ads estimate: {args.log}: {exc}")
        return 2
    filt = make_filter(args.filter, tuning)
    t_read = time.perf_counter() - t0
    rows = run_filter(log, filt, sun_I, mag_I)
    t_run = time.perf_counter() - t0 - t_read
    if args.out:
        write_estimates(args.out, log.t, rows, {
            "generator": "ads estimate", "log": args.log, "filter": args.filter, "grade": grade,
            "q_dy_rad2_s3": tuning.q_dy_rad2_s3, "gyro_hz": rates.get("gyro", float("nan")),
            "consider_mag_bias": tuning.consider_mag_bias,
        })
    c = filt.counters
    stats = error_stats(log, rows)
    result = {"filter": args.filter, "grade": grade, "q_dy": tuning.q_dy_rad2_s3,
              "consider_mag_bias": tuning.consider_mag_bias}
    keys = ("max_deg", "rms_deg", "max_deg_sun_invalid", "rms_deg_sun_invalid")
    for k in keys:
        v = stats[k] if stats else float("nan")
        result[k] = None if v != v else v
    result.update({
        "rejected": sum(c["rejected"].values()), "steps": c["steps"],
        "rejected_by_sensor": dict(c["rejected"]), "nan_skipped": dict(c["nan_skipped"]),
        "time_skipped": c["time_skipped"], "resets": c["resets"],
        "stuck_events": c["stuck_events"], "sun_inconsistent": c["sun_inconsistent"],
        "mode_switches": c["mode_switches"], "rows": len(log),
        "seconds": round(time.perf_counter() - t0, 3),
    })
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"{args.log}: {len(log)} rows, filter {args.filter}, grade {grade}, "
          f"Q_dy {tuning.q_dy_rad2_s3:.3g} rad^2/s^3, magnetometer bias "
          f"{'considered' if tuning.consider_mag_bias else 'in R'}; "
          f"read {t_read:.2f} s, filter {t_run:.2f} s")
    if stats is None:
        print("no truth columns: no error statistics")
    else:
        def f(v):
            return "   n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:7.3f}"
        print("attitude error (deg)      max      rms")
        print(f"  whole log            {f(result['max_deg'])}  {f(result['rms_deg'])}")
        print(f"  sun invalid          {f(result['max_deg_sun_invalid'])}  "
              f"{f(result['rms_deg_sun_invalid'])}   ({stats['rows_sun_invalid']} rows)")
    print(f"steps {c['steps']}, rejected {result['rejected']} {c['rejected']}, "
          f"NaN skipped {c['nan_skipped']}, resets {c['resets']}, stuck events {c['stuck_events']}")
    if args.out:
        print(f"wrote {args.out}")
    return 0
