"""CPU cost of the whole flight process at the nominal rates: CPU seconds per simulated second.

Runs ``ads sim`` (scenario ``orbit``: gyro 20 Hz, magnetometer and five sun heads 10 Hz) on
pseudo-terminal CAN (slcan) and serial, and ``ads fly`` reading them with telemetry at its
default rates (estimate 10 Hz, status 1 Hz, heartbeat 1 Hz) to a UDP receiver on loopback, in
separate processes. Prints

* ``total``: the fly process's user+system CPU time (from ``os.wait4``) over the simulated
  duration, start-up (imports, IGRF coefficients, opening ports) included;
* ``steady``: the median of ``ADS_LOOP_STATUS.cpu_load`` the loop reports about itself
  (process CPU seconds per sensor second over each 1 s status interval), start-up excluded.

Target: under 0.05 (5 % of one core, a small OBC's budget). ``--speed 1`` measures at real time
(idle wake-ups included, the flight case); a higher speed shortens the run.

    python bench/bench_flight.py [--speed 1] [--duration 60]
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time

TARGET = 0.05


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--speed", type=float, default=1.0, help="sensor time per wall time (default 1)")
    p.add_argument("--duration", type=float, default=60.0, help="simulated seconds (default 60)")
    args = p.parse_args(argv)

    from pymavlink import mavutil

    from ads.sim.scenarios import get_scenario
    from ads.telemetry import codec

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    ground = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    codec.attach(ground)
    loads, counts = [], {"n": 0}
    stop = threading.Event()

    def receive():
        while not stop.is_set():
            m = ground.recv_match(blocking=True, timeout=0.2)
            if m is None:
                continue
            counts["n"] += 1
            if m.get_type() == "ADS_LOOP_STATUS":
                loads.append(codec.decode(m).cpu_load)

    th = threading.Thread(target=receive, daemon=True)
    th.start()
    with tempfile.TemporaryDirectory() as tmp:
        sim = subprocess.Popen(
            [sys.executable, "-m", "ads", "sim", "--scenario", "orbit", "--speed", f"{args.speed:g}",
             "--duration", f"{args.duration:g}", "--can", "slcan:pty", "--serial", "pty",
             "--start-delay", "3", "--quiet"],
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=tmp)
        specs = {}
        for _ in range(2):
            spec = sim.stdout.readline().split("reader: ", 1)[1].strip()
            specs[spec.split(":", 1)[0]] = spec
        epoch = get_scenario("orbit").epoch.isoformat()
        fly = subprocess.Popen(
            [sys.executable, "-m", "ads", "fly", "--set", f"can.spec={specs['can']}",
             "--set", f"serial.port={specs['serial'][len('serial:'):]}",
             "--set", f"link.url=udpout:127.0.0.1:{port}", "--set", f'mission.epoch_utc="{epoch}"',
             "--idle-exit", "3", "--start-timeout", "60", "--log-dir", os.path.join(tmp, "rawlog")],
            stderr=subprocess.DEVNULL, cwd=tmp)
        _, status, usage = os.wait4(fly.pid, 0)
        fly.returncode = os.waitstatus_to_exitcode(status)
        sim.wait()
    stop.set()
    th.join(1.0)
    cpu = usage.ru_utime + usage.ru_stime
    steady = statistics.median(loads[2:]) if len(loads) > 4 else float("nan")
    total = cpu / args.duration
    print(f"ads fly at {args.speed:g}x for {args.duration:g} simulated s (gyro 20 Hz, mag 10 Hz, "
          f"5 sun heads 10 Hz, telemetry 10 Hz): {counts['n']} messages received")
    print(f"  total  {cpu:.2f} CPU s = {total:.4f} CPU s per simulated s (start-up included)")
    print(f"  steady {steady:.4f} CPU s per simulated s (median of the loop's own cpu_load)")
    print(f"  target {TARGET}: {'met' if steady < TARGET else 'NOT met'}")
    return 0 if fly.returncode == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
