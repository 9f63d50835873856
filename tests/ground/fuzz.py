"""A fuzz harness for the ground's receive path: a seeded corpus of hostile datagrams, fed
either straight into the receive path's functions (:func:`run_direct`, counting every exception
as a crash) or over real UDP on 127.0.0.1 into a running ``Receiver`` and ``Pipeline``,
interleaved with a real telemetry stream (:func:`run_udp`).

The corpus (:func:`corpus`), by category:

``random``       random bytes, 0..300 long
``truncated``    a real frame cut short
``header``       a MAVLink 2 or 1 header alone, any length byte (the 10-byte ``FD FF 00 ..``)
``bitflip``      a real frame with 1..8 bits flipped
``wrong_length`` a real frame with its payload lengthened or shortened and the length byte and
                 the CRC (with the message's CRC_EXTRA) made good again
``extreme``      a well-formed frame with a valid CRC of any message of the dialect (common set
                 included), every field an extreme value: NaN, +-inf, +-float32 max, denormals,
                 integer limits, random enums, random text
``signed``       a real frame with a random signature block
``concat``       several of the above in one datagram, a real frame among them

Run it alone: ``python -m tests.ground.fuzz --n 100000 [--udp] [--key]``.
"""

from __future__ import annotations

import argparse
import math
import random
import socket
import struct
import threading
import time
import traceback
from dataclasses import dataclass, field

from ads.telemetry import codec
from ground.app import Pipeline
from ground.receiver import _raw_bytes, classify, parse_datagram

from .conftest import free_udp_port

M = codec.mavlink
F32_MAX = 3.4028234663852886e38
FLOATS = [math.nan, math.inf, -math.inf, F32_MAX, -F32_MAX, 1e-45, -1e-45, 0.0, -0.0, 1.0, -1.0,
          1e30, -1e30, 35.0, 1e-3]
DOUBLES = FLOATS + [1e308, -1e308, 5e-324]
INT_RANGE = {"int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-32768, 32767),
             "uint16_t": (0, 65535), "int32_t": (-2 ** 31, 2 ** 31 - 1), "uint32_t": (0, 2 ** 32 - 1),
             "int64_t": (-2 ** 63, 2 ** 63 - 1), "uint64_t": (0, 2 ** 64 - 1)}
CATEGORIES = ["random", "truncated", "header", "bitflip", "wrong_length", "extreme", "signed",
              "concat"]


def _value(ftype: str, rng: random.Random):
    if ftype == "float":
        return rng.choice(FLOATS) if rng.random() < 0.8 else rng.uniform(-1e6, 1e6)
    if ftype == "double":
        return rng.choice(DOUBLES) if rng.random() < 0.8 else rng.uniform(-1e9, 1e9)
    lo, hi = INT_RANGE[ftype]
    r = rng.random()
    if r < 0.3:
        return lo
    if r < 0.6:
        return hi
    if r < 0.8:
        return rng.randint(0, min(hi, 16))
    return rng.randint(lo, hi)


def extreme_frame(rng: random.Random, mav) -> bytes:
    """A valid frame (good CRC) of a random message of the dialect with extreme field values."""
    cls = rng.choice(list(M.mavlink_map.values()))
    args = []
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))    # wire order
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes):           # constructor order
        n = lengths[name]
        if ftype == "char":
            args.append(bytes(rng.randrange(256) for _ in range(max(n, 1))))
        elif n:
            args.append([_value(ftype, rng) for _ in range(n)])
        else:
            args.append(_value(ftype, rng))
    mav.seq = rng.randrange(256)
    return bytes(cls(*args).pack(mav))


def _crc_extra(msgid: int) -> int | None:
    cls = M.mavlink_map.get(msgid)
    return None if cls is None else cls.crc_extra


def wrong_length(frame: bytes, rng: random.Random) -> bytes:
    """``frame`` (unsigned MAVLink 2) with its payload made longer or shorter, the length byte
    and the CRC made good again."""
    b = bytearray(frame)
    if b[0] != 0xFD or b[2] & 0x01:
        return frame
    payload = b[10:-2]
    if rng.random() < 0.5 and len(payload) > 1:
        payload = payload[: rng.randrange(1, len(payload))]
    else:
        payload = payload + bytes(rng.randrange(256) for _ in range(rng.randint(1, 40)))
    payload = payload[:255]
    msgid = b[7] | b[8] << 8 | b[9] << 16
    hdr = bytearray(b[:10])
    hdr[1] = len(payload)
    crc = M.x25crc(bytes(hdr[1:]) + bytes(payload))
    extra = _crc_extra(msgid)
    if extra is not None:
        crc.accumulate(struct.pack("B", extra))
    return bytes(hdr) + bytes(payload) + struct.pack("<H", crc.crc)


