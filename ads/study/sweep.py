"""Section 4.1 of the paper: the Q_dy x disturbance Monte Carlo sweep (Figs. 6-7, Table 4).

The grid is (filter, tau, Q_dy, run). It is cut into tasks of one disturbance amplitude ``tau``
and a contiguous block of runs; a task simulates the truth of its runs once
(:func:`ads.sim.simulate_batch`) and then advances every filter configuration of the grid over
those same measurements at once (all Q_dy values of the swept filter side by side on the run
axis of one batched filter, :mod:`ads.study.batched`). Simulating each (tau, seed) once and reusing
it across Q_dy and across filters is the honest economy here: it is also what makes the filters'
comparison paired (every filter sees the very same noise in run ``i``), which lowers the Monte
Carlo noise of the differences.

Metrics per run, over the time after sun loss (``t >= scenario.sun_loss_s``) at every filter
step: the max and the RMS of the attitude error angle (deg, :func:`ads.rotations.
attitude_error_angle`). The figures show the ensemble mean over runs of each (the paper's Fig. 6
plots "the mean of the maximum error"); the JSON and CSV give the standard deviation too.

``||Q_dy||`` is the filter's ``q_dy``: the per-axis continuous PSD (rad^2/s^3) of the angular-
acceleration noise of eq. (11-5), isotropic, so its spectral norm (:mod:`ads.filters.equations`).
"""

from __future__ import annotations

import csv
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ads.study import batched
from ads.study.campaign import Task, archive_record, chunks, run_tasks

DEFAULT_FILTERS = ("dynamics", "conventional", "bias-aided")


@dataclass
class SweepResult:
    """Per-run metrics of a sweep. For filter ``f``: ``max_deg[f]`` and ``rms_deg[f]`` are
    ``(n_tau, n_q_f, n_runs)`` with ``n_q_f = len(q_dy)`` for a Q_dy-dependent filter, else 1."""

    tau_Nm: list
    q_dy: list
    filters: list
    n_runs: int
    max_deg: dict = field(default_factory=dict)
    rms_deg: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)
    elapsed_s: float = float("nan")

    def q_values(self, name: str) -> list:
        return self.q_dy if batched.uses_q_dy(name) else [None]

    def summary(self) -> dict:
        """``{filter: {tau: {q_dy: {max_deg, max_deg_std, rms_deg, rms_deg_std, n_runs}}}}``;
        keys are ``%g`` strings, ``"none"`` for a filter with no Q_dy."""
        out: dict = {}
        for name in self.filters:
            per_tau = out.setdefault(name, {})
            for i, tau in enumerate(self.tau_Nm):
                cell = per_tau.setdefault(f"{tau:g}", {})
                for j, q in enumerate(self.q_values(name)):
                    mx, rms = self.max_deg[name][i, j], self.rms_deg[name][i, j]
                    cell["none" if q is None else f"{q:g}"] = {
                        "max_deg": float(mx.mean()), "max_deg_std": float(mx.std(ddof=1)) if mx.size > 1 else 0.0,
                        "rms_deg": float(rms.mean()), "rms_deg_std": float(rms.std(ddof=1)) if rms.size > 1 else 0.0,
                        "n_runs": int(mx.size),
                    }
        return out


def sweep_task(tau_Nm: float, seed_root: int, run_indices: tuple, specs: tuple,
               scenario: dict, progress=None, consider_mag_bias: bool = True) -> dict:
    """One task of the sweep: the runs ``run_indices`` at amplitude ``tau_Nm``, every filter spec.

    ``specs``: tuple of ``(filter_name, q_dy_tuple)`` (``(None,)`` for a filter without Q_dy).
    Returns ``{filter_name: {"max_deg": (n_q, n), "rms_deg": (n_q, n)}}``.
    """
    return batched.evaluate(scenario=dict(scenario, tau_Nm=tau_Nm), seed_root=seed_root,
                            run_indices=run_indices, specs=specs, progress=progress,
                            consider_mag_bias=consider_mag_bias)


