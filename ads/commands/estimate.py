"""Run one of the paper's filters over a sensor log (CSV contract, docs/conventions.md).

Reads LOG.csv (with or without the optional reference and truth columns), feeds every row to the
filter in time order (the one order of every caller: the gyro first, propagation and in the
dynamics mode the eq.-(7) update, then the magnetometer, then the sun sample of that row), and
writes one estimate row per log row to --out in the estimate CSV (docs/conventions.md):

    t, q_w, q_x, q_y, q_z, w_x, w_y, w_z, bias_x, bias_y, bias_z, dw_x, dw_y, dw_z,
    sigma_att_x, sigma_att_y, sigma_att_z, mode, nis, rejected

``mode``: ``init`` (before the first TRIAD), ``sun`` or ``eclipse`` (the sun judged invalid: for
the hybrid, the 9-state dynamics-aided mode; for the others, which measurement set is in use).
``dw_*``: the running sum of the dynamics-rate corrections since the dynamics model started
(rad/s; see ads.filters.core), empty for the 6-state filters. ``nis``: of the last measurement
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
The study runs either (``ads study ... --consider-mag-bias``).

The spacecraft and its sensors (docs/your-spacecraft.md): with --config FILE, the
``[spacecraft]`` and ``[sensors.*]`` tables of that configuration file (the one ``ads fly``
reads; its other tables are accepted and unused) and its ``[filter]`` (name, q_dy, gate,
consider_mag_bias, gyro_fdir, estimate_mag_bias, estimate_dipole); without it, the description a simulator wrote into the
log's header (``# config.spacecraft...``, ``# config.sensors...`` lines: the sensors and the
body, tuned as for a grade); without either, the named --grade (or the log's ``# grade`` line)
and SNUSAT-1. Flags override the file: --filter, --q-dy, --grade (the sensor noise of that
grade), --consider-mag-bias, --gyro-fdir, --estimate-mag-bias, --estimate-dipole (on). The
sensor rates are the log's (its ``# rates_hz`` line, else its
time column); with --config, ``[sensors.sun] valid_window_s`` must cover 1.5 sun intervals of
the log.

Tuning check: when the NIS of the fused measurements stays outside its chi-square band over a
window (``--nis-window`` updates, default 200; ``ads.tuning_check``), a warning names the
sensor, the window and the direction (noise specs too small or too large) and suggests
``ads tune allan`` on a bench recording or the adaptive tuning.

Q_dy (--q-dy) is a continuous power spectral density of the unmodelled angular acceleration
J^-1 d_tau, in rad^2/s^3 per axis; ||Q_dy|| is its spectral norm (the paper's sweep spans 1e-11
.. 1e-1).
"""

from __future__ import annotations

HELP = "run a filter over a sensor log CSV; write estimates, print attitude errors"



def add_arguments(p) -> None:
    p.add_argument("log", metavar="LOG.csv", help="sensor log in the CSV contract")
    p.add_argument("--filter", default=None,
                   choices=("conventional", "bias-aided", "dynamics", "hybrid", "fused"),
                   help="filter (default: --config's [filter] name, else hybrid; fused: this "
                        "project's gyro + dynamics variant)")
    p.add_argument("--config", metavar="FILE", default=None,
                   help="configuration file (the TOML of ads fly): [spacecraft], [sensors.*], "
                        "[filter]; default: the description in the log's header, if any")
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
                   default=None,
                   help="carry the magnetometer's residual bias as a Schmidt consider block of "
                        "the covariance, R of the white noise (default: on, the consistent filter)")
    p.add_argument("--no-consider-mag-bias", dest="consider_mag_bias", action="store_false",
                   help="fold the magnetometer bias into R as white noise (the paper's form; "
                        "overconfident attitude sigma)")
    p.add_argument("--gyro-fdir", action="store_true",
                   help="gyro fault detection, isolation and recovery (stuck, spike, bias jump, "
                        "whole gyro lost; docs/filters.md)")
    p.add_argument("--estimate-mag-bias", action="store_true",
                   help="estimate the magnetometer bias as states (instead of only considering it)")
    p.add_argument("--estimate-dipole", action="store_true",
                   help="residual magnetic dipole states in the dynamics model (hybrid, dynamics, "
                        "fused)")
    p.add_argument("--adaptive", action="store_true",
                   help="estimate the sun, magnetometer and gyro noise levels online from the "
                        "samples' second differences (bounded; the estimate CSV's noise_* "
                        "columns)")
    p.add_argument("--adaptive-q-dy", action="store_true",
                   help="with --adaptive, Q_dy too, from the gyro-minus-dynamics innovations "
                        "(docs/filters.md: it makes the rate model consistent, not the eclipse "
                        "more accurate)")
    p.add_argument("--nis-window", type=int, default=None, metavar="N",
                   help="updates per window of the tuning check (default: ads.tuning_check.WINDOW, "
                        "200; 0: no check)")
    p.add_argument("--out", default=None, help="write the estimate CSV here")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")


