"""Run the flight estimator loop: sensors in through the drivers, MAVLink 2 telemetry out.

With no --config, the example configuration shipped in the package (ads/flight/flight.toml,
every key documented there) is used. --set TABLE.KEY=VALUE overrides one key (TOML value, or a
bare word taken as a string). Values a ground station set over MAVLink (the parameter
protocol, docs/telemetry.md) are kept in [params] overlay_file and read back at the next start;
precedence: defaults < file < overlay < --set. Examples:

  ads fly
  ads fly --config flight.toml
  ads fly --set can.interface=slcan --set can.channel=/dev/pts/5 \\
          --set serial.port=/dev/pts/7 --set link.url=udpout:127.0.0.1:14550

Telemetry (docs/telemetry.md): HEARTBEAT 1 Hz from component 1, ATTITUDE_QUATERNION(_COV),
STATUSTEXT, and the cubesat_ads dialect (estimate, covariance, sun and field vectors,
filter/sensor/loop status).
Commands are acted on only when signed ([link] signing_key_file); with no key every command is
refused and counted, unless the configuration sets [link] allow_unsigned_commands = true.

Stops on SIGINT/SIGTERM (within [loop] read_timeout_s; a second signal stops at once), after
--duration seconds of sensor time, or after --idle-exit wall seconds without sensor data, counted
from the last sample, or from the start of the loop while none has arrived (--start-timeout sets
that first wait apart). Exit status: 0 done, 1 stopped with no sensor data ever received, 2
configuration error (bad value, a port, link or log directory that cannot be opened), 130
stopped by a second signal.
"""

from __future__ import annotations

HELP = "run the flight estimator loop with MAVLink telemetry"


def _seconds(text: str) -> float:
    import argparse
    import math

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text!r}")
    return v


def add_arguments(parser) -> None:
    parser.add_argument("--config", metavar="FILE", default=None,
                        help="flight configuration (TOML); default: the shipped example")
    parser.add_argument("--set", metavar="TABLE.KEY=VALUE", action="append", default=[],
                        dest="overrides", help="override one configuration key (repeatable)")
    parser.add_argument("--duration", type=_seconds, default=None, metavar="S",
                        help="stop after this much sensor time (s)")
    parser.add_argument("--idle-exit", type=_seconds, default=None, metavar="S",
                        help="stop when no sensor data has arrived for this many wall seconds, "
                             "counted from the last sample, or from the start of the loop while "
                             "no sample has arrived")
    parser.add_argument("--start-timeout", type=_seconds, default=None, metavar="S",
                        help="while no sample has arrived, stop after this many wall seconds "
                             "from the start of the loop (default: the --idle-exit value)")
    parser.add_argument("--log-dir", default=None, metavar="DIR",
                        help="raw-log directory (overrides [log] dir)")
    parser.add_argument("--speed", default="auto", metavar="N",
                        help="expected speed of sensor time over wall time (a simulation's "
                             "--speed; 1 on board): telemetry is paced to at most 1.5x the "
                             "configured rates times N in any 1 s (default auto: measured from "
                             "the arrivals)")
    parser.add_argument("--print-config", action="store_true",
                        help="print the resolved configuration and exit")
    parser.add_argument("-v", "--verbose", action="store_true", help="log every status text")


def run(args) -> int:
    import logging
    import signal
    import sys

    from ads.flight import config as fc

    try:
        cfg = fc.load(args.config, args.overrides, overlay=True)
    except fc.ConfigError as exc:
        print(f"ads fly: {exc}", file=sys.stderr)
        return 2
    if cfg.overlay:
        print(f"ads fly: parameters kept from earlier sets ({cfg.overlay}): "
              + ", ".join(cfg.overlay_keys), file=sys.stderr)
    if args.print_config:
        sys.stdout.write(fc.to_toml(cfg))
        return 0
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="ads fly: %(message)s", stream=sys.stderr)
    from ads.flight.app import build
    from ads.telemetry.signing import KeyFileError

    if not cfg.link.signing_key_file and not cfg.link.allow_unsigned_commands:
        print(f"ads fly: {cfg.source}: [link] no signing_key_file: telemetry unsigned and every "
              f"command refused (allow_unsigned_commands = true accepts unsigned ones)",
              file=sys.stderr)
    speed = args.speed
    if speed != "auto":
        try:
            speed = float(speed)
            if not speed > 0:
                raise ValueError
        except ValueError:
            print(f"ads fly: --speed must be a number > 0 or 'auto', got {args.speed!r}",
                  file=sys.stderr)
            return 2
    try:
        flight = build(cfg, log_dir=args.log_dir, time_scale=speed)
    except (fc.ConfigError, KeyFileError, ValueError) as exc:
        print(f"ads fly: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # the raw-log directory, a device: the environment, not the code
        what = f"{exc.filename}: " if exc.filename else ""
        print(f"ads fly: {what}{exc.strerror or exc}", file=sys.stderr)
        return 2
    loop = flight.loop
    print(f"ads fly: filter kernels and onboard references ready in {flight.warm_up_s:.1f} s, "
          f"before the ports were opened", file=sys.stderr, flush=True)

    def stop(signum, frame):
        if loop.stop_requested:       # a second signal: stop now (the finally below closes)
            raise KeyboardInterrupt
        loop.stop_requested = True

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    try:
        loop.run(duration_s=args.duration, idle_exit_s=args.idle_exit,
                 start_timeout_s=args.start_timeout)
    finally:
        flight.close()
    ls = loop.lstatus
    first_wait = args.start_timeout if args.start_timeout is not None else args.idle_exit
    if first_wait is not None and ls.steps == 0 and not loop.stop_requested:
        print(f"ads fly: nothing flown: no filter step, no usable sensor data in {first_wait:g} s",
              file=sys.stderr)
        return 1
    print(f"ads fly: {ls.steps} steps, {loop.estimates_sent} estimates sent, "
          f"{ls.missed_samples} gyro samples missed, {ls.late} late, {ls.out_of_order} reordered, "
          f"raw log {flight.rawlog.session if flight.rawlog else 'off'}; paced: "
          + ", ".join(f"{k} {p.deferred} deferred, {p.dropped + len(p.pending)} dropped"
                      for k, p in loop.pacers.items()), file=sys.stderr)
    return 0