def plan(tau_Nm, q_dy, filters, n_runs: int, seed_root: int, scenario: dict,
         block_runs: int = 50, consider_mag_bias: bool = True) -> list[Task]:
    """Tasks of a sweep: per tau, the runs cut into blocks of at most ``block_runs``.

    A block holds every filter and every Q_dy of its runs (truth simulated once per run). The
    plan does not depend on where the tasks run, so a local, a pooled and a Dask run compute
    the very same batches and agree bit for bit (numpy's batched kernels may round differently
    for a different batch size, at the 1e-14 level). 50 runs x 13 configurations = 650 filter
    runs per batch is near the fastest per run-step measured here (bench/bench_study.py); the
    default sweep is then 6 tasks, an even load for 2 workers.
    """
    specs = tuple((name, tuple(q_dy) if batched.uses_q_dy(name) else (None,)) for name in filters)
    n_cfg = sum(len(q) for _, q in specs)
    steps = batched.steps_of(scenario)
    per_tau = max(1, -(-n_runs // max(1, block_runs)))
    tasks = []
    for tau in tau_Nm:
        for block in chunks(tuple(range(n_runs)), per_tau):
            tasks.append(Task(sweep_task, dict(tau_Nm=float(tau), seed_root=seed_root,
                                               run_indices=tuple(block), specs=specs,
                                               scenario=scenario,
                                               consider_mag_bias=consider_mag_bias),
                              cost=n_cfg * len(block) * steps, label=f"tau={tau:g}"))
    return tasks


def run_sweep(tau_Nm, q_dy, filters=DEFAULT_FILTERS, n_runs: int = 100, seed_root: int = 2016,
              scenario: dict | None = None, workers: int = 1, dask_address: str | None = None,
              progress: bool = True, consider_mag_bias: bool = True) -> SweepResult:
    """Run the sweep and gather the per-run metrics (see the module docstring)."""
    scenario = batched.scenario_params(scenario or {"name": "paper-1000s"})
    filters = list(filters)
    for name in filters:
        batched.check_filter_name(name)
    tasks = plan(tau_Nm, q_dy, filters, n_runs, seed_root, scenario,
                 consider_mag_bias=consider_mag_bias)
    t0 = time.perf_counter()
    outs = run_tasks(tasks, workers=workers, dask_address=dask_address, progress=progress,
                     desc="sweep")
    elapsed = time.perf_counter() - t0
    res = SweepResult(tau_Nm=[float(t) for t in tau_Nm], q_dy=[float(q) for q in q_dy],
                      filters=filters, n_runs=n_runs, elapsed_s=elapsed,
                      params=dict(scenario=scenario, tau_Nm=list(map(float, tau_Nm)),
                                  q_dy=list(map(float, q_dy)), filters=filters, n_runs=n_runs,
                                  seed_root=seed_root, consider_mag_bias=consider_mag_bias))
    for name in filters:
        n_q = len(res.q_values(name))
        res.max_deg[name] = np.full((len(tau_Nm), n_q, n_runs), np.nan)
        res.rms_deg[name] = np.full((len(tau_Nm), n_q, n_runs), np.nan)
    for task, out in zip(tasks, outs):
        i = res.tau_Nm.index(task.kwargs["tau_Nm"])
        idx = list(task.kwargs["run_indices"])
        for name in filters:
            res.max_deg[name][i][:, idx] = out[name]["max_deg"]
            res.rms_deg[name][i][:, idx] = out[name]["rms_deg"]
    return res


# --- outputs ----------------------------------------------------------------------------------
def swept_filter(res: SweepResult) -> str | None:
    return next((f for f in res.filters if batched.uses_q_dy(f)), None)


def table4_rows(res: SweepResult) -> list[list]:
    """Table 4 (mean RMS error after sun loss, deg): a row per (filter, Q_dy), a column per tau."""
    rows = []
    for name in res.filters:
        for j, q in enumerate(res.q_values(name)):
            rows.append([name, "" if q is None else f"{q:.0e}"]
                        + [round(float(res.rms_deg[name][i, j].mean()), 4)
                           for i in range(len(res.tau_Nm))])
    return rows


def write_outputs(res: SweepResult, out_dir: Path, command: str = "") -> dict:
    """Figures 6-7 (PNG), Table 4 (CSV, Markdown), campaign.json; returns the paths written."""
    from ads.study import plots

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {}
    header = ["filter", "q_dy"] + [f"rms_deg_tau_{t:.0e}" for t in res.tau_Nm]
    rows = table4_rows(res)
    with open(out_dir / "table4.csv", "w", newline="") as fh:
        fh.write("# Table 4: ensemble mean of the RMS attitude error after sun loss (deg); "
                 f"{res.n_runs} runs per cell; q_dy in rad^2/s^3 (PSD)\n")
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)
    paths["table4_csv"] = out_dir / "table4.csv"
    md = ["| filter | Q_dy (rad^2/s^3) | " + " | ".join(f"tau = {t:.0e} N m" for t in res.tau_Nm) + " |",
          "|---|---|" + "---|" * len(res.tau_Nm)]
    for r in rows:
        md.append(f"| {r[0]} | {r[1] or '-'} | " + " | ".join(f"{v:.3g}" for v in r[2:]) + " |")
    (out_dir / "table4.md").write_text(
        f"Table 4: mean RMS attitude error after sun loss (deg), {res.n_runs} runs per cell.\n\n"
        + "\n".join(md) + "\n")
    paths["table4_md"] = out_dir / "table4.md"

    swept = swept_filter(res)
    if swept is not None:
        mean_max = res.max_deg[swept].mean(axis=-1)
        refs = {f: res.max_deg[f][:, 0].mean(axis=-1) for f in res.filters
                if not batched.uses_q_dy(f)}
        paths["fig6"] = plots.fig6_max_error_vs_qdy(out_dir / "fig6_max_error_vs_qdy.png",
                                                    res.q_dy, res.tau_Nm, mean_max, refs, swept)
        paths["fig7"] = plots.fig7_max_error_vs_tau(out_dir / "fig7_max_error_vs_tau.png",
                                                    res.q_dy, res.tau_Nm, mean_max, refs, swept)
    record = archive_record(
        command=command, params=res.params, root_seed=res.params["seed_root"], n_runs=res.n_runs,
        results={"summary": res.summary(),
                 "per_run": {f: {"max_deg": res.max_deg[f].round(6).tolist(),
                                 "rms_deg": res.rms_deg[f].round(6).tolist()}
                             for f in res.filters}},
        timing_s=res.elapsed_s)
    with open(out_dir / "campaign.json", "w") as fh:
        json.dump(record, fh)
    paths["campaign"] = out_dir / "campaign.json"
    return paths


def run_cli(args) -> int:
    filters = [f.strip() for f in args.filters.split(",") if f.strip()]
    scenario = {"name": "paper-1000s", "grade": args.grade,
                **(getattr(args, "scenario_extra", None) or {})}
    if args.duration:
        scenario["duration_s"] = float(args.duration)
    res = run_sweep(args.tau, args.q_dy, filters, n_runs=args.runs, seed_root=args.seed,
                    scenario=scenario, workers=args.workers, dask_address=args.dask,
                    progress=not args.no_progress, consider_mag_bias=args.consider_mag_bias)
    command = "ads study " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else "ads study sweep"
    if args.out:
        paths = write_outputs(res, Path(args.out), command)
        print(f"wrote {', '.join(str(p) for p in paths.values())}", file=sys.stderr)
    print(f"sweep: {len(res.filters)} filters x {len(res.tau_Nm)} tau x {len(res.q_dy)} Q_dy x "
          f"{res.n_runs} runs in {res.elapsed_s:.1f} s; magnetometer bias "
          f"{'as consider states (flight configuration)' if args.consider_mag_bias else 'in R (paper form)'}",
          file=sys.stderr)
    if args.json:
        json.dump({"params": res.params, "elapsed_s": round(res.elapsed_s, 2),
                   "results": res.summary()}, sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        head = f"{'filter':<14}{'Q_dy':>8}" + "".join(f"  max/rms@{t:.0e}" for t in res.tau_Nm)
        print(head)
        for name in res.filters:
            for j, q in enumerate(res.q_values(name)):
                cells = "".join(f"  {res.max_deg[name][i, j].mean():6.2f}/{res.rms_deg[name][i, j].mean():5.2f}"
                                for i in range(len(res.tau_Nm)))
                print(f"{name:<14}{'-' if q is None else f'{q:.0e}':>8}{cells}")
    return 0
