"""Another spacecraft and other sensors through the study: the filter with the right noise specs
and with specs 3x off either way, over seeds of the one-orbit scenario.

    python bench/bench_own_spacecraft.py [--config docs/examples/cubesat-3u.toml] [--runs 16]
                                         [--estimate-mag-bias] [--duration S] [--filter hybrid]
                                         [--json]
                                         [--nees-every S] [--nees-from S] [--save FILE]

The truth simulator flies the configuration's spacecraft (its inertia tensor, products of
inertia included, and residual dipole) with the configuration's sensors (noise, rates, sun
heads). The filter is tuned as ``ads estimate --config`` tunes it (``ads.flight.app
.filter_tuning`` of the same file, the [spacecraft] tensor in its dynamics model), then with
every noise spec (gyro ARW and RRW, magnetometer noise and residual bias, sun noise) multiplied
by 1/3 and by 3, without and with adaptive noise (``adaptive``: the white-noise levels estimated
online; the scaled residual-bias prior stays as given); and, for comparison, the right specs
with SNUSAT-1's diagonal J in the dynamics model instead of the configured tensor (what the
filter ran before the [spacecraft] table). The last three rows are adaptive from the right
specs, and from only the white-noise specs (``WHITE``: ARW, sun and magnetometer noise) 3x off:
what the adaptation can and cannot correct.
Prints eclipse max / RMS attitude error (deg) per tuning: the mean over the
runs of each run's max and RMS, and the max over the runs. Runs are the campaign's seeds
(``RunSeed(2016, i)``), simulated once and shared by every tuning.

Then the consistency of each tuning: the NEES of ``[dtheta, dbias]`` (6 dof) and of ``dtheta``
alone (3 dof) of every run against the truth every ``--nees-every`` seconds from
``--nees-from`` on; at each time the mean over the N runs, against the two-sided 95 % band of a
chi-square of N * dof degrees of freedom divided by N (the band of tests/ads
/test_filters_beyond.py). Per tuning, separately over the sunlit and the eclipse times: the
median of those means, and the share of times inside the band and above it (above:
overconfident, the covariance smaller than the error; below: pessimistic).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy import stats

REPO = Path(__file__).resolve().parents[1]
#: the white-noise specs (what adaptive noise estimates) and the bias-type ones (what it does not)
WHITE = ("gyro_arw_rad_sqrt_s", "gyro_dyn_sigma_rad_s", "sun_sigma_rad", "mag_sigma_T")
SCALED = WHITE + ("gyro_rrw_rad_s_sqrt_s", "mag_bias_sigma_T")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(REPO / "docs/examples/cubesat-3u.toml"))
    p.add_argument("--runs", type=int, default=16)
    p.add_argument("--seed", type=int, default=2016)
    p.add_argument("--duration", type=float, default=None, help="shorter than one orbit (s)")
    p.add_argument("--filter", default="hybrid")
    p.add_argument("--estimate-mag-bias", action="store_true",
                   help="estimate the magnetometer bias (every tuning)")
    p.add_argument("--nees-every", type=float, default=10.0, help="NEES time step (s)")
    p.add_argument("--nees-from", type=float, default=100.0, help="first NEES time (s)")
    p.add_argument("--json", action="store_true", help="the results as JSON on stdout")
    p.add_argument("--save", default=None, help="also write the results as JSON to this file")
    args = p.parse_args(argv)

    from ads.flight import config as fc
    from ads.flight.app import filter_tuning
    from ads.flight.spacecraft import sensor_suite, spacecraft_spec
    from ads.sim.truth import simulate_batch
    from ads.study import batched
    from ads.study.campaign import RunSeed

    cfg = fc.load(args.config)
    suite = sensor_suite(cfg)
    body = spacecraft_spec(cfg)
    scn = {"name": "orbit", "spacecraft": body, "sensors": suite, "gyro_hz": suite.gyro.rate_hz,
           "mag_hz": suite.mag.rate_hz, "sun_hz": suite.sun.rate_hz}
    if args.duration:
        scn["duration_s"] = args.duration
    t0 = time.perf_counter()
    sim = simulate_batch(batched.make_scenario(scn),
                         [RunSeed(args.seed, i).sequence() for i in range(args.runs)])
    t_sim = time.perf_counter() - t0
    right = filter_tuning(cfg)
    if args.estimate_mag_bias:
        right = dataclasses.replace(right, estimate_mag_bias=True)
    t = np.asarray(sim.t)
    nees_rows = np.unique(np.searchsorted(t, np.arange(args.nees_from, t[-1], args.nees_every)))
    nees_rows = nees_rows[nees_rows < t.size]
    ecl = np.asarray(sim.eclipse, bool)[:, nees_rows]
    if not np.all(ecl == ecl[0]):
        raise SystemExit("the runs' eclipses differ: the sun/eclipse split needs one timeline")
    ecl = ecl[0]
    bands = {dof: tuple(float(b) for b in stats.chi2.ppf([0.025, 0.975], dof * args.runs)
                        / args.runs) for dof in (6, 3)}
    fields = {f.name for f in dataclasses.fields(right)} - {"consider_mag_bias"}
    out = {"config": args.config, "runs": args.runs, "filter": args.filter,
           "estimate_mag_bias": right.estimate_mag_bias,
           "inertia_kg_m2": body.J.tolist(), "eclipse_s": float(sim.eclipse[0].sum() / sim.scenario.gyro_hz),
           "duration_s": float(sim.scenario.duration_s), "sim_s": round(t_sim, 1),
           "nees": {"every_s": args.nees_every, "from_s": args.nees_from,
                    "times_sun": int((~ecl).sum()), "times_eclipse": int(ecl.sum()),
                    "band_95_6dof": bands[6], "band_95_3dof": bands[3]}, "tunings": {}}
    from ads.config import SNUSAT1

    for label, k, sc, ad, which in (
            ("right specs", 1.0, body, False, SCALED), ("specs / 3", 1 / 3, body, False, SCALED),
            ("specs x 3", 3.0, body, False, SCALED), ("SNUSAT-1 J", 1.0, SNUSAT1, False, SCALED),
            ("adaptive, specs / 3", 1 / 3, body, True, SCALED),
            ("adaptive, specs x 3", 3.0, body, True, SCALED),
            ("adaptive, right", 1.0, body, True, SCALED),
            ("adaptive, white / 3", 1 / 3, body, True, WHITE),
            ("adaptive, white x 3", 3.0, body, True, WHITE)):
        tu = dataclasses.replace(right, adaptive=ad, **{f: getattr(right, f) * k for f in which})
        over = {f: getattr(tu, f) for f in fields}
        t1 = time.perf_counter()
        res = batched.evaluate(scn, args.seed, range(args.runs), [(args.filter, (None,))],
                               sim=sim, tuning_overrides=over, spacecraft=sc,
                               consider_mag_bias=tu.consider_mag_bias,
                               nees_rows=nees_rows)[args.filter]
        mx, rms = res["max_deg"][0], res["rms_deg"][0]
        out["tunings"][label] = {
            "scale": k, "max_deg_mean": float(np.mean(mx)), "max_deg_worst": float(np.max(mx)),
            "rms_deg_mean": float(np.mean(rms)), "rms_deg_worst": float(np.max(rms)),
            "resets": int(np.sum(res["resets"])), "rejected": int(np.sum(res["rejected"])),
            "nees": _consistency(res["nees"][0], res["nees_att"][0], ecl, bands),
            "seconds": round(time.perf_counter() - t1, 1)}
    if args.save:
        Path(args.save).write_text(json.dumps(out, indent=1) + "\n")
    if args.json:
        json.dump(out, sys.stdout, indent=1)
        sys.stdout.write("\n")
        return 0
    print(f"{args.config}: {args.filter}"
          f"{' (magnetometer bias estimated)' if right.estimate_mag_bias else ''}, {args.runs} runs of one orbit "
          f"({out['duration_s']:.0f} s, eclipse {out['eclipse_s']:.0f} s), simulated in {t_sim:.0f} s")
    print(f"{'tuning':<21}{'eclipse max (deg)':>20}{'eclipse RMS (deg)':>20}{'resets':>8}{'rejected':>10}")
    print(f"{'':<21}{'mean / worst':>20}{'mean / worst':>20}")
    for label, r in out["tunings"].items():
        print(f"{label:<21}{r['max_deg_mean']:>11.3f} / {r['max_deg_worst']:<6.3f}"
              f"{r['rms_deg_mean']:>11.3f} / {r['rms_deg_worst']:<6.3f}{r['resets']:>8}{r['rejected']:>10}")
    nn = out["nees"]
    print(f"\nNEES, mean of the {args.runs} runs every {args.nees_every:g} s from {args.nees_from:g} s "
          f"({nn['times_sun']} sunlit times, {nn['times_eclipse']} in eclipse); 95 % band "
          f"[{bands[6][0]:.2f}, {bands[6][1]:.2f}] for att+bias (6 dof), "
          f"[{bands[3][0]:.2f}, {bands[3][1]:.2f}] for att (3 dof)")
    print(f"{'':<21}" + "".join(f"{h:>22}" for h in ("sun, att+bias", "sun, att",
                                                         "eclipse, att+bias", "eclipse, att")))
    print(f"{'tuning':<21}" + f"{'median  in / above':>22}" * 4)
    for label, r in out["tunings"].items():
        cells = [r["nees"][w][d] for w in ("sun", "eclipse") for d in ("att_bias", "att")]
        print(f"{label:<21}" + "".join(f"{c['median']:>10.2f} {100 * c['inside']:>4.0f}% / "
                                       f"{100 * c['above']:>3.0f}%" for c in cells))
    return 0


def _consistency(nees6, nees3, ecl, bands) -> dict:
    """Per window (sun, eclipse) and error (att_bias 6 dof, att 3 dof): the median over the
    window's times of the mean NEES over the runs, and the share of times inside and above the
    band; ``left_out``: how many (run, time) pairs had no estimate (a run not initialised, or
    re-initialising after a reset), left out of that time's mean. ``nees6``, ``nees3``: (runs,
    times); a time at which no run has an estimate counts as above the band. NaN figures for a
    window with no times."""
    out = {}
    for w, m in (("sun", ~ecl), ("eclipse", ecl)):
        out[w] = {}
        for d, v, dof in (("att_bias", nees6, 6), ("att", nees3, 3)):
            lo, hi = bands[dof]
            v = v[:, m]
            if v.size == 0 or np.all(np.isnan(v)):
                out[w][d] = dict.fromkeys(("median", "inside", "above", "below", "min", "max"),
                                          float("nan")) | {"left_out": int(v.size)}
                continue
            mean = np.nanmean(np.where(np.isnan(v).all(axis=0), np.inf, v), axis=0)
            out[w][d] = {"median": float(np.median(mean)), "left_out": int(np.isnan(v).sum()),
                         "inside": float(np.mean((mean >= lo) & (mean <= hi))),
                         "above": float(np.mean(mean > hi)), "below": float(np.mean(mean < lo)),
                         "min": float(mean.min()), "max": float(mean.max())}
    return out


if __name__ == "__main__":
    sys.exit(main())
