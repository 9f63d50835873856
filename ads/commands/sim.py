"""Run the simulated sensor heads: the truth simulator's sensors sent on CAN and/or serial.

The heads send what ``ads.sim.sample_stream`` produces, paced at ``--speed`` x real time, as
the real heads would: CAN frames of drivers/sensors.dbc on any python-can interface, COBS
packets on any serial port. By default, with both transports, the gyro and the magnetometer
go on CAN and the sun heads on serial; with one, everything goes on it (``--route`` changes
this). ``pty`` as the CAN channel or serial port makes a pseudo-terminal pair and prints the
transport string the reader should open, e.g.

    ads sim --scenario pass --speed 10 --can slcan:pty --serial pty --truth out/truth.csv

prints ``reader: can:slcan:/dev/pts/5?sleep_after_open=0`` and ``reader: serial:/dev/pts/7``.
Faults (all seeded by --fault-seed; rates are probabilities, see drivers/faults.py):
--dropout, --noise-burst, --stuck-axis, --time-jump (per sample), --garbage (per serial packet),
--bit-flip (per serial byte / per CAN frame), --wrong-dlc, --unknown-id (per CAN frame).
A broken sensor, for checking that the pipeline notices: --sun-noise-scale F multiplies the sun
heads' angular noise by F (the flight loop keeps its configured noise); the true attitude is
unchanged.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys

HELP = "run simulated sensor heads on CAN and/or serial (with faults and a truth channel)"

KINDS = ("gyro", "mag", "sun")


def _speed(text: str) -> float:
    if text == "max":
        return math.inf
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--speed must be a number or 'max', got {text!r}")
    if not v > 0:
        raise argparse.ArgumentTypeError("--speed must be > 0")
    return v


def _scale(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--sun-noise-scale must be a number, got {text!r}")
    if not (v >= 1.0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"--sun-noise-scale must be >= 1, got {text}")
    return v


def noisier_sun(stream, scale: float, sigma_rad: float, seed: int):
    """``stream`` with each valid sun vector's angular noise raised from ``sigma_rad`` to
    ``scale * sigma_rad`` per axis: an independent perpendicular error of
    ``sqrt(scale^2 - 1) * sigma_rad`` per axis is added and the vector renormalised."""
    import numpy as np

    from ads.samples import SensorKind

    extra = math.sqrt(scale * scale - 1.0) * sigma_rad
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5E5]))
    for s in stream:
        if extra > 0 and getattr(s, "kind", None) is SensorKind.SUN and s.valid:
            v = s.value
            e = rng.normal(0.0, extra, 3)
            e -= v * float(e @ v)          # perpendicular to the true direction
            w = v + e
            s.value[:] = w / np.linalg.norm(w)
        yield s


def _rate(text: str) -> float:
    v = float(text)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"a fault rate is a probability in [0, 1], got {text}")
    return v


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", required=True, help="paper-1000s, orbit, pass, ...")
    p.add_argument("--seed", type=int, default=0, help="simulation seed (default 0)")
    p.add_argument("--speed", type=_speed, default=1.0,
                   help="times real time, or 'max' (default 1)")
    p.add_argument("--duration", type=float, default=None, help="override the scenario length, s")
    p.add_argument("--config", metavar="FILE", default=None,
                   help="configuration file (the TOML of ads fly): simulate its [spacecraft] and "
                        "[sensors.*] (noise, rates, sun heads) instead of SNUSAT-1's default "
                        "grade; written into the --truth log's header")
    p.add_argument("--can", metavar="IFACE", default=None,
                   help="python-can interface string, e.g. slcan:/dev/ttyACM0@115200, "
                        "virtual:chan0, socketcan:vcan0, slcan:pty (a 'can:' prefix is optional)")
    p.add_argument("--serial", metavar="PORT", default=None,
                   help="serial port or pyserial URL[@BAUD], or 'pty' (a loop:// port blocks "
                        "once full: nothing reads it)")
    p.add_argument("--route", default=None,
                   help="which sensor kinds go where, e.g. gyro=can,mag=can,sun=serial")
    p.add_argument("--truth", metavar="FILE", default=None,
                   help="write the truth side channel (sensor-log CSV contract) as it goes")
    p.add_argument("--sent-log", metavar="FILE", default=None,
                   help="write one CSV row per sample the heads produced (for tests)")
    p.add_argument("--start-delay", type=float, default=0.0,
                   help="wait this long (s) after opening the transports before sending")
    p.add_argument("--linger", type=float, default=1.0,
                   help="keep a pty link up this long (s) after the last sample (default 1)")
    p.add_argument("--boot", type=int, default=None,
                   help="the heads' boot counter in their time frames, 0-255 (default: the "
                        "wall clock's second modulo 256, so a restarted ads sim is a new boot)")
    p.add_argument("--quiet", action="store_true", help="no summary on stderr")
    p.add_argument("--sun-noise-scale", type=_scale, default=1.0, metavar="F",
                   help="a broken sun sensor: its angular noise times F (default 1)")
    g = p.add_argument_group("faults (probabilities; see drivers/faults.py)")
    for name, what in (("dropout", "per sample"), ("noise-burst", "per sample: a burst starts"),
                       ("stuck-axis", "per sample: an axis sticks"),
                       ("time-jump", "per sample"), ("garbage", "per serial packet"),
                       ("bit-flip", "per serial byte / per CAN frame"),
                       ("wrong-dlc", "per CAN frame"), ("unknown-id", "per CAN frame")):
        g.add_argument(f"--{name}", type=_rate, default=None, metavar="P", help=what)
    g.add_argument("--burst-s", type=float, default=None, help="noise burst length, s (1)")
    g.add_argument("--burst-sigma", type=float, default=None,
                   help="noise burst 1-sigma in sensor-noise units (20)")
    g.add_argument("--stuck-s", type=float, default=None, help="stuck-axis episode length, s (5)")
    g.add_argument("--fault-seed", dest="seed_faults", type=int, default=0,
                   help="seed of the fault generator (default 0)")


def _routes(args) -> dict[str, str]:
    have = [t for t in ("can", "serial") if getattr(args, t)]
    if not have:
        raise SystemExit("ads sim: give --can and/or --serial")
    if args.route:
        routes = {}
        for item in args.route.split(","):
            kind, _, where = item.partition("=")
            if kind not in KINDS or where not in ("can", "serial", "none"):
                raise SystemExit(f"ads sim: bad --route item {item!r} (kind=can|serial|none)")
            if where != "none" and where not in have:
                raise SystemExit(f"ads sim: --route sends {kind} to {where}, but no --{where}")
            routes[kind] = where
        return routes
    if len(have) == 2:
        return {"gyro": "can", "mag": "can", "sun": "serial"}
    return {k: have[0] for k in KINDS}


def _boot(args) -> int:
    if args.boot is not None:
        if not 0 <= args.boot <= 255:
            raise SystemExit(f"ads sim: --boot must be 0-255, got {args.boot}")
        return args.boot
    import time

    return int(time.time()) % 256


class _Stopped(Exception):
    """SIGTERM: stop sending, close the transports and the side channels."""


def run(args) -> int:
    from ads.samples import SensorKind
    from ads.sim.scenarios import get_scenario
    from drivers.base import SensorLayout
    from drivers.faults import FaultConfig, FaultInjector
    from drivers.registry import open_can_bus, open_serial_port, parse_spec
    from drivers.simheads import CanHeadWriter, SentLog, SerialHeadWriter, TruthWriter, run_heads

    try:
        from ads.sim import sample_stream
    except ImportError:
        from ads.sim.truth import sample_stream

    routes = _routes(args)
    from ads.commands.simulate import described_scenario, description_meta

    try:
        scn = get_scenario(args.scenario, duration_s=args.duration, **described_scenario(args))
    except ValueError as exc:
        raise SystemExit(f"ads sim: {exc}")
    layout = SensorLayout.from_scenario(scn)
    fcfg = FaultConfig(**{k: v for k, v in dict(
        dropout=args.dropout, noise_burst=args.noise_burst, stuck_axis=args.stuck_axis,
        time_jump=args.time_jump, garbage=args.garbage, bit_flip=args.bit_flip,
        wrong_dlc=args.wrong_dlc, unknown_id=args.unknown_id, burst_s=args.burst_s,
        burst_sigma=args.burst_sigma, stuck_s=args.stuck_s, seed=args.seed_faults).items()
        if v is not None})
    links, closers, writers = [], [], {}
    try:
        can_w = ser_w = None
        faults = None
        if fcfg.any:
            from drivers.codecs.can_frames import CanFrameCodec

            ids = [i for pair in CanFrameCodec().ids.values() for i in pair]
            faults = FaultInjector(fcfg, used_can_ids=ids)
        if args.can and "can" in routes.values():
            text = args.can if args.can.startswith("can:") else "can:" + args.can
            iface, _, channel = text[4:].partition(":")
            if channel.split("?")[0].split("@")[0] == "pty":
                from drivers.ptylink import PtyLink

                link = PtyLink()
                links.append(link)
                text = f"can:{iface}:{link.paths[0]}?sleep_after_open=0"
                print(f"reader: can:{iface}:{link.paths[1]}?sleep_after_open=0", flush=True)
            bus = open_can_bus(parse_spec(text))
            closers.append(bus.shutdown)
            can_w = CanHeadWriter(bus, faults)
        if args.serial and "serial" in routes.values():
            text = args.serial if args.serial.startswith("serial:") else "serial:" + args.serial
            if text[7:].split("@")[0] == "pty":
                from drivers.ptylink import PtyLink

                link = PtyLink()
                links.append(link)
                text = f"serial:{link.paths[0]}"
                print(f"reader: serial:{link.paths[1]}", flush=True)
            port = open_serial_port(parse_spec(text), timeout_s=None)
            closers.append(port.close)
            ser_w = SerialHeadWriter(port, faults)
        for kind, where in routes.items():
            w = {"can": can_w, "serial": ser_w}.get(where)
            if w is not None:
                writers[SensorKind(kind)] = w
        meta = scn.meta(args.seed)
        meta.update(description_meta(scn, args.config))
        meta.update({"heads": " ".join(f"{k}={v}" for k, v in routes.items()),
                     "layout": " ".join(f"{c.name}@{c.rate_hz:g}Hz" for c in layout.sensors),
                     "faults": fcfg.describe()})
        n_sun = sum(1 for c in layout.sensors if c.kind is SensorKind.SUN)
        truth = TruthWriter(args.truth, n_sun, meta) if args.truth else None
        if truth is not None:
            closers.append(truth.close)
        sent = SentLog(args.sent_log) if args.sent_log else None
        if sent is not None:
            closers.append(sent.close)
        if args.start_delay > 0:
            import time

            time.sleep(args.start_delay)
        def _on_term(*_):
            raise _Stopped()      # interrupts a blocking write too, then the finally cleans up

        signal.signal(signal.SIGTERM, _on_term)
        try:
            stream = sample_stream(scn, args.seed, truth=truth is not None)
            if args.sun_noise_scale != 1.0:
                from ads.config import suite

                stream = noisier_sun(stream, args.sun_noise_scale,
                                     suite(scn.grade).sun.noise_rad, args.seed)
            stats = run_heads(stream, layout,
                              writers, speed=args.speed, faults=faults, truth=truth,
                              sent_log=sent, boot=_boot(args))
        except _Stopped:
            if not args.quiet:
                print("ads sim: stopped (SIGTERM)", file=sys.stderr)
            return 0
        if not args.quiet:
            print(f"ads sim: {args.scenario} seed {args.seed}: {stats.samples} samples to "
                  f"t={stats.t_last_s:.2f} s in {stats.wall_s:.2f} s wall, {stats.sent} sent, "
                  f"{stats.damaged} damaged by faults; faults: {fcfg.describe()}",
                  file=sys.stderr)
    finally:
        if links and args.linger > 0:
            import time

            time.sleep(args.linger)      # let the reader drain the pty before it hangs up
        for close in reversed(closers):
            try:
                close()
            except Exception as exc:  # report and keep closing the rest
                print(f"ads sim: while closing: {exc}", file=sys.stderr)
        for link in links:
            link.close()
    return 0
