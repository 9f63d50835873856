"""Tune the filters from data.

  ads tune allan LOG [--rate HZ] [--png OUT.png] [--json]

From a static recording of a gyro (the spacecraft or the sensor at rest on a bench, thermally
settled, for hours: the longer, the better the rate random walk), the overlapping Allan
deviation of each axis and its IEEE Std 952 fit (``ads.allan``): angle random walk from the
-1/2 slope read at tau = 1 s, bias instability from the floor, rate random walk from the +1/2
slope read at tau = 3 s. Prints a table and the ``[sensors.gyro]`` lines to paste into the
configuration (the worst axis of each term: the filter has one noise level for the three
axes), and draws a log-log PNG with the data and the fitted lines (default: LOG's name with
``_allan.png``; needs matplotlib, the [study] extra).

LOG: a CSV with ``t, gyro_x, gyro_y, gyro_z`` (rad/s; other columns ignored; the sensor-log
contract of docs/conventions.md is one), or an onboard raw-log session directory of ``ads fly``
(its ``samples_NNNN.csv``, the gyro rows), or one of its files. The rate is one over the median
sample interval unless --rate is given; the samples are taken as evenly spaced (a gap longer than
1.5 intervals is an error: the Allan deviation needs a contiguous record).

The Earth's rotation (15 deg/h) is a constant on a static bench and cancels in the Allan
deviation; a recording that moves or warms up does not fit these lines.
"""

from __future__ import annotations

import argparse

