"""Raw sensor logs back through the estimator, offline, with the onboard settings or other ones.

One code path with the flight side: a flight log is re-run through :class:`ads.flight.loop.FlightLoop`
itself (its sample ordering, sun-validity and watchdog logic, its onboard reference models), built
from the session's resolved ``config.toml`` with only the filter choice and Q_dy overridden, and
fed by :class:`ReplayReader` instead of the drivers. No telemetry link and no raw log are opened.
A plain sensor-log CSV (the contract of docs/conventions.md) is re-run through ``ads estimate``'s
feeding (:func:`ads.estimation.run_log`), which honours the log's reference columns.

Every filter step is recorded through the flight loop's ``on_step`` hook: before each gyro
step, the state of the step before (all of that step's vector updates included: what the flight
loop sends as telemetry), as the filter's estimate row (:data:`ads.filters.ROW`).

Comparisons
    * :func:`onboard_difference`: against the onboard estimates of the pass's ``.tlog``
      (``ADS_ESTIMATE``, float32 on the wire, ~1e-7 rad), matched by onboard time to the
      microsecond (``time_usec``);
    * :func:`truth_errors` / :func:`error_stats`: against truth (the ``ads sim --truth`` log),
      matched to the nearest truth row within half a gyro period, split by its ``eclipse`` flag.

Settling: the error statistics leave out the first ``settle_s`` (default 20 s, or a fifth of
the log when that is shorter) after the filter first initialises: its TRIAD start has a few
degrees of error by construction, and what a pass is about is the tracking that follows. The PNG
and the CSV keep every step.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ads.filters import ROW as ESTIMATE_ROW
from ads.rotations import attitude_error_angle

ROW = ESTIMATE_ROW.size
Q = ESTIMATE_ROW.slice("q_ib")
MODE = ESTIMATE_ROW.offset("mode")
SIGMA_ATT = ESTIMATE_ROW.slice("sigma_att")
SETTLE_S = 20.0


class StepRecorder:
    """The flight loop's ``on_step`` hook: one estimate row per step (module docstring)."""

    def __init__(self):
        self.rows: list = []
        self.times: list = []
        self.steps: list = []

    def __call__(self, f, step: int) -> None:
        row = np.empty(ROW)
        f.write_row(row)
        self.rows.append(row)
        self.times.append(f.t_s)
        self.steps.append(step)    # = the flight loop's step count (ADS_ESTIMATE.step)


class ReplayReader:
    """The drivers' reader interface (``poll``, ``health``, ``close``) over a list of samples,
    and the loop's wall clock (:meth:`wall`).

    ``poll`` hands out ``batch`` samples at a time; after the last it calls ``on_end`` (the
    replay stops the loop there) and returns nothing.

    Wall clock (:meth:`wall`): besides housekeeping, the flight loop uses wall time for two
    decisions: a buffered sample waits at most ``loop.reorder_hold_wall_s`` for a stalled sensor,
    and a sensor is declared silent only if nothing came from it for that long too. The raw log
    has no arrival times, so offline neither can be repeated as it happened. The default clock
    (``speed`` = inf) stands still: samples are released by the sensor-time watermark only (they
    come in the order they were processed, so the order is the same) and no sensor is declared
    silent by wall time. That reproduces the onboard estimates whenever the onboard wall-time
    silences changed nothing the filter saw (the demo's passes: all of them); a silence that did
    (every sun head silent while the filter still had the sun) is the case it cannot repeat.
    A finite ``speed`` instead runs the clock at the sensor time of the newest sample over
    ``speed`` (the arrival times of a jitter-free transport at that speed-up).
    """

    def __init__(self, samples: list, batch: int = 8, health: dict | None = None,
                 speed: float = math.inf):
        self._samples = samples
        self._i = 0
        self.batch = batch
        self._health = health or {}
        self.on_end = None
        self.speed = float(speed)
        self._now = samples[0].t_s / self.speed if samples else 0.0

    def wall(self) -> float:
        return self._now

    def poll(self, timeout_s=0.0):
        i = self._i
        if i >= len(self._samples):
            if self.on_end is not None:
                self.on_end()
            return []
        self._i = i + self.batch
        out = self._samples[i:i + self.batch]
        self._now = max(self._now, out[-1].t_s / self.speed)
        return out

    def health(self) -> dict:
        return self._health

    def close(self) -> None:
        pass


