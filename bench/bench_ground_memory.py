"""Ground station memory over a long pass with the Rerun view on: RSS at the start and the end.

    python bench/bench_ground_memory.py                    # 2-hour pass, .tlog + .rrd + alarms
    python bench/bench_ground_memory.py --serve            # also the live stream (--serve proxy)
    python bench/bench_ground_memory.py --dead-viewer      # a live sink nobody takes
    python bench/bench_ground_memory.py --dead-viewer --no-watch --hours 0.1   # as before

A synthetic pass (``ground.synth``, the flight loop's nominal 61 messages/s) goes over real UDP
on 127.0.0.1 into the station's own parts (``Receiver`` -> ``Pipeline``: ``TlogWriter``, link
statistics, alarm table, ``TelemetryView`` to an ``.rrd`` file and, with ``--serve``, to the
``rerun --serve-grpc`` proxy). It is sent faster than real time (the sender stays at most 2000
datagrams ahead of the receiver), but the receiver's clock is the pass's own: each packet is
received at its mission time, so every time-driven part (the view's 300 s archive chunks, the
0.25 s live flushes, the 10 s link window) behaves as in a real 2-hour pass.

Printed: RSS of this process (the station) at the start, after the first 10 minutes of pass
(every buffer at its steady size), every 10 minutes and at the end; with ``--serve`` also the
proxy's RSS (it keeps up to ``ground.app.SERVE_MEMORY_LIMIT`` for late viewers). The target:
the station's RSS from 10 minutes to the end within 10 MB.
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ground.alarms import AlarmTable  # noqa: E402
from ground.app import Pipeline, PortWatch, open_recording  # noqa: E402
from ground.receiver import Receiver  # noqa: E402
from ground.recorder import TlogWriter  # noqa: E402
from ground.synth import NOMINAL_MSG_PER_S, synth_stream  # noqa: E402
from ground.view import TelemetryView  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
T0_UNIX_S = 1_800_000_000.0


def rss_mb(pid: int | str = "self") -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=2.0, help="pass length (default 2)")
    ap.add_argument("--serve", action="store_true", help="also stream live to a --serve proxy")
    ap.add_argument("--dead-viewer", action="store_true",
                    help="also a live stream to a port where no viewer listens")
    ap.add_argument("--no-watch", action="store_true",
                    help="feed the live stream whether a viewer listens or not (the view before "
                         "PortWatch): with --dead-viewer, shows the SDK keeping every row")
    ap.add_argument("--speed", type=float, default=None,
                    help="at most this many seconds of pass per second of wall time (default: "
                         "as fast as the station takes it)")
    ap.add_argument("--out", help="directory for pass.tlog / pass.rrd (default: a temp dir)")
    args = ap.parse_args()

    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_ground_mem_"))
    out.mkdir(parents=True, exist_ok=True)
    duration_s = args.hours * 3600.0
    port = free_port()
    now_s = [T0_UNIX_S]                    # the pass's clock: mission time of the last sent packet

    sinks = open_recording(rrd=out / "pass.rrd",
                           serve=f"127.0.0.1:{free_port()}" if args.serve else None)
    live, watch = sinks.live, sinks.live_watch
    if args.dead_viewer:
        import rerun as rr

        dead = free_port()
        live = rr.RecordingStream("cubesat-ads", recording_id="bench", send_properties=False)
        live.set_sinks(rr.GrpcSink(f"rerun+http://127.0.0.1:{dead}/proxy"))
        watch = PortWatch("127.0.0.1", dead)
    view = TelemetryView(sinks.recording, live=live, live_check=None if args.no_watch else watch)
    pipe = Pipeline(recorder=TlogWriter(out / "pass.tlog"), view=view,
                    alarms=AlarmTable.from_file(ROOT / "ground" / "alarms.toml"))
    rx = Receiver(f"udpin:127.0.0.1:{port}", clock=lambda: now_s[0], link_timeout_s=3.0)

    n_total = int(round(duration_s * NOMINAL_MSG_PER_S))

    def handled() -> int:
        return sum(pipe.stats.counts.values())

    sent = [0]
    done = threading.Event()

    def send() -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        w_start = time.monotonic()
        for p in synth_stream(duration_s, seed=1):
            while sent[0] - handled() > 2000 and not done.is_set():
                time.sleep(0.001)
            if args.speed:
                lead = p.t_s / args.speed - (time.monotonic() - w_start)
                if lead > 0:
                    time.sleep(lead)
            now_s[0] = T0_UNIX_S + p.t_s
            sock.sendto(p.data, ("127.0.0.1", port))
            sent[0] += 1
        sock.close()
        done.set()

    print(f"pass {args.hours:g} h at {NOMINAL_MSG_PER_S:g} msg/s nominal: {n_total} packets; "
          f"out {out}" + ("; live --serve" if args.serve else "")
          + ("; live to a dead viewer" if args.dead_viewer else ""), flush=True)
    rss0 = rss_mb()
    print(f"RSS at start: {rss0:.1f} MB", flush=True)
    th = threading.Thread(target=send, daemon=True)
    w0 = time.monotonic()
    th.start()
    marks = {}
    next_mark_s = 600.0
    while not (done.is_set() and handled() >= sent[0]):
        packets, events = rx.poll(0.05)
        for p in packets:
            pipe.handle_packet(p)
        for ev in events:
            pipe.handle_link_event(ev)
        if not packets:
            pipe.idle()
            if done.is_set():
                break
        pipe.tick()
        t_pass = now_s[0] - T0_UNIX_S
        if t_pass >= next_mark_s:
            marks[next_mark_s] = rss_mb()
            extra = ""
            if sinks.server is not None:
                extra = f", --serve proxy {rss_mb(sinks.server.pid):.1f} MB"
            print(f"  pass {t_pass / 60:5.0f} min: {pipe.stats.received:7d} packets, "
                  f"RSS {marks[next_mark_s]:.1f} MB{extra}", flush=True)
            next_mark_s += 600.0
    th.join()
    rss_end = rss_mb()
    srv_end = rss_mb(sinks.server.pid) if sinks.server is not None else None
    pipe.close()
    rx.close()
    sinks.close()
    wall = time.monotonic() - w0
    s = pipe.stats
    warm = marks.get(600.0, rss0)
    print(f"received {s.received} of {sent[0]} sent ({s.lost} lost by sequence), "
          f"{pipe.recorder.recorded} recorded, live rows dropped (no viewer) {view.live_dropped}; "
          f"{wall:.0f} s wall")
    print(f"RSS at start: {rss0:.1f} MB; after 10 min of pass: {warm:.1f} MB; at the end: "
          f"{rss_end:.1f} MB; end - 10 min: {rss_end - warm:+.1f} MB; max "
          f"{max([rss_end, *marks.values()]):.1f} MB"
          + (f"; --serve proxy at the end {srv_end:.1f} MB" if srv_end is not None else ""))
    ok = abs(rss_end - warm) <= 10.0
    print("flat within 10 MB: " + ("yes" if ok else "NO"))
    return 0 if ok else 1


if __name__ == "__main__":
    os.environ.setdefault("NUMBA_CACHE_DIR", str(Path(tempfile.gettempdir()) / "nbc_bench"))
    raise SystemExit(main())
