"""The whole chain on simulated sensors, in separate processes over real transports, then replay.

  ads demo [--duration S] [--speed N] [--out DIR] [--json]

What runs (each its own process and process group; logs in DIR/logs/):

  ads sim     the simulated sensor heads of the ``pass`` scenario (a pass that starts 120 s before
              an eclipse entry), gyro and magnetometer as CAN frames over slcan on one
              pseudo-terminal pair, the five sun heads as COBS packets on another; writes the
              truth side channel DIR/truth.csv
  ads fly     the flight loop, configured by DIR/flight.toml (the shipped example with the
              transports, the link and the scenario's epoch and orbit filled in): reads both
              transports, runs the hybrid filter, sends MAVLink 2 to udp 127.0.0.1, writes the
              raw log DIR/rawlog/<UTC start>/ (CAN frames, serial bytes, processed samples)
  ads ground  receives on udp 127.0.0.1, records DIR/pass.tlog and DIR/pass.rrd

Then, in this process: the onboard estimates (from the tlog) against truth; the raw log re-run
offline with another Q_dy (``ads replay sensors``: DIR/replay/ estimates.csv, replay.rrd,
errors.png) against truth; the re-run with the onboard settings against the onboard estimates;
the tlog replayed into Rerun (``ads replay``: DIR/replay_tlog.rrd) and compared with the live
DIR/pass.rrd, by entities and by ``rerun rrd compare --unordered`` (the same chunks, the same data). A table (or, with --json, one JSON object) says how it went.

Judged (``ok`` in the summary, exit status 0 only then; each failed check is printed):
  eclipse_max_deg        onboard error vs truth in eclipse, max < 10 deg (the paper's requirement)
  sun_max_deg            onboard error vs truth on the sun arc, max < 2 deg
  estimate_times_in_pass onboard estimate times within 0 .. duration + 1 s
  estimate_step_max_s    consecutive onboard estimates increasing, at most 1 s apart
  late_fraction          samples the flight loop received too late to use < 2 % of received
  missed_fraction        gyro samples missed < 0.5 % of the gyro steps
  loss_fraction          telemetry packets lost (MAVLink sequence) < 0.1 % of sent
  heartbeat_gap_max_s    longest HEARTBEAT silence at the ground <= 2 s
  rerun_matched          the re-run of the processed samples with the onboard settings
  raw_replay_matched     ... and of the decoded CAN/serial captures: every onboard estimate
                         matched, max difference < 1e-6 rad
  tlog_replay_equal      the tlog replayed into Rerun equals the live recording

Defaults: 360 s of mission time (120 s of sun, then eclipse) at 12x: 30-45 s of flying; the whole
demo took 46 s from a fresh clone on the project's 2-core machine (82 s while it was busy). Ctrl-C stops every child (SIGINT, then
SIGTERM, then SIGKILL to each process group) and keeps the files written so far.
"""

from __future__ import annotations

HELP = "run the whole chain (sim heads -> flight loop -> ground) on real transports, then replay"

DEFAULT_DURATION_S = 360.0
DEFAULT_SPEED = 12.0
DEFAULT_SEED = 1


def add_arguments(p) -> None:
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION_S, metavar="S",
                   help="mission time flown, s (default %(default)g: 120 s of sun, then eclipse)")
    p.add_argument("--speed", type=float, default=DEFAULT_SPEED, metavar="N",
                   help="times real time (default %(default)g)")
    p.add_argument("--out", default="out/demo", metavar="DIR",
                   help="where the files go (default %(default)s)")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help="simulation seed (default 1)")
    p.add_argument("--replay-q-dy", type=float, default=None, metavar="X",
                   help="Q_dy of the offline re-run, rad^2/s^3 (default 1e-10: the dynamics trusted "
                        "280 x more than onboard)")
    p.add_argument("--key", metavar="FILE", default=None,
                   help="sign the telemetry with this key file (64 hex digits or a passphrase); "
                        "the ground verifies it (check the tlog with `ads ground verify`)")
    p.add_argument("--sun-noise-scale", type=float, default=1.0, metavar="F",
                   help="a broken input: the simulated sun heads' noise times F (ads sim "
                        "--sun-noise-scale; default 1); the checks should fail")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def run(args) -> int:
    import sys

    from replay.demo import DemoError, run_demo

    try:
        summary = run_demo(out=args.out, duration_s=args.duration, speed=args.speed,
                           seed=args.seed, replay_q_dy=args.replay_q_dy, key_file=args.key,
                           sun_noise_scale=args.sun_noise_scale,
                           progress=None if args.json else (lambda m: print(m, flush=True)))
    except DemoError as exc:
        print(f"ads demo: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("ads demo: interrupted; every child stopped, files kept", file=sys.stderr)
        return 130
    from replay.demo import failed_checks

    if args.json:
        import json

        print(json.dumps(summary))
    else:
        from replay.demo import format_summary

        print(format_summary(summary))
    for line in failed_checks(summary):
        print(f"ads demo: {line}", file=sys.stderr)
    if not summary.get("ok"):
        print("ads demo: the pass is NOT healthy (exit 1)", file=sys.stderr)
    return 0 if summary.get("ok") else 1
