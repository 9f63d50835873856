"""Replay logged passes: telemetry back into Rerun, raw sensor logs back through the estimator.

  ads replay PASS.tlog [--rrd OUT.rrd | --spawn | --serve] [--speed 1|N|max]
      Re-visualise a pass with the live ground tool's view (the same code: ground.app.Pipeline
      and ground.view.TelemetryView fed the tlog's packets at their recorded times).

  ads replay sensors LOG [--filter NAME] [--q-dy X] [--tlog PASS.tlog] [--truth TRUTH.csv]
                         [--out DIR]
      Re-run the estimator offline on an onboard raw log: a raw-log session directory (its
      processed samples, or with --source raw its CAN log and serial capture decoded by the
      drivers), one of its files, or a sensor-log CSV. Settings default to the session's own
      config.toml; --filter/--q-dy change them. A session without its config.toml is refused
      (its sensor noise, ranges and orbit are unknown) unless --config FILE or
      --shipped-config says which settings to use. With --tlog, compares with the onboard estimates;
      with truth (--truth, a truth.csv up to two directories above the log, or the CSV's own
      q_* columns), against
      truth, split into sun and eclipse. Writes DIR/estimates.csv (the estimate CSV, docs/conventions.md),
      DIR/replay.rrd and DIR/errors.png; prints a table (--json: one JSON object).

  ads replay can LOG --channel SPEC [--speed N]
      Play an onboard CAN log (.asc/.blf, or a session directory's can_NNNN files) onto a bus,
      e.g. --channel can:slcan:/dev/pts/4 or can:socketcan:vcan0, timed by the logged times.

The word "tlog" may be given before PASS.tlog; it is implied when the first argument is a file.
"""

from __future__ import annotations

import argparse

HELP = "replay a pass: tlog into Rerun, raw sensor log through the filter, CAN log onto a bus"

MODES = ("tlog", "sensors", "can")


class _ReplayParser(argparse.ArgumentParser):
    """``ads replay PASS.tlog`` means ``ads replay tlog PASS.tlog``: the file form is what a user
    types most, the explicit sub-commands keep ``--help`` per mode. argparse has no default
    sub-command, so the word is inserted before parsing when the first argument is not one."""

    def parse_known_args(self, args=None, namespace=None):
        if args:
            args = list(args)
            first = next((a for a in args if not a.startswith("-")), None)
            if first is not None and first not in MODES and args[0] not in ("-h", "--help"):
                args.insert(0, "tlog")
        return super().parse_known_args(args, namespace)


