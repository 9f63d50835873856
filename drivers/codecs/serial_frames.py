"""Serial packets of the attitude sensors: COBS framing, length, 16-bit sequence, CRC-16.

On the wire, one packet per sample::

    COBS( body | crc16 ) 0x00

    body (little-endian, 21 bytes):  len u8 (=21) | msg_id u8 | seq u16 | t_us u32 | flags u8 |
                                     x i32 | y i32 | z i32
    crc16: CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) of body, big-endian
    msg_id: 0x10 gyro, 0x11 magnetometer, 0x20 + i sun head i;  flags: bit0 VALID, bit1 SAT
    x, y, z: sensor-frame value in counts of the same LSB as the CAN frames (drivers.codecs.lsb_si)

    time packet of a head (same length and CRC), msg_id = 0x80 | the head's msg_id:
    body (21 bytes): len u8 (=21) | msg_id u8 | seq u16 | t_us_lo u32 | flags u8 (=0) |
                     t_us_hi u32 | boot u32 | reserved i32 (=0)
    the head's clock in full (64 bits of us) at the sample ``seq`` it follows, and its boot
    counter (docs/drivers.md, "Sample time").

Why COBS: the 0x00 delimiter can never occur inside a packet, so after any garbage the
deframer is back in step at the next 0x00 with no sync-word search and no escape state, and
the overhead is one byte per packet. The explicit length and the CRC reject what COBS alone
would take (a truncated or merged packet). A chunk that fails is also tried as "junk + packet"
and "packet + junk" at the packet size, which recovers a good packet whose delimiter was hit.

Accounting (fprime-gds style): ``bytes_in == bytes_framed + bytes_discarded + pending``,
always; the delimiter counts with its packet.
"""

from __future__ import annotations

import struct

import crcmod.predefined
from cobs import cobs

from ads.samples import SensorKind
from drivers.base import BusHealth, RawReading, RawTime, SensorHealth
from drivers.codecs import lsb_si

crc16_ccitt_false = crcmod.predefined.mkCrcFun("crc-ccitt-false")

BODY = struct.Struct("<BBHIB3i")
BODY_LEN = BODY.size                 # 21
PACKET_LEN = BODY_LEN + 2            # + CRC-16
ENCODED_LEN = PACKET_LEN + 1         # COBS adds one byte per 254
SEQ_MOD = 1 << 16
TIME_MOD = 1 << 32
TICK_S = 1e-6
I32_MIN, I32_MAX = -(1 << 31), (1 << 31) - 1
FLAG_VALID, FLAG_SAT = 0x01, 0x02

MSG_GYRO, MSG_MAG, MSG_SUN0 = 0x10, 0x11, 0x20
N_SUN_IDS = 16
MSG_TIME = 0x80                      # | the head's msg_id: its time packet
TIME_BODY = struct.Struct("<BBHIBIIi")
assert TIME_BODY.size == BODY_LEN
FULL_TIME_MOD = 1 << 64
BOOT_MOD = 256


def msg_id_of(kind: SensorKind, sensor_id: int) -> int:
    if kind is SensorKind.GYRO and sensor_id == 0:
        return MSG_GYRO
    if kind is SensorKind.MAG and sensor_id == 0:
        return MSG_MAG
    if kind is SensorKind.SUN and 0 <= sensor_id < N_SUN_IDS:
        return MSG_SUN0 + sensor_id
    raise ValueError(f"no serial message id for {kind.value}{sensor_id}")


def sensor_of(msg_id: int) -> tuple[SensorKind, int] | None:
    if msg_id == MSG_GYRO:
        return (SensorKind.GYRO, 0)
    if msg_id == MSG_MAG:
        return (SensorKind.MAG, 0)
    if MSG_SUN0 <= msg_id < MSG_SUN0 + N_SUN_IDS:
        return (SensorKind.SUN, msg_id - MSG_SUN0)
    return None


_LSB = {k: lsb_si(k) for k in SensorKind}


def encode_packet(raw: RawReading) -> bytes:
    """One reading as a delimited packet (``ENCODED_LEN + 1`` bytes). ``raw.t_ticks`` is in
    microseconds (taken modulo 2**32), ``raw.seq`` modulo 2**16; values beyond int32 clip and
    set SAT."""
    lsb = _LSB[raw.kind]
    sat = raw.saturated
    counts = []
    for v in raw.value_S:
        c = round(v / lsb) if v == v else 0
        if c < I32_MIN or c > I32_MAX:
            c, sat = min(max(c, I32_MIN), I32_MAX), True
        counts.append(c)
    flags = (FLAG_VALID if raw.valid else 0) | (FLAG_SAT if sat else 0)
    body = BODY.pack(BODY_LEN, msg_id_of(raw.kind, raw.sensor_id), raw.seq % SEQ_MOD,
                     raw.t_ticks % TIME_MOD, flags, *counts)
    return cobs.encode(body + crc16_ccitt_false(body).to_bytes(2, "big")) + b"\x00"