def run(args) -> int:
    import json
    import math
    import time

    import sys

    from ads.estimation import (TruthError, error_stats, log_inputs, rates_from, references,
                                run_log, write_estimates)
    from ads.filters import make_filter
    from ads.sensorlog import SensorLogError, read_log

    t0 = time.perf_counter()
    try:
        log = read_log(args.log)
    except SensorLogError as exc:
        print(f"ads estimate: {exc}", file=sys.stderr)
        return 2
    if len(log) == 0:
        print(f"ads estimate: {args.log}: no data rows", file=sys.stderr)
        return 2
    try:
        rates = rates_from(log.meta, log.t)
        from ads.flight.spacecraft import estimator_setup

        setup = estimator_setup(log, rates, config=args.config, grade=args.grade, q_dy=args.q_dy,
                                consider_mag_bias=args.consider_mag_bias,
                                filter_name=args.filter,
                                options={**{k: True for k in ("gyro_fdir", "estimate_mag_bias",
                                                              "estimate_dipole", "adaptive")
                                            if getattr(args, k, False)},
                                         **({"adapt_q_dy": True} if getattr(args, "adaptive", False)
                                            and getattr(args, "adaptive_q_dy", False) else {})})
        sun_I, mag_I = references(log, args.epoch)
    except ValueError as exc:
        print(f"ads estimate: {exc}" if args.config and str(exc).startswith(args.config)
              else f"ads estimate: {args.log}: {exc}", file=sys.stderr)
        return 2
    tuning, body, filter_name, grade, described = setup
    args.filter = filter_name
    filt = make_filter(args.filter, tuning, body)
    t_read = time.perf_counter() - t0
    rows = run_log(log, filt, sun_I, mag_I)
    t_run = time.perf_counter() - t0 - t_read
    if args.out:
        write_estimates(args.out, log.t, rows, {
            "generator": "ads estimate", "log": args.log, "filter": args.filter, "grade": grade,
            "q_dy_rad2_s3": tuning.q_dy_rad2_s3, "gyro_hz": rates.get("gyro", float("nan")),
            "consider_mag_bias": tuning.consider_mag_bias, "described_by": described,
        })
    c = filt.counters
    try:
        stats = error_stats(log, rows)
    except TruthError as exc:     # the estimates are written; errors against it would lie
        print(f"ads estimate: {exc}", file=sys.stderr)
        return 2
    from ads.tuning_check import WINDOW, check_nis

    window = WINDOW if args.nis_window is None else args.nis_window
    fit = (check_nis(log_inputs(log, sun_I, mag_I)[1], rows, log.t, window=window,
                     adaptive_available=hasattr(args, "adaptive"))
           if window else None)
    result = {"filter": args.filter, "grade": grade, "q_dy": tuning.q_dy_rad2_s3,
              "consider_mag_bias": tuning.consider_mag_bias, "described_by": described,
              "inertia_kg_m2": body.J.tolist(),
              "tuning_check": None if fit is None else fit.as_dict()}
    keys = ("max_deg", "rms_deg", "max_deg_sun_invalid", "rms_deg_sun_invalid")
    for k in keys:
        v = stats[k] if stats else float("nan")
        result[k] = None if v != v else v
    result.update({
        "rejected": sum(c["rejected"].values()), "steps": c["steps"],
        "rejected_by_sensor": dict(c["rejected"]), "invalid": dict(c["invalid"]),
        "time_skipped": c["time_skipped"], "resets": c["resets"], "gaps": c["gaps"],
        "numeric": c["numeric"], "stuck_events": c["stuck_events"],
        "sun_inconsistent": c["sun_inconsistent"], "mode_switches": c["mode_switches"],
        "rows": len(log), "truth_rows_skipped": stats["truth_rows_skipped"] if stats else 0,
        "backend": filt.backend, "seconds": round(time.perf_counter() - t0, 3),
    })
    if tuning.adaptive:         # the levels in use at the end, as the configuration's keys
        ns = filt.noise_scale
        result["adapted"] = {
            "sensors.sun.noise_rad": tuning.sun_sigma_rad * ns[0],
            "sensors.mag.noise_T": tuning.mag_sigma_T * ns[1],
            "sensors.gyro.arw_rad_sqrt_s": tuning.gyro_arw_rad_sqrt_s * ns[2],
            "sensors.gyro.rrw_rad_s_sqrt_s": tuning.gyro_rrw_rad_s_sqrt_s * filt.rrw_scale}
        scale = dict(zip(result["adapted"], (*ns, filt.rrw_scale)))
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"{args.log}: {len(log)} rows, filter {args.filter}, sensors and spacecraft: "
          f"{described}")
    magb = ("estimated" if tuning.estimate_mag_bias
            else "considered" if tuning.consider_mag_bias else "in R")
    print(f"  grade {grade}, "
          f"Q_dy {tuning.q_dy_rad2_s3:.3g} rad^2/s^3, magnetometer bias {magb}"
          f"{', noise adaptive' if tuning.adaptive else ''}; "
          f"read {t_read:.2f} s, filter {t_run:.2f} s ({filt.backend})")
    if stats is None:
        print("no truth columns: no error statistics")
    else:
        def f(v):
            return "   n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:7.3f}"
        print("attitude error (deg)      max      rms")
        print(f"  whole log            {f(result['max_deg'])}  {f(result['rms_deg'])}")
        print(f"  sun invalid          {f(result['max_deg_sun_invalid'])}  "
              f"{f(result['rms_deg_sun_invalid'])}   ({stats['rows_sun_invalid']} rows)")
        if stats["truth_rows_skipped"]:
            print(f"  {stats['truth_rows_skipped']} rows without a finite truth quaternion "
                  f"skipped")
    print(f"steps {c['steps']}, rejected {result['rejected']} {c['rejected']}, "
          f"invalid {c['invalid']}, resets {c['resets']}, gaps {c['gaps']}, "
          f"numeric {c['numeric']}, stuck events {c['stuck_events']}")
    if fit is not None:
        for line in fit.lines():
            print(line)
    if tuning.adaptive:
        print("adapted noise at the end of the log (the value in use, its ratio to the configured):")
        for k, v in result["adapted"].items():
            print(f"  {k} = {v:.4g}   ({scale[k]:.3f}x)"
                  + ("" if k != "sensors.gyro.rrw_rad_s_sqrt_s" or tuning.estimate_mag_bias
                     else "   (not adapted: the magnetometer bias is not estimated)"))
    if args.out:
        print(f"wrote {args.out}")
    return 0
