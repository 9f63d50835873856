"""``ads study regime``: where the paper's method pays off, by gyro grade, disturbance, eclipse.

The question a CubeSat team choosing a gyro has, which the paper does not answer: for my gyro, my
disturbance level and my eclipse length, which filter keeps the attitude best in eclipse?

Grid (the default run)
----------------------
* gyro grade: the three grades of :data:`ads.config.GRADES`, from tactical MEMS (STIM210 class,
  ARW 0.15 deg/sqrt(h), bias instability 0.5 deg/h) through industrial MEMS (ADIS16460 class, 0.12
  deg/sqrt(h), 8 deg/h, the default) to low-cost consumer MEMS (x10: 1.2 deg/sqrt(h), 80 deg/h,
  0.5 deg/s turn-on bias). Truth and filter tuning both use the grade (the filter knows its
  gyro's datasheet, as a team would tune it).
* disturbance amplitude tau_d: 1e-8, 1e-7, 5e-7, 1e-6 N m (the paper's magnetic sinusoid).
* eclipse length: 300, 900 and 2100 s (2100 s is about the longest eclipse of the Table 1 orbit).

Each run is the ``paper-1000s`` scenario stretched to 300 s of sun followed by 2100 s without:
the errors over the first 300, 900 and 2100 s after sun loss are the three eclipse lengths (the
filters are causal, so the first L seconds of a long eclipse are an eclipse of length L; this
reuses one run for the three lengths).

Filters: conventional MEKF (gyro-driven, magnetometer kept), bias-aided (eq. 6), dynamics-aided
(9-state, eq. 11), hybrid (Fig. 1) and the project's fused gyro+dynamics variant (a kind of the
filter core, ``fused``: docs/filters.md); the last three at each Q_dy of a small grid.

Metric and selection, with the noise stated
-------------------------------------------
Per run: the max attitude error over the eclipse window (the paper's Fig. 6 metric). Each
Q_dy-dependent filter's Q_dy is chosen per cell on the EVEN runs and its error reported on the
ODD runs (held out), so the tuned filters get no optimistic selection bias against the untuned
ones. The winner is the lowest held-out mean; a cell is marked a tie (``~`` in the map, ``tie``
in the table) when the winner's paired advantage over the conventional MEKF (the baseline a team
already has; over the runner-up where the conventional MEKF wins) is less than two standard
errors of the paired difference on the held-out runs, or under 0.01 deg. All filters see the
very same simulated runs (paired comparison).
"""

from __future__ import annotations

import csv
import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from ads.study import batched
from ads.study.campaign import RunSeed, Task, archive_record, run_tasks

GRADES = ("tactical", "default", "low-cost")
GRADE_LABEL = {"tactical": "tactical MEMS", "default": "industrial MEMS",
               "low-cost": "consumer MEMS (x10)"}
TAUS = (1e-8, 1e-7, 5e-7, 1e-6)
ECLIPSES_S = (300.0, 900.0, 2100.0)
Q_GRID = (1e-8, 1e-6, 1e-4)
FILTERS = ("conventional", "bias-aided", "dynamics", "hybrid", "fused")
FILTERS_PAPER = FILTERS
# --torques physical: the physical torques, the residual dipole's strength as the level
PHYS_FILTERS = ("conventional", "hybrid", "hybrid+dipole", "hybrid+magb", "hybrid+both")
DIPOLES = (1e-3, 1e-2, 1e-1)
# the dipole states model most of the torque: their Q_dy goes lower than the paper's filters'
PHYS_Q_GRID = (1e-10, 1e-9, 2.8e-8)
LEVEL = {"sinusoid": ("tau_Nm", "disturbance amplitude (N m)"),
         "physical": ("dipole_A_m2", "residual dipole (A m^2)")}
SUN_S = 300.0
MIN_MARGIN_DEG = 0.01   # a win smaller than this is no win for an attitude requirement of 10 deg


def _stack(sims: list) -> SimpleNamespace:
    """Several batch simulations of one time grid as one batch (runs concatenated)."""
    per_run = ("gyro_B", "mag_B", "sun_B", "q_ib", "omega_B", "sun_I", "mag_I", "eclipse")
    s0 = sims[0]
    out = {f: np.concatenate([np.asarray(getattr(s, f)) for s in sims], axis=0) for f in per_run}
    return SimpleNamespace(t=s0.t, mag_row=s0.mag_row, sun_row=s0.sun_row, scenario=s0.scenario,
                           **out)


