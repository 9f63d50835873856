"""Reproduce the paper's experiments (section 4) and map where its method pays off.

  ads study table3 [--json]               Table 3: disturbance torques, computed vs the paper
  ads study sweep  [--runs 100] ...       section 4.1: Figs. 6-7 and Table 4 (Monte Carlo)
  ads study orbit  [--out DIR] [--json]   section 4.2: Figs. 8-9 over one orbit with real eclipse
  ads study regime [--out DIR] [--json]   which filter wins, by gyro grade, disturbance, eclipse
  ads study variants [--runs 16]          dipole / magnetometer-bias states, FDIR vs the paper

Every campaign runs the filter that flies (the one core of ads.filters, its compiled form when
Numba is installed), in its flight configuration by default: the magnetometer's residual bias
carried as Schmidt consider states (--no-consider-mag-bias: the paper's form, the bias folded
into the white noise), stuck-axis handling and every robustness check; each output says which.
Monte Carlo campaigns run batched (every run of a batch advanced by one compiled call), on
--workers local processes (default: every core) or on a Dask scheduler (--dask
tcp://HOST:8786); the results are the same every way for the same --seed. Each campaign writes ``campaign.json`` (parameters
and per-run seeds) beside its figures, so any single run can be re-run alone.
"""

from __future__ import annotations

import argparse
import json
import sys

HELP = "paper reproduction study: Table 3, the Q_dy sweep (Figs. 6-7, Table 4), orbit, regime map"


def parse_float_list(text: str) -> list[float]:
    """``"1e-7,5e-7,1e-6"`` -> floats, or ``"A:B:N"`` -> N log-spaced values from A to B."""
    text = text.strip()
    try:
        if ":" in text:
            parts = text.split(":")
            if len(parts) != 3:
                raise ValueError
            a, b, n = float(parts[0]), float(parts[1]), int(parts[2])
            if a <= 0 or b <= 0 or n < 1:
                raise ValueError
            if n == 1:
                return [a]
            import numpy as np

            return [float(v) for v in np.logspace(np.log10(a), np.log10(b), n)]
        vals = [float(v) for v in text.split(",") if v.strip()]
        if not vals:
            raise ValueError
        return vals
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a comma list (1e-7,5e-7) or START:STOP:COUNT log range, got {text!r}"
        ) from None


def _cores() -> int:
    import os

    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:      # not Linux
        return max(1, os.cpu_count() or 1)


