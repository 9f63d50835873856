"""Driver throughput on one core, against the nominal sensor traffic.

Nominal traffic (ads.config rates): gyro 20 Hz, magnetometer 10 Hz, five sun heads 10 Hz each
= 80 samples/s; on CAN two 8-byte frames per sample = 160 frames/s; on serial one 25-byte
packet per sample = 2000 bytes/s. Target: at least 100x nominal on one core (nominal traffic
costs under 1 % of a core).

Measured, each with the traffic mix above (a 60 s slice of the ``orbit`` scenario, repeated):

* serial deframer: bytes -> RawReading (``Deframer.feed`` in 4 KiB reads), MB/s
* serial reader: bytes -> checked body-frame Sample (``SerialSensorBus`` on a pty, which is
  what a UART device looks like to pyserial)
* CAN decoder: (id, data) -> RawReading (``CanFrameDecoder.feed``), frames/s
* CAN reader: python-can Message -> Sample through ``CanSensorBus`` on the ``virtual`` interface

Run: ``python bench/bench_drivers.py [--seconds 60]``. Single process, single thread.
"""

from __future__ import annotations

import argparse
import os
import time
import tty

import can

from ads.sim.truth import sample_stream
from ads.sim.scenarios import get_scenario
from drivers.base import SensorLayout
from drivers.can import CanSensorBus
from drivers.codecs.can_frames import CanFrameDecoder
from drivers.codecs.serial_frames import Deframer
from drivers.serial import SerialSensorBus
from drivers.simheads import CanHeadWriter, SerialHeadWriter, SimHeads

NOMINAL_SAMPLES_S = 20 + 10 + 5 * 10
NOMINAL_FRAMES_S = 2 * NOMINAL_SAMPLES_S
NOMINAL_BYTES_S = 25 * NOMINAL_SAMPLES_S


class _Collect:
    """A stand-in bus/port that keeps what the head writers send."""

    def __init__(self):
        self.frames, self.data = [], bytearray()

    def send(self, msg, timeout=None):
        self.frames.append(msg)

    def write(self, b):
        self.data += b


def _traffic(seconds: float):
    scn = get_scenario("orbit", duration_s=seconds)
    layout = SensorLayout.from_scenario(scn)
    samples = list(sample_stream(scn, 1, truth=False))
    heads = SimHeads(layout)
    sink = _Collect()
    cw, sw = CanHeadWriter(sink), SerialHeadWriter(sink)
    for s in samples:
        cw.send(heads.reading(s, cw.tick_s, cw.seq_mod, cw.t_mod))
        sw.send(heads.reading(s, sw.tick_s, sw.seq_mod, sw.t_mod))
    sw.flush()
    return layout, samples, sink.frames, bytes(sink.data)


def _best(fn, repeat=3):
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        n = fn()
        best = min(best, time.perf_counter() - t0)
    return n, best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="traffic slice length, s")
    args = ap.parse_args(argv)
    layout, samples, frames, stream = _traffic(args.seconds)
    pairs = [(m.arbitration_id, bytes(m.data)) for m in frames]
    print(f"traffic: {len(samples)} samples of the orbit scenario ({args.seconds:g} s), "
          f"{len(frames)} CAN frames, {len(stream)} serial bytes")
    rows = []

    def deframe():
        d = Deframer()
        n = 0
        for i in range(0, len(stream), 4096):
            n += len(d.feed(stream[i:i + 4096]))
        assert n == len(samples), n
        return len(stream)

    nbytes, dt = _best(deframe)
    rows.append(("serial deframer", nbytes / dt / 1e6, "MB/s", nbytes / dt / NOMINAL_BYTES_S))

    def serial_reader():
        master, slave = os.openpty()
        tty.setraw(slave)
        r = SerialSensorBus(f"serial:{os.ttyname(slave)}", layout=layout, max_skew_s=1e9)
        n = 0
        for i in range(0, len(stream), 2048):
            os.write(master, stream[i:i + 2048])
            while r._port.in_waiting:            # drain before the pty buffer fills
                n += len(r.poll(0.0))
        assert n == len(samples), n
        r.close()
        os.close(master)
        os.close(slave)
        return len(stream)

    nbytes, dt = _best(serial_reader)
    rows.append(("serial reader -> Sample", nbytes / dt / 1e6, "MB/s",
                 nbytes / dt / NOMINAL_BYTES_S))

    def can_decode():
        d = CanFrameDecoder()
        feed = d.feed
        n = 0
        for fid, data in pairs:
            n += feed(fid, data) is not None
        assert n == len(samples), n
        return len(pairs)

    nfr, dt = _best(can_decode)
    rows.append(("CAN decoder", nfr / dt, "frames/s", nfr / dt / NOMINAL_FRAMES_S))

    def can_reader():
        tx = can.Bus(interface="virtual", channel="bench-drivers")
        rx = CanSensorBus(can.Bus(interface="virtual", channel="bench-drivers"),
                          layout=layout, max_skew_s=1e9)
        n = 0
        for k in range(0, len(frames), 512):
            for m in frames[k:k + 512]:
                tx.send(m)
            n += len(rx.poll(0.0))
        n += len(rx.poll(0.0))
        assert n == len(samples), n
        tx.shutdown()
        rx._bus.shutdown()
        return len(frames)

    nfr, dt = _best(can_reader)
    rows.append(("CAN reader (virtual) -> Sample", nfr / dt, "frames/s",
                 nfr / dt / NOMINAL_FRAMES_S))

    print(f"nominal: {NOMINAL_SAMPLES_S} samples/s = {NOMINAL_FRAMES_S} CAN frames/s = "
          f"{NOMINAL_BYTES_S} serial bytes/s")
    for name, value, unit, ratio in rows:
        verdict = "ok" if ratio >= 100 else "BELOW 100x"
        print(f"{name:32s} {value:12.3f} {unit:9s} {ratio:9.0f}x nominal  {verdict}")
    return 0 if all(r[3] >= 100 for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