def _speed(text):
    from replay.player import parse_speed

    try:
        return parse_speed(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_arguments(p) -> None:
    p.__class__ = _ReplayParser
    sub = p.add_subparsers(dest="mode", metavar="{PASS.tlog,sensors,can}",
                           parser_class=argparse.ArgumentParser)
    sub.required = True

    t = sub.add_parser("tlog", help="a .tlog into the ground tool's Rerun view")
    t.add_argument("tlog", metavar="PASS.tlog")
    t.add_argument("--rrd", metavar="OUT", help="write a Rerun .rrd here")
    g = t.add_mutually_exclusive_group()
    g.add_argument("--spawn", action="store_true", help="spawn a local Rerun viewer")
    g.add_argument("--serve", nargs="?", const="127.0.0.1:9876", metavar="ADDR",
                   help="serve the stream over gRPC (default 127.0.0.1:9876)")
    t.add_argument("--speed", type=_speed, default=None, metavar="1|N|max",
                   help="pacing: 1 = as recorded, N = N times faster, max = at once "
                        "(default: max with only --rrd, else 1)")
    t.add_argument("--alarms", help="evaluate this alarm table (TOML) as the live tool did")
    t.add_argument("--export", help="also write the pass as one wide table (.csv or .parquet)")
    t.add_argument("--key", help="MAVLink 2 signing key file: check signatures as live")
    t.add_argument("--link-timeout", type=float, default=3.0, metavar="S",
                   help="show a gap between packets longer than this as link lost/restored, as "
                        "the live station did (its --link-timeout; default %(default)s)")
    t.add_argument("--json", action="store_true", help="print the summary as JSON")

    s = sub.add_parser("sensors", help="re-run the estimator on an onboard raw log")
    s.add_argument("log", metavar="LOG", help="raw-log directory, samples/can/serial file, or "
                                              "sensor-log CSV")
    s.add_argument("--filter", default=None,
                   choices=("conventional", "bias-aided", "dynamics", "hybrid"),
                   help="filter (default: the onboard one)")
    s.add_argument("--q-dy", type=float, default=None, metavar="X",
                   help="Q_dy, rad^2/s^3 per axis (default: the onboard value)")
    s.add_argument("--tlog", metavar="PASS.tlog", help="compare with the onboard estimates")
    s.add_argument("--truth", metavar="TRUTH.csv",
                   help="truth log (default: truth.csv in the log's directory, its parent or "
                        "grandparent, or the CSV's q_* columns)")
    cg = s.add_mutually_exclusive_group()
    cg.add_argument("--config", metavar="FILE",
                    help="flight configuration (default: the session's config.toml)")
    cg.add_argument("--shipped-config", action="store_true",
                    help="use the shipped example configuration (ads/flight/flight.toml) for a "
                         "session that has no config.toml")
    s.add_argument("--source", choices=("auto", "samples", "raw"), default="auto",
                   help="session directory: processed samples (auto) or the decoded CAN/serial "
                        "captures (raw)")
    s.add_argument("--settle", type=float, default=None, metavar="S",
                   help="seconds after initialisation left out of the statistics (default 20)")
    s.add_argument("--out", metavar="DIR", help="write estimates.csv, replay.rrd, errors.png here")
    s.add_argument("--json", action="store_true", help="print the result as one JSON object")

    c = sub.add_parser("can", help="play a CAN log onto a bus")
    c.add_argument("log", metavar="LOG", help=".asc/.blf CAN log or raw-log directory")
    c.add_argument("--channel", required=True, metavar="SPEC",
                   help="bus: drivers transport string (can:slcan:/dev/pts/4, can:virtual:x, "
                        "can:socketcan:vcan0); the 'can:' prefix is optional")
    c.add_argument("--speed", type=_speed, default=1.0, metavar="N",
                   help="times the logged rate, or max (default 1)")


def run(args) -> int:
    import sys

    try:
        if args.mode == "tlog":
            return _run_tlog(args)
        if args.mode == "sensors":
            return _run_sensors(args)
        return _run_can(args)
    except (FileNotFoundError, ValueError) as exc:
        print(f"ads replay: {exc}", file=sys.stderr)
        return 2


def _run_tlog(args) -> int:
    import json
    import math

    from replay.player import replay_tlog

    speed = args.speed
    if speed is None:
        speed = math.inf if not (args.spawn or args.serve) else 1.0
    alarms = None
    if args.alarms:
        from ground.alarms import AlarmTable

        alarms = AlarmTable.from_file(args.alarms)
    key = None
    if args.key:
        from ads.telemetry.signing import load_key

        key = load_key(args.key)
    if not (args.rrd or args.spawn or args.serve or args.export):
        print("ads replay: no --rrd, --spawn, --serve or --export: counting packets only")
    r = replay_tlog(args.tlog, rrd=args.rrd, spawn=args.spawn, serve=args.serve, speed=speed,
                    alarms=alarms, export=args.export, key=key, link_timeout_s=args.link_timeout)
    summary = {"tlog": args.tlog, "packets": r.packets, "received": r.received, "lost": r.lost,
               "shown": r.view_handled, "alarm_events": len(r.alarm_events), "link_gaps": r.link_gaps,
               "onboard_span_s": r.onboard_last_s if r.onboard_last_s == r.onboard_last_s else None, "wall_s": round(r.wall_s, 3), "rrd": r.rrd}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{args.tlog}: {r.packets} packets ({r.received} decoded, {r.lost} lost by "
              f"sequence), {r.view_handled} shown, {len(r.alarm_events)} alarm events, "
              f"in {r.wall_s:.1f} s" + (f"; wrote {r.rrd}" if r.rrd else ""))
    return 0


def _run_can(args) -> int:
    import signal

    from drivers.registry import open_can_bus, parse_spec
    from replay.player import play_can_log

    spec = args.channel if args.channel.startswith("can:") else "can:" + args.channel
    bus = open_can_bus(parse_spec(spec))
    stopping = []
    old = signal.signal(signal.SIGTERM, lambda *a: stopping.append(1))
    try:
        r = play_can_log(args.log, bus, speed=args.speed, stop=lambda: bool(stopping))
    except KeyboardInterrupt:
        r = None
    finally:
        signal.signal(signal.SIGTERM, old)
        bus.shutdown()
    if r is not None:
        print(f"{args.log}: {r.frames} frames sent to {spec} in {r.wall_s:.1f} s "
              f"({r.errors} refused, {r.skipped} error/remote frames skipped)")
    return 0


def _run_sensors(args) -> int:
    import json

    from replay import readers
    from replay.session import replay_sensors

    config = args.config
    if config is None:
        src = readers.open_raw_log(args.log, args.source)
        if src.kind != readers.KIND_CONTRACT and src.config is None:
            if not args.shipped_config:
                raise ValueError(f"{args.log}: no config.toml beside the raw log, so the settings "
                                 f"it was flown with are unknown; give --config FILE, or "
                                 f"--shipped-config for the shipped example")
            from ads.flight.config import example_path

            config = example_path()
    res = replay_sensors(args.log, filter_name=args.filter, q_dy=args.q_dy, tlog=args.tlog,
                         truth=args.truth, config=config, source=args.source,
                         out=args.out, settle_s=args.settle)
    if args.json:
        print(json.dumps(res.summary()))
    else:
        print(res.table())
    return 0
