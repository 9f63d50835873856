"""``ads study variants``: the estimation beyond the paper against the paper's filters.

One orbit of the ``orbit`` scenario (Table 1 orbit, conical eclipse, IGRF, the four physical
torques: gravity gradient, a residual dipole of 1e-2 A m^2 in a random body direction per run,
drag, solar pressure), ``--runs`` seeds (default 16), for each gyro grade of ``--grades``
(default: the industrial MEMS default and the low-cost consumer grade). Filters: the
conventional MEKF, the paper's hybrid and the hybrid with the options of the filter core
(:data:`ads.study.batched.VARIANTS`): residual-dipole states in the dynamics model
(``hybrid+dipole``), magnetometer-bias states (``hybrid+magb``), both (``hybrid+both``), and the
gyro FDIR (``hybrid+fdir``, which on fault-free data should change nothing).

All filters see the very same simulated runs (paired), in the flight configuration (the
magnetometer-bias consider block where the bias is not estimated). Metrics per run over the
eclipse rows: max and RMS of the attitude error (deg); the table gives their mean over the
runs, and the paired difference against the paper's hybrid with its standard error.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from ads.study import batched
from ads.study.campaign import RunSeed, Task, archive_record, run_tasks

FILTERS = ("conventional", "hybrid", "hybrid+dipole", "hybrid+magb", "hybrid+both", "hybrid+fdir")
GRADES = ("default", "low-cost")
REFERENCE = "hybrid"


def variants_task(grade: str, seed_root: int, runs: list, filters: tuple,
                  duration_s: float | None = None) -> dict:
    """Simulate ``runs`` of the orbit scenario at ``grade`` once; every filter over them."""
    scn = {"name": "orbit", "grade": grade}
    if duration_s is not None:
        scn["duration_s"] = float(duration_s)
    from ads.sim.truth import simulate_batch

    sim = simulate_batch(batched.make_scenario(scn), [RunSeed(seed_root, i).sequence()
                                                      for i in runs])
    n_ecl = np.asarray(sim.eclipse, dtype=bool).sum(axis=1)
    if np.any(n_ecl == 0):
        raise ValueError(f"orbit scenario of {sim.t[-1]:.0f} s: a run without eclipse rows "
                         "(no eclipse to measure)")
    specs = [(f, (None,)) for f in filters]
    res = batched.evaluate(scn, seed_root, runs, specs, consider_mag_bias=True, sim=sim)
    return {f: {k: res[f][k][0].tolist() for k in ("max_deg", "rms_deg", "resets", "rejected")}
            for f in filters}


def run_variants(n_runs: int = 16, seed_root: int = 2016, grades=GRADES, filters=FILTERS,
                 workers: int = 1, dask_address=None, progress=True,
                 duration_s: float | None = None) -> dict:
    """``{grade: {filter: {"max_deg": [n_runs], "rms_deg": [...], ...}}}``."""
    chunk = max(1, -(-n_runs // max(1, workers)))      # one task per worker and grade
    tasks, keys = [], []
    for g in grades:
        for a in range(0, n_runs, chunk):
            runs = list(range(a, min(n_runs, a + chunk)))
            tasks.append(Task(variants_task, dict(grade=g, seed_root=seed_root, runs=runs,
                                                  filters=tuple(filters), duration_s=duration_s),
                              cost=len(runs) * len(filters) * 109860, label=f"{g} {runs[0]}+"))
            keys.append(g)
    parts = run_tasks(tasks, workers=workers, dask_address=dask_address, progress=progress,
                      desc="variants")
    out: dict = {g: {f: {} for f in filters} for g in grades}
    for g, part in zip(keys, parts):
        for f, d in part.items():
            for k, v in d.items():
                out[g][f].setdefault(k, []).extend(v)
    return out


def summarise(res: dict) -> list[dict]:
    rows = []
    for g, per in res.items():
        ref = np.asarray(per[REFERENCE]["max_deg"]) if REFERENCE in per else None
        for f, d in per.items():
            mx, rms = np.asarray(d["max_deg"]), np.asarray(d["rms_deg"])
            row = {"grade": g, "filter": f, "n_runs": int(mx.size),
                   "ecl_max_deg": float(mx.mean()), "ecl_rms_deg": float(rms.mean()),
                   "worst_max_deg": float(mx.max()), "resets": int(np.sum(d["resets"]))}
            if ref is not None:
                diff = mx - ref
                row["vs_hybrid_max_deg"] = float(diff.mean())
                row["vs_hybrid_se_deg"] = float(diff.std(ddof=1) / np.sqrt(diff.size)) \
                    if diff.size > 1 else float("nan")
            rows.append(row)
    return rows


def table_md(rows: list[dict]) -> str:
    lines = ["| gyro | filter | eclipse max (deg) | eclipse RMS (deg) | worst run max | "
             "max vs hybrid (paired, +- SE) | resets |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        vs = (f"{r['vs_hybrid_max_deg']:+.3f} +- {r['vs_hybrid_se_deg']:.3f}"
              if r["filter"] != REFERENCE else "-")
        lines.append(f"| {r['grade']} | {r['filter']} | {r['ecl_max_deg']:.3f} | "
                     f"{r['ecl_rms_deg']:.3f} | {r['worst_max_deg']:.3f} | {vs} | {r['resets']} |")
    return "\n".join(lines) + "\n"


def run_cli(args) -> int:
    t0 = time.perf_counter()
    grades = tuple(g.strip() for g in args.grades.split(",") if g.strip())
    filters = tuple(f.strip() for f in args.filters.split(",") if f.strip())
    for f in filters:
        batched.check_filter_name(f)
    res = run_variants(args.runs, args.seed, grades, filters, args.workers, args.dask,
                       progress=not args.no_progress, duration_s=args.duration)
    elapsed = time.perf_counter() - t0
    rows = summarise(res)
    md = table_md(rows)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "variants.md").write_text(md)
        rec = archive_record(command="ads study " + " ".join(sys.argv[2:]),
                             params=dict(scenario="orbit", grades=grades, filters=filters,
                                         n_runs=args.runs, seed_root=args.seed,
                                         duration_s=args.duration),
                             root_seed=args.seed, n_runs=args.runs,
                             results={"rows": rows, "per_run": res}, timing_s=elapsed)
        (out / "campaign.json").write_text(json.dumps(rec))
        print(f"wrote {out / 'variants.md'}, {out / 'campaign.json'}", file=sys.stderr)
    if args.json:
        json.dump({"elapsed_s": round(elapsed, 1), "rows": rows}, sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        print(f"one orbit, physical torques, {args.runs} runs per grade "
              f"(seed root {args.seed}), {elapsed:.0f} s")
        sys.stdout.write(md)
    bad = [r for r in rows if not np.isfinite(r["ecl_max_deg"])]
    if bad:
        print("error: non-finite results for " + ", ".join(f"{r['grade']}/{r['filter']}"
                                                          for r in bad), file=sys.stderr)
        return 1
    return 0