def corpus(n: int, real: list[bytes], seed: int = 0, causal: bool = False):
    """``n`` hostile datagrams ``(category, bytes)``, seeded. The frames they are made from are
    drawn from ``real``; ``causal``: only from those sent before them in :func:`run_udp`'s
    interleaving (an attacker can replay what was sent, not what is yet to come: a signed frame
    replayed *before* its original goes through and makes the original a replay)."""
    rng = random.Random(seed)
    mav = codec.new_mav(None, sysid=200, compid=1)
    per_real = max(1, n // max(1, len(real)))
    for i in range(n):
        cat = rng.choice(CATEGORIES)
        f = real[rng.randrange(min(len(real), max(1, i // per_real)))] if causal else rng.choice(real)
        if cat == "random":
            d = bytes(rng.randrange(256) for _ in range(rng.randint(0, 300)))
        elif cat == "truncated":
            d = f[: rng.randrange(1, len(f))]
        elif cat == "header":
            if rng.random() < 0.8:
                d = bytes([0xFD, rng.randrange(256), rng.choice([0, 1, rng.randrange(256)])]
                          + [rng.randrange(256) for _ in range(7)])
            else:
                d = bytes([0xFE, rng.randrange(256)] + [rng.randrange(256) for _ in range(4)])
        elif cat == "bitflip":
            b = bytearray(f)
            for _ in range(rng.randint(1, 8)):
                i = rng.randrange(len(b) * 8)
                b[i // 8] ^= 1 << (i % 8)
            d = bytes(b)
        elif cat == "wrong_length":
            d = wrong_length(f, rng)
        elif cat == "extreme":
            d = extreme_frame(rng, mav)
        elif cat == "signed":
            b = bytearray(f)
            b[2] |= 0x01
            d = bytes(b) + bytes(rng.randrange(256) for _ in range(13))
        else:  # concat
            parts = [f]
            for _ in range(rng.randint(1, 4)):
                parts.append(rng.choice([bytes(rng.randrange(256) for _ in range(20)),
                                         f[: len(f) // 2], extreme_frame(rng, mav)]))
            rng.shuffle(parts)
            d = b"".join(parts)
        yield cat, d


@dataclass
class FuzzResult:
    inputs: int = 0
    crashes: int = 0
    first_crash: str = ""
    by_category: dict = field(default_factory=dict)
    real_sent: int = 0
    real_recorded: int = 0
    wall_s: float = 0.0

    def line(self) -> str:
        real = (f"; real packets {self.real_recorded} of {self.real_sent} recorded"
                if self.real_sent else "")
        return f"{self.inputs} hostile inputs, {self.crashes} crashes{real}; {self.wall_s:.1f} s"


def run_direct(pipe: Pipeline, inputs, *, key: bytes | None = None, t0: float = 1.8e9) -> FuzzResult:
    """Every input through the receive path's own functions (``parse_datagram``, ``classify``,
    ``Pipeline.handle_packet``), one datagram at a time; an exception is a crash (counted,
    the first one's traceback kept), and the run goes on."""
    from ground.receiver import _attach

    class _Conn:          # what _attach needs of a mavutil connection
        source_system = 255
        source_component = 190

    conn = _Conn()
    _attach(conn, key, live=False)
    mav = conn.mav
    res = FuzzResult()
    w0 = time.monotonic()
    for i, (cat, d) in enumerate(inputs):
        res.inputs += 1
        res.by_category[cat] = res.by_category.get(cat, 0) + 1
        try:
            for m in parse_datagram(mav, d):
                pipe.handle_packet(classify(m, _raw_bytes(m), t0 + i * 1e-3, mav))
        except Exception:  # noqa: BLE001 - a crash is what this harness counts
            res.crashes += 1
            if not res.first_crash:
                res.first_crash = f"{cat} {d.hex()}\n{traceback.format_exc()}"
    res.wall_s = time.monotonic() - w0
    res.crashes += pipe.sink_errors
    return res


def run_udp(pipe: Pipeline, receiver, inputs, real: list[bytes], *, ahead: int = 200,
            timeout_s: float = 600.0) -> FuzzResult:
    """The hostile inputs and the real stream ``real`` interleaved (evenly) over UDP into
    ``receiver`` -> ``pipe``. The sender stays at most ``ahead`` datagrams ahead of what the
    station has read, so the rate stays under what the link (here: the station's CPU) can take
    and no datagram is dropped by the kernel. An exception in the receive loop ends the run (it would end the station)."""
    inputs = list(inputs)
    res = FuzzResult(inputs=len(inputs), real_sent=len(real))
    for cat, _ in inputs:
        res.by_category[cat] = res.by_category.get(cat, 0) + 1
    port = receiver.conn.port.getsockname()[1]
    per_real = max(1, len(inputs) // max(1, len(real)))
    stop = threading.Event()
    err: list = []

    def send() -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sent = 0                     # datagrams with bytes (an empty one is not counted)

        def out(d: bytes) -> None:
            nonlocal sent
            while sent - receiver.chunks > ahead and not stop.is_set():
                time.sleep(0.0002)
            sock.sendto(d, ("127.0.0.1", port))
            sent += bool(d)

        k = 0
        try:
            for r in real:
                for _, d in inputs[k:k + per_real]:
                    out(d)
                k += per_real
                out(r)
            for _, d in inputs[k:]:
                out(d)
        except Exception as exc:  # noqa: BLE001
            err.append(exc)
        finally:
            sock.close()

    th = threading.Thread(target=send, daemon=True)
    w0 = time.monotonic()
    th.start()
    deadline = w0 + timeout_s
    try:
        while time.monotonic() < deadline:
            packets, events = receiver.poll(0.05)
            for p in packets:
                pipe.handle_packet(p)
            for ev in events:
                pipe.handle_link_event(ev)
            pipe.tick()
            if not th.is_alive() and not packets:
                break
    except Exception:  # noqa: BLE001
        res.crashes += 1
        res.first_crash = traceback.format_exc()
    stop.set()
    th.join()
    if err:
        raise err[0]
    res.wall_s = time.monotonic() - w0
    res.crashes += pipe.sink_errors
    return res


def station(out, alarms: bool = True) -> Pipeline:
    """The station's sinks as ``ads ground --tlog --rrd --alarms --export`` builds them."""
    import rerun as rr

    from ground.alarms import AlarmTable
    from ground.export import PassExporter
    from ground.recorder import TlogWriter
    from ground.view import TelemetryView

    rec = rr.RecordingStream("cubesat-ads-fuzz")
    rec.save(str(out / "pass.rrd"))
    table = None
    if alarms:
        from pathlib import Path

        table = AlarmTable.from_file(Path(__file__).resolve().parents[2] / "ground" / "alarms.toml")
    return Pipeline(recorder=TlogWriter(out / "pass.tlog"), view=TelemetryView(rec),
                    alarms=table, exporter=PassExporter())


def main() -> int:
    import tempfile
    from pathlib import Path

    from ground.receiver import Receiver, packets_from_tlog
    from ground.synth import synth_stream

    ap = argparse.ArgumentParser(description="fuzz the ground's receive path")
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--udp", action="store_true", help="over UDP, with a real stream")
    ap.add_argument("--key", action="store_true", help="a signed link")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    key = bytes(range(32)) if args.key else None
    real = [p.data for p in synth_stream(120.0, seed=1, key=key)]
    out = Path(tempfile.mkdtemp(prefix="fuzz_ground_"))
    pipe = station(out)
    inputs = corpus(args.n, real, seed=args.seed, causal=args.udp)
    if args.udp:
        rx = Receiver(f"udpin:127.0.0.1:{free_udp_port()}", key=key)
        res = run_udp(pipe, rx, inputs, real)
        rx.close()
    else:
        res = run_direct(pipe, inputs, key=key)
    pipe.close()
    pipe.view.rec.flush()
    res.crashes += pipe.sink_errors           # (those at close)
    if args.udp:
        recorded = set(p.raw for p in packets_from_tlog(out / "pass.tlog"))
        res.real_recorded = sum(1 for r in real if r in recorded)
    print(res.line())
    print("by category:", res.by_category)
    print("packet kinds:", {k.value: v for k, v in pipe.stats.counts.items()},
          "refused:", sum(pipe.refused.values()))
    if res.first_crash:
        print(res.first_crash)
    return 1 if res.crashes else 0


if __name__ == "__main__":
    raise SystemExit(main())
