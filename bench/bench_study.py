"""Filter-steps per second: single-run filter vs batched vs batched on 2 worker processes.

A filter-step is one filter advancing by one gyro sample of the ``paper-1000s`` scenario (gyro
10 Hz, magnetometer and sun 1 Hz), including the vector updates on the rows that have them.

    python bench/bench_study.py [--runs 50] [--duration 200]

Rows printed (one run of this script):

* single-run, compiled kernels: :func:`ads.filters.make_filter` (what ``ads estimate`` and the
  flight loop run) stepping one run at a time, for the dynamics-aided filter;
* single-run, numpy equations (``fast=False``): the same filter without Numba;
* batched, filters only: the sweep's batch (11 Q_dy of the dynamics-aided filter + conventional +
  bias-aided over ``--runs`` runs) advanced together in this process, truth already simulated;
* batched end to end, 1 process / 2 worker processes: the same sweep tasks (each simulates its
  runs' truth and runs the batch) through :func:`ads.study.campaign.run_tasks`.
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np


def _cpu_s() -> float:
    """CPU seconds of this process and of its reaped children (the pool workers)."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    ch = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + ch.ru_utime + ch.ru_stime


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=50, help="runs per batch (default 50)")
    ap.add_argument("--duration", type=float, default=200.0, help="seconds per run (default 200)")
    args = ap.parse_args(argv)

    from ads.sim.truth import simulate_batch
    from ads.study import batched as B
    from ads.study.campaign import RunSeed, Task, run_tasks
    from ads.study.sweep import sweep_task

    scn = {"name": "paper-1000s", "tau_Nm": 5e-7, "duration_s": args.duration, "grade": "default"}
    q_grid = tuple(np.logspace(-11, -1, 11))
    specs = (("dynamics", q_grid), ("conventional", (None,)), ("bias-aided", (None,)))
    n_cfg = len(q_grid) + 2
    sim = simulate_batch(B.make_scenario(scn), [RunSeed(1, i).sequence() for i in range(args.runs)])
    K = sim.t.shape[0]
    tuning = B.tuning_for(scn, q_dy_rad2_s3=1e-7)
    rows = []

    from ads.filters import make_filter

    for fast, label in ((True, "single-run, compiled kernels (dynamics)"),
                        (False, "single-run, numpy equations (dynamics)")):
        n_single = 3 if fast else 1
        t0, c0 = time.perf_counter(), _cpu_s()
        for r in range(n_single):
            f = make_filter("dynamics", tuning, fast=fast)
            g, mb, mi, sb, si = (sim.gyro_B[r], sim.mag_B[r], sim.mag_I[r], sim.sun_B[r],
                                 sim.sun_I[r])
            for k in range(K):      # the sample flow of ads.study.batched._feed, nothing recorded
                t = float(sim.t[k])
                f.propagate(t, g[k])
                if sim.mag_row[k]:
                    f.update_mag(t, mb[k], mi[k])
                if sim.sun_row[k]:
                    f.update_sun(t, sb[k], si[k], valid=bool(np.isfinite(sb[k, 0])))
        rows.append((label, n_single * K, time.perf_counter() - t0, _cpu_s() - c0))

    t0, c0 = time.perf_counter(), _cpu_s()
    B.evaluate(scn, 1, range(args.runs), specs, sim=sim)
    rows.append((f"batched, filters only ({n_cfg} configs x {args.runs} runs)", n_cfg * args.runs * K,
                 time.perf_counter() - t0, _cpu_s() - c0))

    # Four tasks of the sweep's batch size, so two workers each get two and the process start-up
    # (about a second: spawn, import numpy and ads) is a small part.
    tasks = [Task(sweep_task, dict(tau_Nm=tau, seed_root=1, run_indices=tuple(range(args.runs)),
                                   specs=specs, scenario=scn), cost=n_cfg * args.runs * K)
             for tau in (1e-7, 5e-7, 1e-6, 2e-6)]
    steps = sum(t.cost for t in tasks)
    for workers in (1, 2):
        t0, c0 = time.perf_counter(), _cpu_s()
        run_tasks(tasks, workers=workers, progress=False)
        rows.append((f"batched end to end (sim + filters), --workers {workers}", steps,
                     time.perf_counter() - t0, _cpu_s() - c0))

    print(f"paper-1000s, {args.duration:g} s runs ({K} gyro steps), {args.runs} runs per batch")
    print(f"{'':58}{'filter-steps':>14}{'wall s':>9}{'steps/s':>11}{'CPU s':>9}"
          f"{'steps/CPU-s':>13}")
    for label, n, el, cpu in rows:
        print(f"{label:58}{n:>14,}{el:>9.2f}{n / el:>11,.0f}{cpu:>9.2f}{n / cpu:>13,.0f}")
    import os

    print(f"(load average at the end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; the "
          f"wall-clock rates are shared with whatever else runs)")
    full = 11 * 3 * 100 * 10000
    rate2 = rows[-1][1] / rows[-1][2]
    rate_cpu = rows[-1][1] / rows[-1][3]
    print(f"\nthe default sweep's dynamics-aided part is {full:,} filter-steps: "
          f"{full / rate2:.0f} s at the --workers 2 wall rate above, {full / rate_cpu / 2:.0f} s "
          f"on two otherwise idle cores at its CPU rate")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
