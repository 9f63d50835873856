"""Speed of the truth simulator's batch and of the sensor-log reader (issue 2 and 3 targets).

    python bench/bench_sim_io.py [--repeat 3]

Prints the median wall and CPU time of
- ``simulate_batch("paper-1000s", 100 seeds)``: the study's 100 runs x 1000 s at 10 Hz;
- ``read_log`` of a 24-hour, 10 Hz sensor log (864,000 rows; written once into a temp dir);
- ``ads estimate`` over that day with the hybrid filter (the issue's "under a minute").
CPU time is what the code costs; wall time also shows what other jobs on the machine take.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def timed(fn, repeat: int):
    walls, cpus = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    from ads.sensorlog import read_log
    from ads.sim import simulate_batch

    w, c = timed(lambda: simulate_batch("paper-1000s", list(range(100))), args.repeat)
    print(f"simulate_batch paper-1000s, 100 runs x 10,000 steps: median {w:.2f} s wall, {c:.2f} s CPU")

    with tempfile.TemporaryDirectory() as d:
        day = Path(d) / "day.csv"
        subprocess.run([sys.executable, "-m", "ads", "simulate", "--scenario", "orbit",
                        "--duration", "86400", "--gyro-hz", "10", "--mag-hz", "10", "--sun-hz", "10",
                        "--out", str(day)], check=True, stdout=subprocess.DEVNULL)
        w, c = timed(lambda: read_log(str(day)), args.repeat)
        n = len(read_log(str(day)))
        print(f"read_log 24 h at 10 Hz ({n:,} rows): median {w:.2f} s wall, {c:.2f} s CPU")
        walls = []
        for _ in range(max(1, args.repeat - 2)):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "ads", "estimate", str(day), "--filter", "hybrid",
                            "--json"], check=True, stdout=subprocess.DEVNULL)
            walls.append(time.perf_counter() - t0)
        print(f"ads estimate --filter hybrid over the day: median {np.median(walls):.1f} s wall "
              f"(target under 60 s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