@dataclass
class RunResult:
    """The re-run's estimates: ``t_s`` (K,), ``rows`` (K, 19) as ``write_row``; the settings.
    ``step`` (K,): gyro propagations before each row (the flight loop's step count, as in
    ``ADS_ESTIMATE.step``); None for a contract CSV."""

    t_s: np.ndarray
    rows: np.ndarray
    filter: str
    q_dy: float
    source: str
    step: np.ndarray | None = None
    counters: dict = field(default_factory=dict)
    loop: dict = field(default_factory=dict)
    decode_health: dict = field(default_factory=dict)

    @property
    def q_ib(self) -> np.ndarray:
        return self.rows[:, Q]

    @property
    def initialized(self) -> np.ndarray:
        return self.rows[:, MODE] != 0


def flight_config(config_path: str | Path | None, filter_name: str | None = None,
                  q_dy: float | None = None):
    """The flight configuration of a session (its ``config.toml``; the shipped example if None)
    with the filter name and Q_dy overridden, and no link or raw log."""
    from ads.flight import config as fc

    ov = ["log.enabled=false"]
    if filter_name:
        ov.append(f'filter.name="{filter_name}"')
    if q_dy is not None:
        ov.append(f"filter.q_dy_rad2_s3={float(q_dy)!r}")
    return fc.load(config_path, ov)


def rerun_flight(samples: list, cfg, *, decode_health: dict | None = None,
                 source: str = "", speed: float = math.inf) -> RunResult:
    """Feed ``samples`` (in the order the flight loop processed them, or any time order) to a
    :class:`~ads.flight.loop.FlightLoop` built from ``cfg`` (module docstring)."""
    from ads.filters import make_filter
    from ads.flight.app import filter_tuning, onboard_reference
    from ads.flight.loop import FlightLoop
    from ads.flight.spacecraft import spacecraft_spec

    tuning = filter_tuning(cfg)
    body = spacecraft_spec(cfg)
    name = cfg.filter.name
    rec = StepRecorder()
    reader = ReplayReader(samples, health=decode_health, speed=speed)
    loop = FlightLoop(cfg, reader, None, lambda: make_filter(name, tuning, body),
                      onboard_reference(cfg), None, wall=reader.wall, on_step=rec)

    def stop():
        loop.stop_requested = True

    reader.on_end = stop
    # The loop reports watchdogs and mode changes through logging as it would in flight; offline
    # they are in the results, not on the console.
    flight_log = logging.getLogger("ads.flight")
    level = flight_log.level
    flight_log.setLevel(logging.ERROR)
    try:
        loop.run()
    finally:
        flight_log.setLevel(level)
    f = loop.filter
    if f.t_s == f.t_s:
        rec(f, loop.step)          # the last step
    ls = loop.lstatus
    return RunResult(np.asarray(rec.times, dtype=float),
                     np.asarray(rec.rows, dtype=float).reshape(-1, ROW),
                     name, float(cfg.filter.q_dy_rad2_s3), source,
                     step=np.asarray(rec.steps, dtype=np.int64),
                     counters=_plain(f.counters),
                     loop={"steps": ls.steps, "missed_samples": ls.missed_samples,
                           "late": ls.late, "out_of_order": ls.out_of_order},
                     decode_health=decode_health or {})


def rerun_contract(log, filter_name: str | None = "hybrid", q_dy: float | None = None,
                   grade: str | None = None, epoch: str | None = None,
                   consider_mag_bias: bool = True, config=None) -> RunResult:
    """Re-run a sensor-log CSV (contract) exactly as ``ads estimate`` does (its defaults too:
    ``consider_mag_bias`` on; the description of ``config``, else the log's header, else the
    grade: ``ads.flight.spacecraft.estimator_setup``; ``tests/replay`` compares the two outputs
    row for row)."""
    from ads.estimation import rates_from, references, run_log
    from ads.filters import make_filter
    from ads.flight.spacecraft import estimator_setup

    rates = rates_from(log.meta, log.t)
    tuning, body, filter_name, _, _ = estimator_setup(
        log, rates, config=config, grade=grade, q_dy=q_dy, consider_mag_bias=consider_mag_bias,
        filter_name=filter_name)
    sun_I, mag_I = references(log, epoch)
    filt = make_filter(filter_name, tuning, body)
    rows = run_log(log, filt, sun_I, mag_I)
    return RunResult(np.asarray(log.t, dtype=float), rows, filter_name, tuning.q_dy_rad2_s3,
                     log.path, counters=_plain(filt.counters))