def encode_time_packet(rt: RawTime) -> bytes:
    """A head's time packet, delimited: its clock ``rt.ticks`` (us, modulo 2**64) at sample
    ``rt.seq`` and its boot counter (modulo 256)."""
    ticks = rt.ticks % FULL_TIME_MOD
    body = TIME_BODY.pack(BODY_LEN, MSG_TIME | msg_id_of(rt.kind, rt.sensor_id), rt.seq % SEQ_MOD,
                          ticks & 0xFFFFFFFF, 0, ticks >> 32, rt.boot % BOOT_MOD, 0)
    return cobs.encode(body + crc16_ccitt_false(body).to_bytes(2, "big")) + b"\x00"


class Deframer:
    """Bytes in (any chunking), readings out. Never raises for any input; counts everything.

    Counters: ``BusHealth.bytes_in / bytes_framed / bytes_discarded``, ``bad_frames`` (COBS or
    length error), ``crc_errors``, ``unknown_id``, ``resyncs`` (packets recovered from a damaged
    chunk); ``SensorHealth.frames`` per sensor. Keeps at most ``ENCODED_LEN`` pending bytes.
    """

    def __init__(self, sensor_health: dict | None = None, bus_health: BusHealth | None = None):
        self.sensor_health = sensor_health if sensor_health is not None else {}
        self.bus_health = bus_health if bus_health is not None else BusHealth()
        self._buf = b""

    @property
    def pending(self) -> int:
        return len(self._buf)

    def feed(self, data: bytes) -> list[RawReading]:
        bh = self.bus_health
        bh.bytes_in += len(data)
        parts = (self._buf + bytes(data)).split(b"\x00")
        tail = parts.pop()
        if len(tail) > ENCODED_LEN:                 # no delimiter for too long: junk before
            bh.bytes_discarded += len(tail) - ENCODED_LEN  # a possible packet start
            tail = tail[-ENCODED_LEN:]
        self._buf = tail
        out: list[RawReading] = []
        for chunk in parts:
            self._chunk(chunk, out)
        return out

    def _chunk(self, chunk: bytes, out: list) -> None:
        bh = self.bus_health
        n = len(chunk) + 1                          # with its delimiter
        if n == 1:
            bh.bytes_discarded += 1                 # a stray delimiter
            return
        result, why = self._decode(chunk)
        if result is not None:
            bh.bytes_framed += n
            self._emit(result, out)
            return
        # count the chunk's failure once, then look for a whole packet at either end
        if why == "crc":
            bh.crc_errors += 1
        elif why == "id":
            bh.unknown_id += 1
        else:
            bh.bad_frames += 1
        recovered = 0
        if len(chunk) > ENCODED_LEN:
            head = self._decode(chunk[:ENCODED_LEN])[0]
            if head is not None:
                self._emit(head, out)
                recovered += ENCODED_LEN
            if head is None or len(chunk) >= 2 * ENCODED_LEN:   # the two must not overlap
                tail = self._decode(chunk[-ENCODED_LEN:])[0]
                if tail is not None:
                    self._emit(tail, out)
                    recovered += ENCODED_LEN + 1     # the chunk's delimiter is the tail's
        if recovered:
            bh.resyncs += recovered // ENCODED_LEN   # 1 or 2 packets
            bh.bytes_framed += recovered
            bh.bytes_discarded += n - recovered
        else:
            bh.bytes_discarded += n

    def _decode(self, enc: bytes):
        """(RawReading | None, why): why in {"cobs", "length", "crc", "id", ""}."""
        if len(enc) != ENCODED_LEN:
            return None, "length"
        try:
            pkt = cobs.decode(enc)
        except cobs.DecodeError:
            return None, "cobs"
        if len(pkt) != PACKET_LEN or pkt[0] != BODY_LEN:
            return None, "length"
        body = pkt[:BODY_LEN]
        if crc16_ccitt_false(body) != int.from_bytes(pkt[BODY_LEN:], "big"):
            return None, "crc"
        _, msg_id, seq, t_us, flags, x, y, z = BODY.unpack(body)
        who = sensor_of(msg_id & ~MSG_TIME)
        if who is None:
            return None, "id"
        if msg_id & MSG_TIME:
            _, _, _, lo, _, hi, boot, _ = TIME_BODY.unpack(body)
            kind, sid = who
            return RawTime(kind, sid, seq, SEQ_MOD, (hi << 32) | lo, FULL_TIME_MOD, TIME_MOD,
                           TICK_S, boot % BOOT_MOD, BOOT_MOD), ""
        kind, sid = who
        lsb = _LSB[kind]
        return RawReading(kind, sid, seq, SEQ_MOD, t_us, TIME_MOD, TICK_S,
                          (x * lsb, y * lsb, z * lsb), bool(flags & FLAG_VALID),
                          bool(flags & FLAG_SAT)), ""

    def _emit(self, raw: RawReading, out: list) -> None:
        key = (raw.kind, raw.sensor_id)
        h = self.sensor_health.get(key)
        if h is None:
            h = self.sensor_health[key] = SensorHealth()
        h.frames += 1
        self.bus_health.frames_in += 1
        out.append(raw)
