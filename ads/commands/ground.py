"""Ground station: receive MAVLink telemetry, record it losslessly to a .tlog, show it in Rerun.

  ads ground --link udpin:127.0.0.1:14550 --tlog pass.tlog --rrd pass.rrd
  ads ground --link udpin:127.0.0.1:14550 --tlog pass.tlog --serve        # stream on 127.0.0.1:9876
  ads ground --link tcp:127.0.0.1:5760 --key signing.key --alarms ground/alarms.toml
  ads ground --link /dev/ttyUSB0 --baud 57600 --tlog pass.tlog --export pass.parquet
  ads ground verify pass.tlog --key signing.key      # every signature of a recorded pass

The .tlog (pymavlink/MAVProxy format) is the source of truth, written as packets arrive and
handed to the kernel at least every 0.5 s; an .rrd cut short by a crash is rebuilt from it by
`ads replay`. See docs/ground.md.
"""

from __future__ import annotations

HELP = "receive telemetry, record a .tlog, live Rerun view, link statistics, alarms"


def add_arguments(p) -> None:
    p.add_argument("--link", default="udpin:127.0.0.1:14550",
                   help="pymavlink link string: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
                        "tcpin:HOST:PORT, or a serial device (default %(default)s)")
    p.add_argument("--baud", type=int, default=115200, help="serial baud rate (default %(default)s)")
    p.add_argument("--tlog", help="write a MAVLink .tlog here (recommended: it is the source of truth)")
    p.add_argument("--rrd", help="write a Rerun .rrd recording here")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--spawn", action="store_true", help="spawn a local Rerun viewer")
    g.add_argument("--serve", nargs="?", const="127.0.0.1:9876", metavar="ADDR",
                   help="serve the Rerun stream over gRPC on ADDR (default 127.0.0.1:9876; "
                        "loopback unless an address is given)")
    p.add_argument("--key", help="MAVLink 2 signing key file (32 bytes, 64 hex digits or a "
                                 "passphrase): verify signatures, flag unsigned/forged packets")
    p.add_argument("--alarms", help="limits/alarms table (TOML), e.g. ground/alarms.toml")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: run until Ctrl-C)")
    p.add_argument("--export", help="at the end, write the pass as one wide table (.csv or .parquet)")
    p.add_argument("--link-timeout", type=float, default=3.0,
                   help="report the link lost after this many seconds of silence (default %(default)s)")
    p.add_argument("--flush-interval", type=float, default=0.5,
                   help="longest time a packet waits before it is written to the .tlog (s, default %(default)s)")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="action", metavar="ACTION")
    v = sub.add_parser("verify", help="check every MAVLink 2 signature of a recorded .tlog",
                       description="Check every signature of a recorded pass offline and count "
                                   "the results per signing stream and link id (docs/ground.md). "
                                   "Exit 0: every record verifies; 1: some do not; 2: the file "
                                   "or the key cannot be read.")
    v.add_argument("tlog", metavar="PASS.tlog")
    v.add_argument("--key", required=True, metavar="FILE",
                   help="the signing key file (64 hex digits, or a passphrase)")
    v.add_argument("--json", action="store_true", help="print the report as one JSON object")
    v.set_defaults(_run=run_verify)


def run(args) -> int:
    import logging
    import sys

    from ground.alarms import AlarmTable
    from ground.app import GroundStation, Pipeline, open_recording
    from ads.telemetry.signing import load_key
    from ground.receiver import LinkError, Receiver
    from ground.recorder import TlogWriter

    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logger = logging.getLogger("ground")
    if not (args.tlog or args.rrd or args.spawn or args.serve or args.export):
        logger.warning("no --tlog, --rrd, --spawn, --serve or --export: packets are counted, not kept")
    try:
        alarms = AlarmTable.from_file(args.alarms) if args.alarms else None
        key = load_key(args.key) if args.key else None
        receiver = Receiver(args.link, key=key, baud=args.baud, link_timeout_s=args.link_timeout)
    except (LinkError, ValueError, OSError) as exc:     # bad configuration: say what, exit 2
        print(f"ads ground: {exc}", file=sys.stderr)
        return 2
    recorder = sinks = None
    try:    # an output that cannot be written is said in one line before anything is received
        recorder = TlogWriter(args.tlog, flush_interval_s=args.flush_interval) if args.tlog else None
        sinks = open_recording(rrd=args.rrd, spawn=args.spawn, serve=args.serve)
    except (OSError, RuntimeError) as exc:   # Rerun raises RuntimeError naming the path
        where = f"--tlog {args.tlog}" if recorder is None and args.tlog else \
            f"--rrd {args.rrd}" if args.rrd else "the Rerun sink"
        print(f"ads ground: {where}: {getattr(exc, 'strerror', None) or exc}", file=sys.stderr)
        if recorder is not None:
            recorder.close()
        receiver.close()
        return 2
    view = None
    if sinks is not None:
        from ground.view import TelemetryView

        view = TelemetryView(sinks.recording, live=sinks.live)
    exporter = None
    if args.export:
        from ground.export import PassExporter

        exporter = PassExporter()
    pipeline = Pipeline(recorder=recorder, view=view, alarms=alarms, exporter=exporter)
    station = GroundStation(receiver, pipeline)
    logger.info("listening on %s%s", args.link, " (signing: verifying)" if key else "")
    try:
        station.run(args.duration)
    finally:
        pipeline.close()
        receiver.close()
        if sinks is not None:
            sinks.close()
        s = pipeline.stats.snapshot(pipeline.stats.last_recv_s)
        logger.info("received %d packets (%d lost by sequence, %.2f %%), crc errors %d, forged %d, "
                    "unsigned %d, unknown %d; %d recorded; alarms raised %s",
                    s.received, s.lost, s.loss_pct_total, s.crc_errors, s.forged, s.unsigned,
                    s.unknown, recorder.packets if recorder else 0, alarms.raised if alarms else {})
        if exporter is not None:
            n = exporter.write(args.export)
            logger.info("exported %d rows to %s", n, args.export)
    return 0


def run_verify(args) -> int:
    """``ads ground verify PASS.tlog --key FILE``: exit 0 when every record verifies, 1 when any
    does not, 2 when the file or the key cannot be read."""
    import json
    import sys

    from ads.telemetry.signing import KeyFileError, load_key
    from ground.verify import format_report, verify_tlog

    try:
        key = load_key(args.key)
        rep = verify_tlog(args.tlog, key)
    except KeyFileError as exc:
        print(f"ads ground verify: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"ads ground verify: {args.tlog}: cannot read: {exc.strerror or exc}", file=sys.stderr)
        return 2
    print(json.dumps(rep.as_dict()) if args.json else format_report(rep, args.key))
    return 0 if rep.ok else 1