HELP = "tune from data: the Allan deviation of a static gyro recording and its IEEE 952 fit"


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="tune", metavar="WHAT", required=True)
    a = sub.add_parser("allan", help="Allan deviation of a static gyro recording, IEEE 952 fit",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    a.add_argument("log", metavar="LOG", help="CSV with t, gyro_x..z, or a raw-log session dir")
    a.add_argument("--rate", type=float, default=None, metavar="HZ",
                   help="sample rate (default: from the median time step)")
    a.add_argument("--png", default=None, metavar="OUT.png",
                   help="the plot (default LOG_allan.png; 'none' for no plot)")
    a.add_argument("--json", action="store_true", help="print the result as one JSON object")


def read_gyro(path: str):
    """``(t (n,), rate (n, 3))`` of the gyro samples of a CSV or a raw-log session directory."""
    from pathlib import Path

    import numpy as np

    from ads.sensorlog import read_log

    p = Path(path)
    files = sorted(p.glob("samples_*.csv")) if p.is_dir() else [p]
    if not files:
        raise ValueError(f"{path}: a directory without samples_NNNN.csv files (a raw-log "
                         f"session of `ads fly` with [log] csv = true)")
    ts, gs = [], []
    for f in files:
        log = read_log(f, required=("t", "gyro_x", "gyro_y", "gyro_z"))
        keep = np.all(np.isfinite(log.gyro_B), axis=1)
        ts.append(log.t[keep])
        gs.append(log.gyro_B[keep])
    t = np.concatenate(ts)
    g = np.concatenate(gs)
    if t.size < 100:
        raise ValueError(f"{path}: {t.size} gyro samples; a static recording of hours is needed")
    return t, g


def run(args) -> int:
    import json
    import math
    import sys
    from pathlib import Path

    import numpy as np

    from ads.allan import fit_ieee952, overlapping_adev

    try:
        t, g = read_gyro(args.log)
        dt = np.diff(t)
        step = float(np.median(dt))
        if not step > 0:
            raise ValueError(f"{args.log}: the time column does not advance")
        rate = args.rate or 1.0 / step
        big = np.flatnonzero(dt > 1.5 * step)
        if big.size:
            k = int(big[0])
            raise ValueError(f"{args.log}: a gap of {dt[k]:.3g} s after t = {t[k]:.6g} s (sample "
                             f"interval {step:.3g} s): the Allan deviation needs a contiguous "
                             f"recording")
        tau, adev, clusters = overlapping_adev(g, rate)
    except (ValueError, OSError) as exc:
        print(f"ads tune allan: {exc}", file=sys.stderr)
        return 2
    T = g.shape[0] / rate
    fits = [fit_ieee952(tau, adev[:, i], clusters, T) for i in range(3)]
    axes = "xyz"
    arw = max(f.arw_rad_sqrt_s for f in fits)
    rrw = max(f.rrw_rad_s_sqrt_s for f in fits)
    bi = max(f.bias_instability_rad_s for f in fits)
    from_floor = any(f.rrw_from_floor for f in fits)
    deg = 180.0 / math.pi
    lines = [
        "[sensors.gyro]",
        f"# from {Path(args.log.rstrip('/')).name}: {T / 3600:.2f} h at {rate:.6g} Hz (ARW and RRW "
        f"do not depend on the sample rate)",
        f"arw_rad_sqrt_s = {arw:.5g}       # {arw * deg * 60:.3g} deg/sqrt(h) (worst axis)",
        f"rrw_rad_s_sqrt_s = {rrw:.5g}     # "
        + (f"from the bias instability {bi * deg * 3600:.3g} deg/h (no +1/2 slope in "
           f"{T / 3600:.2g} h)" if from_floor else "the +1/2 slope read at 3 s (worst axis)"),
        f"# bias instability {bi:.4g} rad/s = {bi * deg * 3600:.3g} deg/h (the floor)",
    ]
    png = None
    if (args.png or "").lower() != "none":
        png = args.png or str(Path(args.log.rstrip("/")).with_suffix("")) + "_allan.png"
        try:
            _plot(png, tau, adev, fits, args.log, T)
        except ImportError:
            print("ads tune allan: no matplotlib (pip install 'cubesat-ads[study]'): no plot",
                  file=sys.stderr)
            png = None
    if args.json:
        print(json.dumps({
            "log": args.log, "rate_hz": rate, "samples": int(g.shape[0]), "duration_s": T,
            "tau_s": tau.tolist(), "adev_rad_s": adev.T.tolist(),
            "axes": {a: {"arw_rad_sqrt_s": f.arw_rad_sqrt_s,
                         "bias_instability_rad_s": f.bias_instability_rad_s,
                         "rrw_rad_s_sqrt_s": f.rrw_rad_s_sqrt_s, "floor_tau_s": f.floor_tau_s,
                         "rrw_from_floor": f.rrw_from_floor} for a, f in zip(axes, fits)},
            "toml": "\n".join(lines), "png": png}))
        return 0
    print(f"{args.log}: {g.shape[0]} gyro samples at {rate:.4g} Hz ({T / 3600:.2f} h)")
    print(f"{'axis':<6}{'ARW rad/sqrt(s)':>17}{'deg/sqrt(h)':>13}{'bias inst. rad/s':>18}"
          f"{'deg/h':>8}{'at tau s':>10}{'RRW rad/s^1.5':>15}")
    for a, f in zip(axes, fits):
        print(f"{a:<6}{f.arw_rad_sqrt_s:>17.4g}{f.arw_rad_sqrt_s * deg * 60:>13.4g}"
              f"{f.bias_instability_rad_s:>18.4g}{f.bias_instability_rad_s * deg * 3600:>8.3g}"
              f"{f.floor_tau_s:>10.4g}{f.rrw_rad_s_sqrt_s:>15.4g}"
              + ("  (from the floor)" if f.rrw_from_floor else ""))
    print("\nPaste into the configuration (docs/your-spacecraft.md):\n")
    print("\n".join(lines))
    if png:
        print(f"\nwrote {png}")
    return 0


def _plot(path, tau, adev, fits, title, T) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(7.5, 5.5))
    colors = ("tab:blue", "tab:orange", "tab:green")
    tt = np.logspace(np.log10(tau[0]), np.log10(tau[-1]), 200)
    for i, (f, c) in enumerate(zip(fits, colors)):
        ax.loglog(tau, adev[:, i], "o", ms=3.5, color=c, label=f"gyro_{'xyz'[i]} data")
        m = f.model(tt)
        ax.loglog(tt, m["arw"], "--", color=c, lw=0.9)
        if not f.rrw_from_floor:
            ax.loglog(tt, m["rrw"], ":", color=c, lw=1.2)
        ax.loglog(tt, m["bias"], "-.", color=c, lw=0.8)
        ax.loglog(tt, m["sum"], "-", color=c, lw=1.0, alpha=0.6)
        ax.loglog([1.0], [f.arw_rad_sqrt_s], "s", color=c, mfc="none", ms=8)
        if not f.rrw_from_floor:
            ax.loglog([3.0], [f.rrw_rad_s_sqrt_s], "^", color=c, mfc="none", ms=8)
    ax.plot([], [], "k--", lw=0.9, label="ARW line, slope -1/2 (square: N at 1 s)")
    ax.plot([], [], "k:", lw=1.2, label="RRW line, slope +1/2 (triangle: K at 3 s)")
    ax.plot([], [], "k-.", lw=0.8, label="bias instability floor 0.664 B")
    ax.plot([], [], "k-", lw=1.0, alpha=0.6, label="fitted sum")
    ax.set_xlabel("cluster time tau (s)")
    ax.set_ylabel("overlapping Allan deviation (rad/s)")
    ax.set_title(f"{title}: {T / 3600:.2f} h (IEEE Std 952 fit)", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
