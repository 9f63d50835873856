"""Section 4.2 of the paper: one orbit of the Table 1 orbit with real eclipse (Figs. 8-9).

The ``orbit`` scenario of :mod:`ads.sim.scenarios` (5493 s, conical eclipse at beta ~ 0, the
grade's five sun heads with the blind zone around -X, IGRF, the four physical torques; gyro
20 Hz, magnetometer and sun 10 Hz). One run is a long single time series at 20 Hz, which the
single-run filter of :mod:`ads.filters` (the flight code itself, sample by sample) runs well,
so this study runs it one run at a time (``--runs N`` spreads runs over ``--workers``); the
batched form is for the many-run campaigns.

Metrics per filter: max and RMS of the attitude error (deg) and of the rate error norm (deg/s)
over the eclipse rows (``SimResult.eclipse``) and over the sunlit rows.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from ads.rotations import attitude_error_angle
from ads.study import batched
from ads.study.campaign import RunSeed, Task, archive_record, run_tasks

ORBIT_FILTERS = ("conventional", "dynamics", "hybrid")


def orbit_task(seed_root: int, run: int, filters: tuple, q_dy: float | None, grade: str,
               keep_series: bool = True, duration_s: float | None = None,
               consider_mag_bias: bool = True, scenario_extra: dict | None = None) -> dict:
    """Simulate run ``run`` of the orbit scenario and run each filter over it (single-run).

    ``duration_s``: shorten the orbit (tests); None: the scenario's one orbit.
    ``scenario_extra``: more scenario fields (``ads study orbit --config``: the spacecraft and
    the sensors, as plain dicts, and their rates); the filters get that spacecraft.
    """
    from ads.sim.truth import simulate

    scn = {"name": "orbit", "grade": grade, **(scenario_extra or {})}
    if duration_s is not None:
        scn["duration_s"] = float(duration_s)
    sim1 = simulate(batched.make_scenario(scn), RunSeed(seed_root, run).sequence(), keep_heads=False)
    # run_single indexes a run axis: give the single run one.
    sim = _with_run_axis(sim1)
    over = {} if q_dy is None else {"q_dy_rad2_s3": float(q_dy)}
    tuning = batched.tuning_for(scn, consider_mag_bias=consider_mag_bias, **over)
    ecl = np.asarray(sim1.eclipse, dtype=bool)
    out = {"t": sim1.t, "eclipse": ecl, "filters": {}}
    for name in filters:
        t0 = time.perf_counter()
        q, w, _, sig, f = batched.run_single(name, tuning, sim, 0,
                                             spacecraft=sim1.scenario.spacecraft)
        el = time.perf_counter() - t0
        err = np.degrees(attitude_error_angle(sim1.q_ib, q))
        werr = np.degrees(np.linalg.norm(w - sim1.omega_B, axis=-1))
        res = {"elapsed_s": el, "steps": int(sim1.t.size)}
        for tag, m in (("eclipse", ecl), ("sun", ~ecl)):
            if m.any():
                res[f"max_deg_{tag}"] = float(np.nanmax(err[m]))
                res[f"rms_deg_{tag}"] = float(np.sqrt(np.nanmean(err[m] ** 2)))
                res[f"max_rate_err_deg_s_{tag}"] = float(np.nanmax(werr[m]))
                res[f"rms_rate_err_deg_s_{tag}"] = float(np.sqrt(np.nanmean(werr[m] ** 2)))
        res["rejected"] = {k: int(v) for k, v in f.counters["rejected"].items()}
        res["resets"] = int(f.counters["resets"])
        if keep_series:
            res["err_deg"] = err
            res["werr_deg_s"] = werr
        out["filters"][name] = res
    return out


class _RunAxis:
    """A view of a single-run :class:`SimResult` with a leading run axis of length 1."""

    def __init__(self, sim):
        self._sim = sim

    def __getattr__(self, name):
        v = getattr(self._sim, name)
        if name in ("gyro_B", "mag_B", "sun_B", "sun_I", "mag_I", "q_ib", "omega_B", "eclipse"):
            return np.asarray(v)[None]
        return v


def _with_run_axis(sim):
    return _RunAxis(sim)


def run_orbit(n_runs: int = 1, seed_root: int = 2016, filters=ORBIT_FILTERS, q_dy=None,
              grade: str = "default", workers: int = 1, dask_address=None, progress=True,
              consider_mag_bias: bool = True, scenario_extra: dict | None = None) -> list:
    tasks = [Task(orbit_task, dict(seed_root=seed_root, run=i, filters=tuple(filters), q_dy=q_dy,
                                   grade=grade, keep_series=(i == 0),
                                   consider_mag_bias=consider_mag_bias,
                                   scenario_extra=scenario_extra),
                  cost=len(filters) * 109860, label=f"run {i}") for i in range(n_runs)]
    return run_tasks(tasks, workers=workers, dask_address=dask_address, progress=progress,
                     desc="orbit")


def summary(results: list) -> dict:
    """Mean over runs of each metric, per filter."""
    out = {}
    for name in results[0]["filters"]:
        keys = [k for k, v in results[0]["filters"][name].items() if isinstance(v, float)]
        out[name] = {k: float(np.mean([r["filters"][name][k] for r in results])) for k in keys}
        out[name]["n_runs"] = len(results)
        out[name]["rejected"] = results[0]["filters"][name]["rejected"]
    return out


def write_figures(first: dict, out_dir: Path) -> dict:
    from ads.study import plots

    out_dir = Path(out_dir)
    t, ecl = first["t"], first["eclipse"]
    errs = {n: r["err_deg"] for n, r in first["filters"].items()}
    werrs = {n: r["werr_deg_s"] for n, r in first["filters"].items()}
    return {
        "fig8": plots.orbit_error_figure(out_dir / "fig8_orbit_attitude_error.png", t, errs, ecl,
                                         "attitude error (deg)",
                                         "Fig. 8: attitude error over one orbit"),
        "fig9": plots.orbit_error_figure(out_dir / "fig9_orbit_rate_error.png", t, werrs, ecl,
                                         "angular velocity error, 10 s RMS (deg/s)",
                                         "Fig. 9: angular velocity error over one orbit",
                                         rms_window=200),
    }


def run_cli(args) -> int:
    t0 = time.perf_counter()
    extra = getattr(args, "scenario_extra", None)
    results = run_orbit(args.runs, args.seed, ORBIT_FILTERS, args.q_dy, args.grade, args.workers,
                        args.dask, progress=not args.no_progress,
                        consider_mag_bias=args.consider_mag_bias, scenario_extra=extra)
    elapsed = time.perf_counter() - t0
    summ = summary(results)
    first = results[0]
    ecl = first["eclipse"]
    dt = float(first["t"][1] - first["t"][0])
    info = {"eclipse_s": float(ecl.sum() * dt), "duration_s": float(first["t"][-1] + dt),
            "q_dy": args.q_dy if args.q_dy is not None else batched.tuning_for(
                {"name": "orbit", "grade": args.grade, **(extra or {})}).q_dy_rad2_s3}
    if args.out:
        out_dir = Path(args.out)
        out_dir.mkdir(parents=True, exist_ok=True)
        paths = write_figures(first, out_dir)
        rec = archive_record(command="ads study " + " ".join(sys.argv[2:]),
                             params=dict(scenario="orbit", grade=args.grade, filters=ORBIT_FILTERS,
                                         scenario_extra=extra, config=getattr(args, "config", None),
                                         n_runs=args.runs, seed_root=args.seed, **info),
                             root_seed=args.seed, n_runs=args.runs, results=summ,
                             timing_s=elapsed)
        (out_dir / "campaign.json").write_text(json.dumps(rec))
        print(f"wrote {', '.join(str(p) for p in paths.values())}, {out_dir / 'campaign.json'}",
              file=sys.stderr)
    if args.json:
        json.dump({"params": info, "elapsed_s": round(elapsed, 2), "results": summ},
                  sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        print(f"one orbit ({info['duration_s']:.0f} s, eclipse {info['eclipse_s']:.0f} s), "
              f"{args.runs} run(s), Q_dy = {info['q_dy']:.3g} rad^2/s^3")
        print(f"{'filter':<14}{'max/rms att eclipse (deg)':>28}{'max/rms att sun':>20}"
              f"{'rms rate err ecl (deg/s)':>26}")
        for name, r in summ.items():
            print(f"{name:<14}{r.get('max_deg_eclipse', float('nan')):>14.3f}/"
                  f"{r.get('rms_deg_eclipse', float('nan')):<13.3f}"
                  f"{r.get('max_deg_sun', float('nan')):>10.3f}/{r.get('rms_deg_sun', float('nan')):<9.3f}"
                  f"{r.get('rms_rate_err_deg_s_eclipse', float('nan')):>20.4f}")
    return 0
