"""Another spacecraft and other sensors through the study: the filter with the right noise specs
and with specs 3x off either way, over seeds of the one-orbit scenario.

    python bench/bench_own_spacecraft.py [--config docs/examples/cubesat-3u.toml] [--runs 16]
                                         [--duration S] [--filter hybrid] [--json]

The truth simulator flies the configuration's spacecraft (its inertia tensor, products of
inertia included, and residual dipole) with the configuration's sensors (noise, rates, sun
heads). The filter is tuned as ``ads estimate --config`` tunes it (``ads.flight.app
.filter_tuning`` of the same file, the [spacecraft] tensor in its dynamics model), then with
every noise spec (gyro ARW and RRW, magnetometer noise and residual bias, sun noise) multiplied
by 1/3 and by 3, without and with adaptive noise (``adaptive``: the white-noise levels estimated
online; the scaled residual-bias prior stays as given); and, for comparison, the right specs with SNUSAT-1's diagonal J in the dynamics
model instead of the configured tensor (what the filter ran before the [spacecraft] table).
Prints eclipse max / RMS attitude error (deg) per tuning: the mean over the
runs of each run's max and RMS, and the max over the runs. Runs are the campaign's seeds
(``RunSeed(2016, i)``), simulated once and shared by the three tunings (one batch).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SCALED = ("gyro_arw_rad_sqrt_s", "gyro_rrw_rad_s_sqrt_s", "gyro_dyn_sigma_rad_s",
          "sun_sigma_rad", "mag_sigma_T", "mag_bias_sigma_T")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(REPO / "docs/examples/cubesat-3u.toml"))
    p.add_argument("--runs", type=int, default=16)
    p.add_argument("--seed", type=int, default=2016)
    p.add_argument("--duration", type=float, default=None, help="shorter than one orbit (s)")
    p.add_argument("--filter", default="hybrid")
    p.add_argument("--json", action="store_true")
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
    fields = {f.name for f in dataclasses.fields(right)} - {"consider_mag_bias"}
    out = {"config": args.config, "runs": args.runs, "filter": args.filter,
           "inertia_kg_m2": body.J.tolist(), "eclipse_s": float(sim.eclipse[0].sum() / sim.scenario.gyro_hz),
           "duration_s": float(sim.scenario.duration_s), "sim_s": round(t_sim, 1), "tunings": {}}
    from ads.config import SNUSAT1

    for label, k, sc, ad in (("right specs", 1.0, body, False), ("specs / 3", 1 / 3, body, False),
                             ("specs x 3", 3.0, body, False), ("SNUSAT-1 J", 1.0, SNUSAT1, False),
                             ("adaptive, specs / 3", 1 / 3, body, True),
                             ("adaptive, specs x 3", 3.0, body, True)):
        tu = dataclasses.replace(right, adaptive=ad, **{f: getattr(right, f) * k for f in SCALED})
        over = {f: getattr(tu, f) for f in fields}
        t1 = time.perf_counter()
        res = batched.evaluate(scn, args.seed, range(args.runs), [(args.filter, (None,))],
                               sim=sim, tuning_overrides=over, spacecraft=sc,
                               consider_mag_bias=tu.consider_mag_bias)[args.filter]
        mx, rms = res["max_deg"][0], res["rms_deg"][0]
        out["tunings"][label] = {
            "scale": k, "max_deg_mean": float(np.mean(mx)), "max_deg_worst": float(np.max(mx)),
            "rms_deg_mean": float(np.mean(rms)), "rms_deg_worst": float(np.max(rms)),
            "resets": int(np.sum(res["resets"])), "rejected": int(np.sum(res["rejected"])),
            "seconds": round(time.perf_counter() - t1, 1)}
    if args.json:
        json.dump(out, sys.stdout, indent=1)
        sys.stdout.write("\n")
        return 0
    print(f"{args.config}: {args.filter}, {args.runs} runs of one orbit "
          f"({out['duration_s']:.0f} s, eclipse {out['eclipse_s']:.0f} s), simulated in {t_sim:.0f} s")
    print(f"{'tuning':<21}{'eclipse max (deg)':>20}{'eclipse RMS (deg)':>20}{'resets':>8}{'rejected':>10}")
    print(f"{'':<21}{'mean / worst':>20}{'mean / worst':>20}")
    for label, r in out["tunings"].items():
        print(f"{label:<21}{r['max_deg_mean']:>11.3f} / {r['max_deg_worst']:<6.3f}"
              f"{r['rms_deg_mean']:>11.3f} / {r['rms_deg_worst']:<6.3f}{r['resets']:>8}{r['rejected']:>10}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