def regime_task(grade: str, taus: tuple, n_runs: int, seed_root: int, q_grid: tuple,
                eclipses_s: tuple, progress=None, consider_mag_bias: bool = True,
                torques: str = "sinusoid", filters: tuple = FILTERS) -> dict:
    """One gyro grade and some disturbance levels (``taus``: the sinusoid's amplitudes, N m, or
    with ``torques="physical"`` the residual dipole's strengths, A m^2): simulate, run every
    filter, return per-run eclipse max errors ``{filter: (n_q, n_tau, n_ecl, n_runs)}`` (deg)."""
    from ads.sim.truth import simulate_batch

    duration = SUN_S + max(eclipses_s)
    if torques == "physical":
        scns = [{"name": "paper-1000s", "grade": grade, "disturbance": "physical",
                 "dipole_A_m2": float(d), "duration_s": duration} for d in taus]
    else:
        scns = [{"name": "paper-1000s", "grade": grade, "tau_Nm": float(t), "duration_s": duration}
                for t in taus]
    seeds = [RunSeed(seed_root, i).sequence() for i in range(n_runs)]
    sim = _stack([simulate_batch(batched.make_scenario(s), seeds) for s in scns])
    specs = [(f, tuple(q_grid) if batched.uses_q_dy(f) else (None,)) for f in filters]
    windows = {f"{L:g}": (SUN_S, SUN_S + L) for L in eclipses_s}
    out = batched.evaluate(scns[0], seed_root, range(len(taus) * n_runs), specs,
                           progress=progress, sim=sim, windows=windows,
                           consider_mag_bias=consider_mag_bias)
    res = {}
    for f, _ in specs:
        arr = np.stack([out[f][f"max_deg@{L:g}"] for L in eclipses_s], axis=1)  # (n_q, n_ecl, n)
        arr = arr.reshape(arr.shape[0], len(eclipses_s), len(taus), n_runs)
        res[f] = np.swapaxes(arr, 1, 2)                                          # (n_q, tau, ecl, run)
    return res


