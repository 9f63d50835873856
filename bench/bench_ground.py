"""Ground-station throughput from a 30-minute tlog, beside pymavlink's own mavlogdump.

    python bench/bench_ground.py [--minutes 30] [--repeat 3]

Generates a pass of ``--minutes`` at the flight loop's nominal telemetry rates (ground.synth:
61 messages/s, the rates of docs/telemetry.md) as a .tlog, then times, ``--repeat`` times each:

* ``parse``: read the tlog through pymavlink (``mavutil.mavlogfile``, the reader mavlogdump
  uses) with the project's dialect and classify every packet (ground.receiver.packets_from_tlog);
* ``parse+record+rerun``: the same plus the whole ground pipeline: a new .tlog written, link
  statistics, the alarm table (ground/alarms.toml) and the Rerun view logged to an .rrd file;
* ``mavlogdump -q``: pymavlink's ``mavlogdump.py --quiet`` on the same file, as a subprocess
  (process start included; it decodes with its default ardupilotmega dialect, so the custom
  messages are UNKNOWN to it, which is less work than decoding them);
* ``mavlogdump > /dev/null``: the same printing every message, its normal use.

Prints the median of each in messages per second and as a multiple of the nominal rate; the
target is at least 50x the nominal telemetry rate for ``parse+record+rerun``.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def make_tlog(path: Path, minutes: float) -> int:
    from ground.recorder import TlogWriter
    from ground.synth import synth_stream

    t0 = 1.765e9
    n = 0
    with TlogWriter(path, flush_interval_s=5.0) as w:
        for p in synth_stream(minutes * 60.0, seed=1):
            w.write(p.data, t0 + p.t_s)
            n += 1
    return n


def run_parse(tlog: Path) -> int:
    from ground.receiver import packets_from_tlog

    return sum(1 for _ in packets_from_tlog(tlog))


def run_pipeline(tlog: Path, out_dir: Path) -> int:
    import rerun as rr

    from ground.alarms import AlarmTable
    from ground.app import Pipeline
    from ground.receiver import packets_from_tlog
    from ground.recorder import TlogWriter
    from ground.view import TelemetryView

    rec = rr.RecordingStream("cubesat-ads-bench")
    rec.save(str(out_dir / "bench.rrd"))
    pipe = Pipeline(recorder=TlogWriter(out_dir / "copy.tlog"), view=TelemetryView(rec),
                    alarms=AlarmTable.from_file(ROOT / "ground" / "alarms.toml"))
    n = 0
    for p in packets_from_tlog(tlog):
        pipe.handle_packet(p)
        n += 1
    pipe.close()
    rec.flush()
    rec.disconnect()
    return n


def run_mavlogdump(tlog: Path, quiet: bool) -> None:
    exe = shutil.which("mavlogdump.py")
    if exe is None:
        raise SystemExit("mavlogdump.py (pymavlink) not on PATH")
    args = [sys.executable, exe] + (["-q"] if quiet else []) + [str(tlog)]
    subprocess.run(args, check=True, stdout=subprocess.DEVNULL)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    from ground.synth import NOMINAL_MSG_PER_S

    with tempfile.TemporaryDirectory(prefix="bench_ground_") as tmp:
        tmp = Path(tmp)
        tlog = tmp / "pass.tlog"
        t = time.perf_counter()
        n = make_tlog(tlog, args.minutes)
        print(f"tlog: {args.minutes:g} min at {NOMINAL_MSG_PER_S:g} msg/s nominal -> {n} messages, "
              f"{tlog.stat().st_size / 1e6:.1f} MB (generated in {time.perf_counter() - t:.1f} s)")
        cases = {
            "parse (pymavlink + dialect + classify)": lambda: run_parse(tlog),
            "parse+record+rerun (whole pipeline)": lambda: run_pipeline(tlog, tmp),
            "mavlogdump -q (subprocess)": lambda: run_mavlogdump(tlog, True),
            "mavlogdump > /dev/null (subprocess)": lambda: run_mavlogdump(tlog, False),
        }
        times: dict[str, list[float]] = {k: [] for k in cases}
        for _ in range(args.repeat):     # interleaved, so load on the machine hits all alike
            for name, fn in cases.items():
                t = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t)
        print(f"median of {args.repeat} runs:")
        for name, ts in times.items():
            med = statistics.median(ts)
            rate = n / med
            print(f"  {name:42s} {med:7.2f} s  {rate:9.0f} msg/s  {rate / NOMINAL_MSG_PER_S:6.0f}x nominal")
        pipe = n / statistics.median(times["parse+record+rerun (whole pipeline)"])
        ok = pipe >= 50 * NOMINAL_MSG_PER_S
        print(f"target >= 50x nominal for the whole pipeline: {'met' if ok else 'NOT met'} "
              f"({pipe / NOMINAL_MSG_PER_S:.0f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