def _add_campaign(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default=None, help="directory for figures, tables and campaign.json")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object")
    p.add_argument("--seed", type=int, default=2016, help="root seed of the campaign (default 2016)")
    p.add_argument("--workers", type=int, default=_cores(),
                   help=f"local worker processes (default {_cores()}: every core)")
    p.add_argument("--consider-mag-bias", dest="consider_mag_bias", action="store_true",
                   default=True,
                   help="the flight configuration: magnetometer bias as Schmidt consider states "
                        "(default)")
    p.add_argument("--no-consider-mag-bias", dest="consider_mag_bias", action="store_false",
                   help="the paper's form: the magnetometer bias folded into the white noise")
    p.add_argument("--dask", metavar="ADDRESS", default=None,
                   help="submit to a running dask.distributed scheduler, e.g. tcp://127.0.0.1:8786")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="study", metavar="STUDY", required=True)

    p = sub.add_parser("table3", help="Table 3: disturbance torques, computed vs the paper")
    p.add_argument("--json", action="store_true", help="print one JSON object")

    p = sub.add_parser("sweep", help="section 4.1: max/RMS error vs Q_dy and disturbance",
                       description=(
                           "Monte Carlo of the paper-1000s scenario (sun lost after 300 s, "
                           "magnetic sinusoid). Q_dy is the continuous-time PSD of the "
                           "dynamics-error process noise, ((rad/s^2)^2/Hz = rad^2/s^3), per axis; "
                           "||Q_dy|| is its 2-norm (the per-axis value)."))
    p.add_argument("--runs", type=int, default=100, help="Monte Carlo runs per cell (default 100)")
    p.add_argument("--q-dy", type=parse_float_list, default=parse_float_list("1e-11:1e-1:11"),
                   help="Q_dy values: list or START:STOP:COUNT log range (default 1e-11:1e-1:11)")
    p.add_argument("--tau", type=parse_float_list, default=parse_float_list("1e-7,5e-7,1e-6"),
                   help="disturbance amplitudes, N m (default 1e-7,5e-7,1e-6)")
    p.add_argument("--filters", default="dynamics,conventional,bias-aided",
                   help="comma list of filters; the first Q_dy-dependent one is swept "
                        "(default dynamics,conventional,bias-aided)")
    p.add_argument("--grade", default="default", help="sensor grade from ads.config.GRADES")
    p.add_argument("--duration", type=float, default=None, help="override the run length, s")
    _add_campaign(p)

    p = sub.add_parser("orbit", help="section 4.2: one orbit with real eclipse (Figs. 8-9)")
    p.add_argument("--q-dy", type=float, default=None,
                   help="Q_dy of the dynamics-aided and hybrid filters (default: the filters' own)")
    p.add_argument("--grade", default="default", help="sensor grade from ads.config.GRADES")
    p.add_argument("--runs", type=int, default=1, help="Monte Carlo runs (default 1: the figure run)")
    _add_campaign(p)

    from ads.study.variants import FILTERS as VARIANT_FILTERS

    p = sub.add_parser("variants", help="the estimation beyond the paper (dipole and "
                       "magnetometer-bias states, gyro FDIR) against the paper's filters, one orbit")
    p.add_argument("--runs", type=int, default=16, help="seeds per gyro grade (default 16)")
    p.add_argument("--grades", default="default,low-cost",
                   help="comma list of sensor grades (default default,low-cost)")
    p.add_argument("--filters", default=",".join(VARIANT_FILTERS),
                   help=f"comma list of filters (default {','.join(VARIANT_FILTERS)})")
    p.add_argument("--duration", type=float, default=None, help="shorten the orbit, s (tests)")
    _add_campaign(p)

    p = sub.add_parser("regime", help="map of the best filter by gyro grade, disturbance, eclipse")
    p.add_argument("--runs", type=int, default=8,
                   help="Monte Carlo runs per cell (default 8: Q_dy chosen on 4, errors from 4)")
    p.add_argument("--quick", action="store_true", help="a 2x2x2 map for a smoke test")
    p.add_argument("--torques", choices=("sinusoid", "physical"), default="sinusoid",
                   help="sinusoid: the paper's magnetic sinusoid, levels in N m, the paper's "
                        "filters (default); physical: gravity gradient, residual dipole, drag and "
                        "solar pressure, levels the dipole's strength (A m^2), the paper's hybrid "
                        "beside its dipole / magnetometer-bias options")
    p.add_argument("--from", dest="from_archive", metavar="CAMPAIGN_JSON", default=None,
                   help="do not run: decide and draw from the per-run errors of an earlier "
                        "campaign.json")
    _add_campaign(p)


def run(args: argparse.Namespace) -> int:
    if args.study == "table3":
        return _table3(args)
    if args.study == "sweep":
        from ads.study.sweep import run_cli

        return run_cli(args)
    if args.study == "orbit":
        from ads.study.orbit import run_cli

        return run_cli(args)
    if args.study == "variants":
        from ads.study.variants import run_cli

        return run_cli(args)
    if args.study == "regime":
        from ads.study.regime import run_cli

        return run_cli(args)
    raise SystemExit(f"unknown study {args.study!r}")  # argparse prevents this


def _table3(args: argparse.Namespace) -> int:
    from ads.study.table3 import table3_record, table3_text

    if args.json:
        json.dump(table3_record(), sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        sys.stdout.write(table3_text())
    return 0