def run_regime(n_runs: int = 8, seed_root: int = 2016, grades=GRADES, taus=None,
               eclipses_s=ECLIPSES_S, q_grid=None, workers: int = 1, dask_address=None,
               progress: bool = True, consider_mag_bias: bool = True,
               torques: str = "sinusoid") -> dict:
    """Run the map; returns ``{"errors": {grade: {filter: (n_q, n_tau, n_ecl, n_runs)}}, ...}``.
    ``torques``: ``"sinusoid"`` (the paper's magnetic sinusoid, levels ``taus`` in N m, the
    paper's filters) or ``"physical"`` (gravity gradient, residual dipole, drag, solar pressure;
    levels the dipole's strength in A m^2; the paper's hybrid beside its options)."""
    if torques not in LEVEL:
        raise ValueError(f"torques must be one of {sorted(LEVEL)}")
    filters = PHYS_FILTERS if torques == "physical" else FILTERS
    if taus is None:
        taus = DIPOLES if torques == "physical" else TAUS
    if q_grid is None:
        q_grid = PHYS_Q_GRID if torques == "physical" else Q_GRID
    if n_runs < 2:
        raise ValueError("the regime map needs >= 2 runs per cell (Q_dy chosen on even runs, "
                         "reported on odd runs)")
    n_cfg = sum(len(q_grid) if batched.uses_q_dy(f) else 1 for f in filters)
    steps = int(round((SUN_S + max(eclipses_s)) * 10))
    # Two tasks per grade (half of the amplitudes each) keep two workers busy.
    halves = [tuple(taus[: (len(taus) + 1) // 2]), tuple(taus[(len(taus) + 1) // 2:])]
    halves = [h for h in halves if h]
    tasks = [Task(regime_task, dict(grade=g, taus=h, n_runs=n_runs, seed_root=seed_root,
                                    q_grid=tuple(q_grid), eclipses_s=tuple(eclipses_s),
                                    consider_mag_bias=consider_mag_bias, torques=torques,
                                    filters=filters),
                  cost=n_cfg * len(h) * n_runs * steps, label=g)
             for g in grades for h in halves]
    t0 = time.perf_counter()
    outs = run_tasks(tasks, workers=workers, dask_address=dask_address, progress=progress,
                     desc="regime")
    errors: dict = {g: {} for g in grades}
    for task, out in zip(tasks, outs):
        g = task.kwargs["grade"]
        for f, arr in out.items():
            errors[g].setdefault(f, []).append(arr)
    errors = {g: {f: np.concatenate(v, axis=1) for f, v in d.items()} for g, d in errors.items()}
    return {"errors": errors, "grades": list(grades), "taus": list(taus),
            "eclipses_s": list(eclipses_s), "q_grid": list(q_grid), "n_runs": n_runs,
            "seed_root": seed_root, "consider_mag_bias": consider_mag_bias,
            "torques": torques, "filters": list(filters),
            "elapsed_s": time.perf_counter() - t0}


def _se(d: np.ndarray) -> float:
    return float(d.std(ddof=1) / np.sqrt(d.size)) if d.size > 1 else float("inf")


def decide(res: dict) -> list[dict]:
    """Per cell: each filter's held-out mean max error at its Q_dy chosen on the even runs, the
    winner, and whether the win is resolved: the winner's paired advantage over the conventional
    MEKF (over the runner-up when the conventional MEKF itself wins) exceeds two standard errors
    on the held-out runs. ``<filter>_gain_vs_conv_deg`` (+ SE): each filter's paired advantage
    over the conventional MEKF (positive: better)."""
    rows = []
    filters = tuple(res.get("filters", FILTERS_PAPER))
    key = LEVEL[res.get("torques", "sinusoid")][0]
    for g in res["grades"]:
        for i, tau in enumerate(res["taus"]):
            for j, L in enumerate(res["eclipses_s"]):
                per = {}
                for f in filters:
                    arr = res["errors"][g][f][:, i, j, :]            # (n_q, n_runs)
                    train, test = arr[:, 0::2], arr[:, 1::2]
                    k = int(np.argmin(train.mean(axis=1)))
                    q = res["q_grid"][k] if batched.uses_q_dy(f) else None
                    per[f] = {"q_dy": q, "test": test[k], "mean_deg": float(test[k].mean())}
                order = sorted(filters, key=lambda f: per[f]["mean_deg"])
                best, second = order[0], order[1]
                d = per[second]["test"] - per[best]["test"]
                se = _se(d)
                # The question of the map: does the winner beat the gyro-driven MEKF? (Against the
                # runner-up the dynamics-family filters are often near copies of each other.)
                ref = second if best == "conventional" else "conventional"
                dc = per[ref]["test"] - per[best]["test"]
                # Resolved: more than two standard errors AND more than a practical 0.01 deg.
                resolved = bool(dc.mean() > max(2.0 * _se(dc), MIN_MARGIN_DEG))
                row = {
                    "grade": g, key: tau, "eclipse_s": L, "winner": best,
                    "runner_up": second, "resolved": resolved,
                    "winner_deg": per[best]["mean_deg"],
                    "margin_deg": float(d.mean()), "margin_se_deg": se,
                    "vs": ref, "vs_margin_deg": float(dc.mean()), "vs_margin_se_deg": _se(dc),
                    **{f"{f}_deg": per[f]["mean_deg"] for f in filters},
                    **{f"{f}_q_dy": per[f]["q_dy"] for f in filters if batched.uses_q_dy(f)},
                }
                for f in filters:
                    if f != "conventional":
                        dd = per["conventional"]["test"] - per[f]["test"]
                        row[f"{f}_gain_vs_conv_deg"] = float(dd.mean())
                        row[f"{f}_gain_vs_conv_se_deg"] = _se(dd)
                rows.append(row)
    return rows


def write_outputs(res: dict, rows: list[dict], out_dir: Path, command: str) -> dict:
    from ads.study import plots

    filters = tuple(res.get("filters", FILTERS_PAPER))
    key, level_label = LEVEL[res.get("torques", "sinusoid")]
    unit = level_label.split("(")[-1].rstrip(")")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    keys = list(rows[0].keys())
    with open(out_dir / "regime.csv", "w", newline="") as fh:
        fh.write(f"# regime map: held-out mean of the max attitude error in eclipse (deg), "
                 f"{res['n_runs']} runs per cell (Q_dy chosen on the even runs, errors of the odd "
                 f"runs); q_dy in rad^2/s^3\n")
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    md = [f"| gyro | {key} ({unit}) | eclipse (s) | winner | " + " | ".join(filters) + " |",
          "|---|---|---|---|" + "---|" * len(filters)]
    for r in rows:
        win = r["winner"] + ("" if r["resolved"] else " (tie)")
        cells = []
        for f in filters:
            v = f"{r[f + '_deg']:.2f}"
            if batched.uses_q_dy(f):
                v += f" @{r[f + '_q_dy']:.0e}"
            cells.append(f"**{v}**" if f == r["winner"] else v)
        md.append(f"| {GRADE_LABEL.get(r['grade'], r['grade'])} | {r[key]:.0e} | "
                  f"{r['eclipse_s']:.0f} | {win} | " + " | ".join(cells) + " |")
    (out_dir / "regime.md").write_text(
        f"Regime map ({res.get('torques', 'sinusoid')} torques): held-out mean of the max "
        f"attitude error in eclipse (deg), {res['n_runs']} "
        f"runs per cell (Q_dy chosen on the even runs, value shown as @Q_dy, errors from the odd "
        f"runs). (tie): the winner's paired advantage over the conventional MEKF (over the "
        f"runner-up where the conventional MEKF wins) is under 2 standard errors.\n\n"
        + "\n".join(md) + "\n")
    G, T, E = len(res["grades"]), len(res["taus"]), len(res["eclipses_s"])
    winners = np.zeros((E, G, T), dtype=int)
    vals = np.zeros((E, G, T))
    tie = np.zeros((E, G, T), dtype=bool)
    for r in rows:
        p = res["eclipses_s"].index(r["eclipse_s"])
        i = res["grades"].index(r["grade"])
        j = res["taus"].index(r[key])
        winners[p, i, j] = filters.index(r["winner"])
        vals[p, i, j] = r["winner_deg"]
        tie[p, i, j] = not r["resolved"]
    path = plots.regime_heatmap(
        out_dir / "regime_map.png", winners, [GRADE_LABEL.get(g, g) for g in res["grades"]],
        [f"{t:.0e}" for t in res["taus"]], [f"eclipse {L:.0f} s" for L in res["eclipses_s"]],
        list(filters), vals, xlabel=level_label, ylabel="gyro grade",
        title=f"Filter with the lowest mean max attitude error in eclipse (deg in cell), "
              f"{res['n_runs']} runs/cell\nfaded, ~: not better than the conventional MEKF by "
              f"> 2 SE and 0.01 deg", ties=tie)
    rec = archive_record(command=command, params={k: v for k, v in res.items() if k != "errors"},
                         root_seed=res["seed_root"], n_runs=res["n_runs"],
                         results={"cells": rows,
                                  "per_run_max_deg": {g: {f: a.round(5).tolist() for f, a in d.items()}
                                                      for g, d in res["errors"].items()}},
                         timing_s=res["elapsed_s"])
    (out_dir / "campaign.json").write_text(json.dumps(rec))
    return {"csv": out_dir / "regime.csv", "md": out_dir / "regime.md", "map": path,
            "campaign": out_dir / "campaign.json"}


def from_archive(path) -> dict:
    """The ``res`` of :func:`run_regime` back from a ``campaign.json`` (to re-decide or re-plot)."""
    rec = json.loads(Path(path).read_text())
    res = dict(rec["params"])
    res["errors"] = {g: {f: np.asarray(a) for f, a in d.items()}
                     for g, d in rec["results"]["per_run_max_deg"].items()}
    return res


def run_cli(args) -> int:
    if getattr(args, "from_archive", None):
        res = from_archive(args.from_archive)
        res.setdefault("elapsed_s", 0.0)
        rows = decide(res)
        return _report(args, res, rows)
    kw = {"torques": getattr(args, "torques", "sinusoid")}
    if args.quick:
        phys = kw["torques"] == "physical"
        kw.update(grades=("default", "low-cost"), eclipses_s=(300.0, 900.0),
                  q_grid=(1e-9, 2.8e-8) if phys else (1e-7, 1e-3),
                  taus=(1e-3, 1e-1) if phys else (1e-8, 1e-6))
    res = run_regime(n_runs=args.runs, seed_root=args.seed, workers=args.workers,
                     dask_address=args.dask, progress=not args.no_progress,
                     consider_mag_bias=args.consider_mag_bias, **kw)
    rows = decide(res)
    return _report(args, res, rows)


def _report(args, res: dict, rows: list) -> int:
    if args.out:
        paths = write_outputs(res, rows, Path(args.out), "ads study " + " ".join(sys.argv[2:]))
        print(f"wrote {', '.join(str(p) for p in paths.values())}", file=sys.stderr)
    consider = res.get("consider_mag_bias", False)
    filters = tuple(res.get("filters", FILTERS_PAPER))
    key = LEVEL[res.get("torques", "sinusoid")][0]
    print(f"regime: {len(rows)} cells x {res['n_runs']} runs in {res['elapsed_s']:.1f} s; "
          f"magnetometer bias {'as consider states (flight configuration)' if consider else 'in R (paper form)'}",
          file=sys.stderr)
    if args.json:
        json.dump({"params": {k: v for k, v in res.items() if k != "errors"}, "cells": rows},
                  sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        wins: dict = {}
        for r in rows:
            w = r["winner"] if r["resolved"] else "unresolved (~)"
            wins[w] = wins.get(w, 0) + 1
        print(f"{'gyro':<20}{key.split('_')[0]:>8}{'ecl s':>7}  {'winner':<14}{'deg':>7}  "
              + "".join(f"{f:>15}" for f in filters))
        for r in rows:
            print(f"{GRADE_LABEL.get(r['grade'], r['grade']):<20}{r[key]:>8.0e}"
                  f"{r['eclipse_s']:>7.0f}  {r['winner'] + ('' if r['resolved'] else '~'):<14}"
                  f"{r['winner_deg']:>7.2f}  " + "".join(f"{r[f + '_deg']:>15.2f}" for f in filters))
        print("wins:", ", ".join(f"{k} {v}" for k, v in sorted(wins.items(), key=lambda x: -x[1])))
    return 0
