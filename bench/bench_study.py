"""Filter-steps per CPU-second of the study: one run at a time, a batch, and batches on workers.

A filter-step is one filter advancing by one gyro sample of the ``paper-1000s`` scenario (gyro
10 Hz, magnetometer and sun 1 Hz), including the vector updates on the rows that have them.

    python bench/bench_study.py [--runs 50] [--duration 200] [--baseline REV] [--repeat R]

Rows printed (one run of this script):

* single-run: :class:`ads.filters.AttitudeFilter` fed sample by sample (what the flight loop
  does), compiled core and numpy path, for the dynamics-aided filter;
* batched, filters only: the sweep's batch (11 Q_dy of the dynamics-aided filter + conventional +
  bias-aided over ``--runs`` runs) through :class:`ads.filters.BatchedFilter` (one compiled call
  per block of rows), truth already simulated, metrics included;
* batched end to end, 1 process / 2 worker processes: the same sweep tasks (each simulates its
  runs' truth and runs the batch) through :func:`ads.study.campaign.run_tasks`.

The filters run in the paper's form (no consider block), as the baseline revision's did, so the
two columns time the same work. ``--baseline REV`` runs this benchmark as it was at revision REV
(same machine, same session) and prints its rates beside. ``--repeat R`` measures R rounds, each
of ours followed by the baseline's, and prints each row's median round: the speed of these
shared machines drifts by a fifth within minutes (the batched row read 619,000, 711,000 and
847,000 steps per CPU-second in three runs of one half hour), so a ratio of one round each,
taken minutes apart, can move by as much; the spread of the per-round ratios is printed too.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import time

import numpy as np


def _cpu_s() -> float:
    """CPU seconds of this process and of its reaped children (the pool workers)."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    ch = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + ch.ru_utime + ch.ru_stime


KEYS = (("single-run, compiled", "single"), ("single-run, numpy", "single_np"),
        ("batched, filters only", "batched"), ("--workers 1", "w1"), ("--workers 2", "w2"))


def parse(text: str) -> dict:
    """``{key: (steps/s, steps/CPU-s)}`` from the table this script (any revision) prints."""
    out = {}
    for line in text.splitlines():
        for label, key in KEYS:
            if label in line:
                nums = re.findall(r"[\d,]+\.?\d*", line.split(")")[-1] if "(" in line else line)
                vals = [float(v.replace(",", "")) for v in nums if v.replace(",", "").replace(".", "").isdigit()]
                if len(vals) >= 5:
                    out[key] = (vals[-3], vals[-1])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=50, help="runs per batch (default 50)")
    ap.add_argument("--duration", type=float, default=200.0, help="seconds per run (default 200)")
    ap.add_argument("--baseline", metavar="REV", default=None,
                    help="also run this benchmark at git revision REV and print it beside")
    ap.add_argument("--repeat", type=int, default=1,
                    help="rounds (ours, then the baseline's), each row's median printed")
    args = ap.parse_args(argv)

    from ads.filters import backend as fb
    from ads.filters import warm_up
    from ads.sim.truth import simulate_batch
    from ads.study import batched as B
    from ads.study.campaign import RunSeed, Task, run_tasks
    from ads.study.sweep import sweep_task

    if "compiled" in fb.available():
        warm_up()
    scn = {"name": "paper-1000s", "tau_Nm": 5e-7, "duration_s": args.duration, "grade": "default"}
    q_grid = tuple(np.logspace(-11, -1, 11))
    specs = (("dynamics", q_grid), ("conventional", (None,)), ("bias-aided", (None,)))
    n_cfg = len(q_grid) + 2
    sim = simulate_batch(B.make_scenario(scn), [RunSeed(1, i).sequence() for i in range(args.runs)])
    K = sim.t.shape[0]
    tuning = B.tuning_for(scn, q_dy_rad2_s3=1e-7)
    def one_round():
        rows = []
        for be in fb.available():
            n_single = 3 if be == "compiled" else 1
            label = f"single-run, {be} (dynamics, sample by sample)"
            t0, c0 = time.perf_counter(), _cpu_s()
            for r in range(n_single):
                B.run_single("dynamics", tuning, sim, r, backend=be)
            rows.append((label, n_single * K, time.perf_counter() - t0, _cpu_s() - c0))

        t0, c0 = time.perf_counter(), _cpu_s()
        B.evaluate(scn, 1, range(args.runs), specs, sim=sim, consider_mag_bias=False)
        rows.append((f"batched, filters only ({n_cfg} configs x {args.runs} runs)",
                     n_cfg * args.runs * K, time.perf_counter() - t0, _cpu_s() - c0))

        # Four tasks of the sweep's batch size, so two workers each get two.
        tasks = [Task(sweep_task, dict(tau_Nm=tau, seed_root=1, run_indices=tuple(range(args.runs)),
                                       specs=specs, scenario=scn, consider_mag_bias=False),
                      cost=n_cfg * args.runs * K)
                 for tau in (1e-7, 5e-7, 1e-6, 2e-6)]
        steps = sum(t.cost for t in tasks)
        for workers in (1, 2):
            t0, c0 = time.perf_counter(), _cpu_s()
            run_tasks(tasks, workers=workers, progress=False)
            rows.append((f"batched end to end (sim + filters), --workers {workers}", steps,
                         time.perf_counter() - t0, _cpu_s() - c0))
        return rows

    rounds, bases = [], []
    for _ in range(max(1, args.repeat)):
        rounds.append(one_round())
        if args.baseline:
            import baseline as bl  # bench/baseline.py (the script's own directory is on sys.path)

            bases.append(parse(bl.run(args.baseline, "bench_study.py",
                                      ["--runs", str(args.runs), "--duration",
                                       str(args.duration)])))
    # each row: the round at its median rate per CPU-second (wall and CPU of that round)
    rows = []
    for i in range(len(rounds[0])):
        got = sorted((r[i] for r in rounds), key=lambda row: row[1] / row[3])
        rows.append(got[(len(got) - 1) // 2])
    base = {}
    for key in {k for b in bases for k in b}:
        vals = sorted(b[key][1] for b in bases if key in b)
        base[key] = vals[(len(vals) - 1) // 2]

    def key_of(label):
        return next((k for lab, k in KEYS if lab in label), None)

    spread = {}
    if len(bases) > 1:
        for i, row in enumerate(rows):
            k = key_of(row[0])
            rs = [(r[i][1] / r[i][3]) / b[k][1] for r, b in zip(rounds, bases) if k in b]
            if rs:
                spread[k] = (min(rs), max(rs))
    print(f"paper-1000s, {args.duration:g} s runs ({K} gyro steps), {args.runs} runs per batch"
          + (f"; median of {len(rounds)} rounds" if len(rounds) > 1 else ""))
    head = (f"{'':58}{'filter-steps':>14}{'wall s':>9}{'steps/s':>11}{'CPU s':>9}"
            f"{'steps/CPU-s':>13}")
    if base:
        head += f"  | {args.baseline}: {'steps/CPU-s':>12}{'ratio':>8}"
        if spread:
            head += f"{'rounds':>14}"
    print(head)
    for label, n, el, cpu in rows:
        line = f"{label:58}{n:>14,}{el:>9.2f}{n / el:>11,.0f}{cpu:>9.2f}{n / cpu:>13,.0f}"
        key = key_of(label)
        if base and key in base:
            old = base[key]
            line += f"  | {'':>{len(args.baseline) + 1}s}{old:>12,.0f}{(n / cpu) / old:7.1f}x"
            if key in spread:
                line += f"{spread[key][0]:>8.1f}-{spread[key][1]:.1f}x"
        print(line)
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