def _plain(c: dict) -> dict:
    return {k: (dict(v) if isinstance(v, dict) else v) for k, v in c.items()}


def load_samples(src, layout=None) -> tuple[list, dict]:
    """The samples of a :class:`replay.readers.RawLogSource` (flight kinds) and any decode health."""
    from replay import readers

    if src.kind == readers.KIND_SAMPLES:
        return readers.read_samples_csv(src.samples), {}
    streams, health = [], {}
    if src.can:
        s, h = readers.decode_can_log(src.can, layout)
        streams.append(s)
        health["can"] = h
    if src.serial:
        s, h = readers.decode_serial_capture(src.serial, layout)
        streams.append(s)
        health["serial"] = h
    merged = readers.merge_by_time(*streams)
    return _as_processed(merged, src, health), health


def _as_processed(decoded: list, src, health: dict) -> list:
    """The decoded samples the flight loop processed, in its order.

    Left out: the samples the loop received but did not process (late, ``late_NNNN.csv``) and,
    when the session has its processed-sample index (``samples_NNNN.csv``), the samples that
    the drivers did not deliver in flight (a time judged against the reader's wall clock then,
    which a capture does not repeat to the microsecond). Both are counted in
    ``health["selection"]``, with the processed samples the captures did not give again
    (``missing``: 0 unless the captures are damaged)."""
    from replay import readers

    sel = {"decoded": len(decoded), "late": 0, "not_delivered": 0, "missing": 0}
    health["selection"] = sel
    late = {_sample_key(s) for s in readers.read_samples_csv(src.late)} if src.late else set()
    kept = [s for s in decoded if _sample_key(s) not in late]
    sel["late"] = len(decoded) - len(kept)
    if src.samples:
        done = {_sample_key(s) for s in readers.read_samples_csv(src.samples)}
        have = {_sample_key(s) for s in kept}
        n = len(kept)
        kept = [s for s in kept if _sample_key(s) in done]
        sel["not_delivered"] = n - len(kept)
        sel["missing"] = len(done - have)
    return kept


def _sample_key(s) -> tuple:
    # not the sequence number: the drivers unwrap it counting dropouts, and a sample the
    # drivers refused in flight but not here (or the other way round) shifts every later one
    return (s.kind, s.sensor_id, s.t_s)


def _sample_key(s) -> tuple:
    # not the sequence number: the drivers unwrap it counting dropouts, and a sample the
    # drivers refused in flight but not here (or the other way round) shifts every later one
    return (s.kind, s.sensor_id, s.t_s)


# --- comparisons ----------------------------------------------------------------------------
@dataclass
class ErrorStats:
    """Attitude error statistics (deg) of one run against truth, in sun and in eclipse."""

    sun_max_deg: float
    sun_rms_deg: float
    eclipse_max_deg: float
    eclipse_rms_deg: float
    sun_n: int
    eclipse_n: int

    def as_dict(self) -> dict:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in self.__dict__.items()}


def _max(e):
    return float(np.max(e)) if e.size else math.nan


def _rms(e):
    return float(np.sqrt(np.mean(e * e))) if e.size else math.nan


