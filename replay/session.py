"""``ads replay sensors``: one offline re-run of a pass, its comparisons, its files and its table.

:func:`replay_sensors` ties :mod:`replay.readers` (what the log is), :mod:`replay.reestimate`
(the re-run and the comparisons) and the outputs together; the demo calls it too, so the numbers
it prints are the ones a user gets from the command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from replay import readers, reestimate as rx


@dataclass
class SensorsReplay:
    """The result of :func:`replay_sensors` (see :meth:`summary` for the JSON form)."""

    log: str
    source: str
    run: rx.RunResult
    truth: str | None = None
    stats: rx.ErrorStats | None = None            # re-run vs truth
    onboard_stats: rx.ErrorStats | None = None    # onboard (tlog) vs truth
    vs_onboard: dict | None = None                # re-run vs onboard estimates
    files: dict = field(default_factory=dict)
    tlog: str | None = None

    def summary(self) -> dict:
        d = {"log": self.log, "source": self.source, "filter": self.run.filter,
             "q_dy": self.run.q_dy, "steps": int(len(self.run.t_s)),
             "replay": self.stats.as_dict() if self.stats else None,
             "onboard": self.onboard_stats.as_dict() if self.onboard_stats else None,
             "truth": self.truth, "tlog": self.tlog, "files": dict(self.files),
             "counters": self.run.counters, "decode_health": _bus_only(self.run.decode_health)}
        if self.vs_onboard is not None:
            d["vs_onboard"] = {k: v for k, v in self.vs_onboard.items()
                               if k in ("matched", "onboard", "max_rad", "rms_rad")}
        return d

    def table(self) -> str:
        return format_table(self)


def _bus_only(h: dict) -> dict:
    return {k: v.get("bus", v) for k, v in h.items()} if h else {}


def _find_truth(log: Path) -> Path | None:
    """``truth.csv`` in the log's directory, its parent or grandparent (the demo's layout:
    ``DIR/truth.csv`` beside ``DIR/rawlog/<session>/``)."""
    base = (log if log.is_dir() else log.parent).resolve()
    for d in (base, base.parent, base.parent.parent):
        p = d / "truth.csv"
        if p.is_file():
            return p
    return None


def replay_sensors(log, *, filter_name: str | None = None, q_dy: float | None = None,
                   tlog=None, truth=None, config=None, source: str = "auto", out=None,
                   settle_s: float | None = None, plot: bool = True, rrd: bool = True,
                   label: str = "replay") -> SensorsReplay:
    """Re-run the estimator on ``log`` and compare (see ``ads replay sensors --help``)."""
    src = readers.open_raw_log(log, source)
    onboard = readers.tlog_estimates(tlog) if tlog else None
    truth_log = None
    if src.kind == readers.KIND_CONTRACT:
        from ads.sensorlog import read_log

        contract = read_log(src.path)
        run = rx.rerun_contract(contract, filter_name, q_dy, config=config)
        if truth is None and contract.has_truth:
            truth_log, truth = contract, str(src.path)
    else:
        cfg = rx.flight_config(config or src.config, filter_name, q_dy)
        layout = None
        if src.kind == readers.KIND_RAW:
            from ads.flight.app import sensor_layout

            layout = sensor_layout(cfg)
        samples, health = rx.load_samples(src, layout)
        if not samples:
            raise ValueError(f"{src.path}: no samples in the log")
        run = rx.rerun_flight(samples, cfg, decode_health=health, source=src.describe())
    if truth_log is None:
        tpath = Path(truth) if truth else _find_truth(Path(log))
        if tpath is not None:
            truth_log = readers.truth_log(tpath)
            truth = str(tpath)
    if settle_s is None:
        # the default settling, shortened for a short log so that it still has statistics
        span = float(run.t_s[-1] - run.t_s[0]) if len(run.t_s) else 0.0
        settle = min(rx.SETTLE_S, 0.2 * span)
    else:
        settle = float(settle_s)
    res = SensorsReplay(str(log), src.describe(), run, truth=truth,
                        tlog=str(tlog) if tlog else None)

    curves, spans, truth_curve = [], [], None
    if truth_log is not None:
        t, e, ecl, used = rx.truth_errors(run.t_s, run.q_ib, run.initialized, truth_log, settle)
        res.stats = rx.error_stats(e, ecl, used)
        truth_curve = (t, e)
        curves.append((f"{label}: {run.filter}, Q_dy {run.q_dy:.2g}", t, e))
        if truth_log.eclipse is not None:
            spans = rx.spans(np.asarray(truth_log.t), truth_log.eclipse > 0.5)
        if onboard is not None and len(onboard):
            init = np.array([m != "init" for m in onboard.mode])
            t2, e2, ecl2, used2 = rx.truth_errors(onboard.t_s, onboard.q_ib, init, truth_log, settle)
            res.onboard_stats = rx.error_stats(e2, ecl2, used2)
            curves.insert(0, ("onboard (tlog)", t2, e2))
    diff = None
    if onboard is not None:
        res.vs_onboard = rx.onboard_difference(run, onboard)
        if res.vs_onboard.get("matched"):
            diff = (res.vs_onboard["t_s"], res.vs_onboard["diff_rad"])
    if out:
        d = Path(out)
        d.mkdir(parents=True, exist_ok=True)
        csv_path = d / "estimates.csv"
        rx.write_csv(csv_path, run, {"log": str(log)})
        res.files["estimates_csv"] = str(csv_path)
        if rrd:
            rrd_path = d / "replay.rrd"
            rx.write_rrd(rrd_path, run, truth_curve, onboard, diff)
            res.files["replay_rrd"] = str(rrd_path)
        if plot and (curves or diff is not None):
            png = d / "errors.png"
            title = f"{Path(log).name}: re-run with {run.filter}, Q_dy = {run.q_dy:.3g} rad^2/s^3"
            rx.plot_errors(png, curves, spans, diff, title)
            res.files["errors_png"] = str(png)
    return res


def _f(v, fmt="{:8.3f}") -> str:
    return "     n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else fmt.format(v)


def stats_rows(named: list) -> list[str]:
    """Table lines ``name  sun max  sun rms  eclipse max  eclipse rms`` for ``[(name, ErrorStats)]``."""
    lines = [f"{'attitude error vs truth (deg)':34s} {'sun max':>8s} {'sun rms':>8s} "
             f"{'ecl max':>8s} {'ecl rms':>8s}"]
    for name, s in named:
        if s is None:
            lines.append(f"  {name:32s} {'(no truth)':>8s}")
            continue
        lines.append(f"  {name:32s} {_f(s.sun_max_deg)} {_f(s.sun_rms_deg)} "
                     f"{_f(s.eclipse_max_deg)} {_f(s.eclipse_rms_deg)}")
    return lines


def format_table(r: SensorsReplay) -> str:
    run = r.run
    lines = [f"{r.log}: {r.source}; re-run with {run.filter}, Q_dy {run.q_dy:.3g} rad^2/s^3, "
             f"{len(run.t_s)} filter steps"]
    named = []
    if r.onboard_stats is not None:
        named.append(("onboard (from the tlog)", r.onboard_stats))
    if r.truth is not None:
        named.append((f"replay ({run.filter}, Q_dy {run.q_dy:.2g})", r.stats))
        lines += stats_rows(named)
    else:
        lines.append("no truth: no attitude errors")
    v = r.vs_onboard
    if v is not None:
        if v.get("matched"):
            lines.append(f"replay vs onboard estimates: {v['matched']} of {v['onboard']} matched "
                         f"by time, max {v['max_rad']:.3g} rad, rms {v['rms_rad']:.3g} rad")
        else:
            lines.append(f"replay vs onboard estimates: none of {v['onboard']} matched by time")
    c = run.counters
    if c:
        lines.append(f"filter: rejected {c.get('rejected')}, resets {c.get('resets')}, "
                     f"mode switches {c.get('mode_switches')}")
    for name, path in r.files.items():
        lines.append(f"wrote {path}")
    return "\n".join(lines)