def match_times(t_a: np.ndarray, t_b: np.ndarray, tol_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(ia, ib)`` pairing each ``t_a`` with the nearest ``t_b`` (sorted) within ``tol_s``."""
    t_a = np.asarray(t_a, dtype=float)
    t_b = np.asarray(t_b, dtype=float)
    if t_a.size == 0 or t_b.size == 0:
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    j = np.clip(np.searchsorted(t_b, t_a), 1, len(t_b) - 1) if len(t_b) > 1 else np.zeros(len(t_a), dtype=int)
    if len(t_b) > 1:
        left = t_b[j - 1]
        j = np.where(np.abs(t_a - left) <= np.abs(t_b[j] - t_a), j - 1, j)
    ok = np.abs(t_b[j] - t_a) <= tol_s
    return np.nonzero(ok)[0], j[ok]


def truth_errors(t_s, q_ib, init_mask, truth, settle_s: float = SETTLE_S):
    """Per-estimate error against truth: ``(t, err_deg, eclipse, used)`` for the matched rows;
    ``used`` marks the rows that count in the statistics (initialised and settled). Truth rows
    without a finite quaternion are skipped and counted (a warning says how many); zero or
    non-unit truth raises :class:`ads.estimation.TruthError` (:func:`ads.estimation.truth_rows`)."""
    from ads.estimation import truth_rows

    has_truth = truth_rows(truth.q_ib, getattr(truth, "path", "") or "truth")
    if not has_truth.all():
        logging.getLogger("replay").warning("%s: %d of %d truth rows without a finite quaternion "
                                            "skipped", getattr(truth, "path", "") or "truth",
                                            int((~has_truth).sum()), len(has_truth))
    tt = np.asarray(truth.t, dtype=float)
    dt = np.median(np.diff(tt)) if tt.size > 1 else 1.0
    ia, ib = match_times(t_s, tt, 0.5 * dt)
    keep = has_truth[ib]
    ia, ib = ia[keep], ib[keep]
    err = np.degrees(attitude_error_angle(truth.q_ib[ib], np.asarray(q_ib)[ia]))
    ecl = (truth.eclipse[ib] > 0.5) if truth.eclipse is not None else np.zeros(len(ib), bool)
    init = np.asarray(init_mask)[ia]
    t = np.asarray(t_s)[ia]
    t_init = t[init][0] if np.any(init) else math.inf
    used = init & (t >= t_init + settle_s)
    return t, err, ecl, used


def error_stats(err_deg, eclipse, used) -> ErrorStats:
    s = err_deg[used & ~eclipse]
    e = err_deg[used & eclipse]
    return ErrorStats(_max(s), _rms(s), _max(e), _rms(e), int(s.size), int(e.size))


def onboard_difference(run: RunResult, onboard) -> dict:
    """Replay vs onboard (tlog) estimates at the onboard telemetry points.

    A point is matched by its time to the microsecond (``time_usec``); two filter steps can fall
    in one microsecond (a sun head's clock ticks apart from the gyro's: 12.299999999999999 s and
    12.3 s), and are then paired in order of occurrence.
    """
    keys_run = _occurrences(np.round(run.t_s * 1e6).astype(np.int64).tolist())
    keys_on = _occurrences(np.round(onboard.t_s * 1e6).astype(np.int64).tolist())
    idx = {k: i for i, k in enumerate(keys_run)}
    pairs = [(idx[k], j) for j, k in enumerate(keys_on) if k in idx]
    if not pairs:
        return {"matched": 0, "onboard": len(onboard), "max_rad": None, "rms_rad": None}
    ir, io = (np.array(x) for x in zip(*pairs))
    d = attitude_error_angle(onboard.q_ib[io], run.q_ib[ir])
    return {"matched": int(len(ir)), "onboard": int(len(onboard)), "max_rad": float(np.max(d)),
            "rms_rad": float(np.sqrt(np.mean(d * d))), "t_s": onboard.t_s[io], "diff_rad": d}


def _occurrences(values: list) -> list:
    """``[(v, k)]``: each value with its occurrence number (0 for the first ``v``, 1 ...)."""
    seen: dict = {}
    out = []
    for v in values:
        k = seen.get(v, 0)
        seen[v] = k + 1
        out.append((v, k))
    return out


# --- outputs ---------------------------------------------------------------------------------
def write_csv(path: str | Path, run: RunResult, meta: dict | None = None) -> None:
    """The estimate CSV (``ads estimate --out``'s writer, docs/conventions.md)."""
    from ads.estimation import write_estimates

    head = {"generator": "ads replay sensors", "source": run.source, "filter": run.filter,
            "q_dy_rad2_s3": run.q_dy}
    head.update(meta or {})
    write_estimates(str(path), run.t_s, run.rows, head)


def plot_errors(path: str | Path, curves: list, eclipse_spans: list, diff=None,
                title: str = "") -> None:
    """PNG of attitude error vs truth (deg, log scale) per run, eclipse shaded; below it the
    replay-minus-onboard difference (rad) when given.

    ``curves``: ``[(label, t_s, err_deg), ...]``; ``eclipse_spans``: ``[(t0, t1), ...]``;
    ``diff``: ``(t_s, diff_rad)`` or None.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = 2 if diff is not None else 1
    fig, axes = plt.subplots(n, 1, figsize=(9, 3.4 * n + 0.6), sharex=True, squeeze=False)
    ax = axes[0, 0]
    for t0, t1 in eclipse_spans:
        ax.axvspan(t0, t1, color="0.85", zorder=0, label="eclipse" if (t0, t1) == eclipse_spans[0] else None)
    for label, t, e in curves:
        ax.plot(t, np.maximum(e, 1e-4), lw=0.9, label=label)
    ax.set_yscale("log")
    ax.set_ylabel("attitude error vs truth (deg)")
    ax.grid(True, which="both", alpha=0.3)
    if curves or eclipse_spans:
        ax.legend(loc="upper left", fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    if diff is not None:
        ax2 = axes[1, 0]
        t, d = diff
        ax2.plot(t, np.maximum(d, 1e-12), lw=0.8, color="C3")
        ax2.set_yscale("log")
        ax2.set_ylabel("replay - onboard (rad)")
        ax2.axhline(1e-6, color="k", ls="--", lw=0.7, label="1e-6 rad")
        ax2.legend(loc="upper left", fontsize=8)
        ax2.grid(True, which="both", alpha=0.3)
    axes[-1, 0].set_xlabel("mission time (s)")
    fig.tight_layout()
    fig.savefig(str(path), dpi=110)
    plt.close(fig)


def spans(t: np.ndarray, flag: np.ndarray) -> list:
    """``[(t_start, t_end), ...]`` of the runs where ``flag`` is true."""
    out = []
    if len(t) == 0:
        return out
    f = np.asarray(flag, dtype=bool)
    d = np.diff(f.astype(int))
    starts = list(np.nonzero(d == 1)[0] + 1)
    ends = list(np.nonzero(d == -1)[0] + 1)
    if f[0]:
        starts.insert(0, 0)
    if f[-1]:
        ends.append(len(f) - 1)
    return [(float(t[a]), float(t[min(b, len(t) - 1)])) for a, b in zip(starts, ends)]


def write_rrd(path: str | Path, run: RunResult, truth_curve=None, onboard=None,
              diff=None, recording_id: str | None = None) -> None:
    """A Rerun recording of the re-run: ``replay/q``, ``replay/sigma3_att_deg``,
    ``replay/mode``, and when given ``replay/err_truth_deg``, ``onboard/q``,
    ``replay/diff_onboard_rad``; all on the ground view's ``onboard_time`` timeline."""
    import rerun as rr

    from ground.view import ONBOARD

    rec = rr.RecordingStream("cubesat-ads-replay", recording_id=recording_id)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    rec.save(str(path))
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)

    def send(entity, t, values, names):
        values = np.asarray(values, dtype=float)
        if values.ndim == 1:
            values = values[:, None]
        if len(t) == 0:
            return
        rec.log(entity, rr.SeriesLines(names=names), static=True)
        rec.send_columns(entity, indexes=[rr.TimeColumn(ONBOARD, duration=np.asarray(t, float))],
                         columns=rr.Scalars.columns(scalars=values))

    ok = run.initialized
    send("replay/q", run.t_s[ok], run.q_ib[ok], ["w", "x", "y", "z"])
    send("replay/sigma3_att_deg", run.t_s[ok], np.degrees(3.0 * run.rows[ok, SIGMA_ATT]),
         ["x", "y", "z"])
    send("replay/mode", run.t_s, run.rows[:, MODE], ["mode"])
    if truth_curve is not None:
        t, e = truth_curve
        send("replay/err_truth_deg", t, e, ["error"])
    if onboard is not None and len(onboard):
        send("onboard/q", onboard.t_s, onboard.q_ib, ["w", "x", "y", "z"])
    if diff is not None:
        t, d = diff
        send("replay/diff_onboard_rad", t, d, ["replay - onboard"])
    rec.flush()
    rec.disconnect()
