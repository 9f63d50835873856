"""CAN frames of the attitude sensors: RawReading <-> two classic 8-byte frames (DBC + cantools).

Layout (``drivers/sensors.dbc``, little-endian bit numbering)::

    <S>_A  id base+0   X int24 [0:24]  Y int24 [24:48]                       SEQ u8 [48:56]  CRC u8 [56:64]
    <S>_B  id base+1   Z int24 [0:24]  TIME u22 [24:46] VALID [46] SAT [47]  SEQ u8 [48:56]  CRC u8 [56:64]
    <S>_T  id tbase    TIME u40 [0:40]  BOOT u8 [40:48]                       SEQ u8 [48:56]  CRC u8 [56:64]

    base: GYRO 0x100, MAG 0x110, SUNi 0x120 + 2 i (i = 0..7)
    tbase (time frames): GYRO 0x102, MAG 0x112, SUNi 0x130 + i

The time frame carries the head's clock in full (the same 10 us ticks, 40 bits: 127 days) at
the sample SEQ it follows, and the head's boot counter; the reader anchors the 22-bit TIME of
the samples to it (docs/drivers.md, "Sample time").

Why two frames: a 3-axis sample needs 3 x 24 bits for quantisation well below the noise over
the full range (docs/drivers.md gives the numbers), and a sensor time and a sequence counter
must travel with it; that is 13+ bytes, so classic CAN takes two frames, paired by SEQ. Every
frame carries its own SEQ and an end-to-end CRC-8 over its ID and data (AUTOSAR E2E style,
the ID as data ID): the bus CRC protects the wire, the E2E CRC catches corruption in adapters, gateways and
software, and the ID in it catches a frame sent under the wrong ID.
"""

from __future__ import annotations

import crcmod

from ads.samples import SensorKind
from drivers.base import BusHealth, RawReading, RawTime, SensorHealth
from drivers.codecs import dbc_message_name, load_dbc

#: CRC-8/AUTOSAR "8H2F" (poly 0x2F, init 0xFF, xorout 0xFF; check "123456789" -> 0xDF), the
#: CRC of AUTOSAR E2E profile 2. Chosen over SAE J1850 (0x1D) because over this frame's 80 bits
#: (ID + 7 data bytes + CRC) 0x2F detects every error of up to 3 bits and 0x1D does not (362 of
#: the 82160 3-bit errors pass it): tests/drivers/test_codecs.py checks both exhaustively.
#: crcmod's initCrc is the register start XOR xorout, hence 0x00.
crc8_autosar = crcmod.mkCrcFun(0x12F, initCrc=0x00, rev=False, xorOut=0xFF)

INT24_MIN, INT24_MAX = -(1 << 23), (1 << 23) - 1
SEQ_MOD = 256
TIME_BITS = 22
TIME_MOD = 1 << TIME_BITS
FULL_TIME_BITS = 40
FULL_TIME_MOD = 1 << FULL_TIME_BITS
BOOT_MOD = 256
CLASSIC_DLC = 8


def e2e_crc(frame_id: int, data7: bytes) -> int:
    """CRC-8 over the 11-bit ID (2 bytes, little-endian) then data bytes 0..6."""
    return crc8_autosar(frame_id.to_bytes(2, "little") + bytes(data7))


class CanFrameCodec:
    """The frame table built from the DBC: which ID is which sensor and half."""

    def __init__(self, db=None):
        self.db = db or load_dbc()
        self.by_id: dict[int, tuple[SensorKind, int, str, object]] = {}
        self.ids: dict[tuple[SensorKind, int], tuple[int, int]] = {}
        self.time_ids: dict[tuple[SensorKind, int], int] = {}
        self.scale: dict[tuple[SensorKind, int], float] = {}
        for kind in SensorKind:
            for sid in range(8 if kind is SensorKind.SUN else 1):
                name = dbc_message_name(kind, sid)
                try:
                    a = self.db.get_message_by_name(name + "_A")
                    b = self.db.get_message_by_name(name + "_B")
                except KeyError:
                    continue
                self.by_id[a.frame_id] = (kind, sid, "A", a)
                self.by_id[b.frame_id] = (kind, sid, "B", b)
                self.ids[(kind, sid)] = (a.frame_id, b.frame_id)
                try:
                    t = self.db.get_message_by_name(name + "_T")
                except KeyError:
                    pass
                else:
                    self.by_id[t.frame_id] = (kind, sid, "T", t)
                    self.time_ids[(kind, sid)] = t.frame_id
                self.scale[(kind, sid)] = float(a.get_signal_by_name("X").scale)
        if not self.ids:
            raise ValueError("the sensor DBC declares no sensor frames")
        b_msg = self.by_id[next(iter(self.ids.values()))[1]][3]
        self.tick_s = float(b_msg.get_signal_by_name("TIME").scale)   # s per TIME count

    # --- encoding (the simulated heads; a real head's firmware does the same) ------------------
    def encode(self, raw: RawReading) -> list[tuple[int, bytes]]:
        """The two frames ``[(id_A, data_A), (id_B, data_B)]`` of one reading.

        Values beyond the int24 range are clipped and flagged SAT; ``raw.t_ticks`` is taken
        modulo the 22-bit TIME field and ``raw.seq`` modulo 256.
        """
        key = (raw.kind, raw.sensor_id)
        id_a, id_b = self.ids[key]
        lsb = self.scale[key]
        counts = []
        sat = raw.saturated
        for v in raw.value_S:
            c = round(v / lsb) if v == v else 0   # NaN (invalid reading) -> 0
            if c < INT24_MIN or c > INT24_MAX:
                c = min(max(c, INT24_MIN), INT24_MAX)
                sat = True
            counts.append(c)
        seq = raw.seq % SEQ_MOD
        a = self.by_id[id_a][3].encode({"X": counts[0], "Y": counts[1], "SEQ": seq, "CRC": 0},
                                       scaling=False)
        b = self.by_id[id_b][3].encode({"Z": counts[2], "TIME": raw.t_ticks % TIME_MOD,
                                        "VALID": int(bool(raw.valid)), "SAT": int(sat),
                                        "SEQ": seq, "CRC": 0}, scaling=False)
        return [(id_a, _with_crc(id_a, a)), (id_b, _with_crc(id_b, b))]


    def encode_time(self, rt: RawTime) -> list[tuple[int, bytes]]:
        """The time frame ``[(id_T, data)]`` of a head: ``rt.ticks`` modulo 2**40, ``rt.boot``
        modulo 256, ``rt.seq`` modulo 256."""
        fid = self.time_ids[(rt.kind, rt.sensor_id)]
        data = self.by_id[fid][3].encode({"TIME": rt.ticks % FULL_TIME_MOD,
                                          "BOOT": rt.boot % BOOT_MOD, "SEQ": rt.seq % SEQ_MOD,
                                          "CRC": 0}, scaling=False)
        return [(fid, _with_crc(fid, data))]


def _with_crc(frame_id: int, data: bytes) -> bytes:
    return bytes(data[:7]) + bytes([e2e_crc(frame_id, data[:7])])


class CanFrameDecoder:
    """Frames in, complete readings out; every frame that does not make a reading is counted.

    ``feed`` never raises for any frame content. Counted in the sensor's :class:`SensorHealth`
    when the ID names a sensor (``frames``, ``decode_errors`` for a DLC other than 8,
    ``crc_errors``, ``unpaired``), otherwise in :class:`BusHealth` (``unknown_id``,
    ``bad_frames`` for error, remote and FD frames).
    """

    def __init__(self, codec: CanFrameCodec | None = None,
                 sensor_health: dict | None = None, bus_health: BusHealth | None = None):
        self.codec = codec or CanFrameCodec()
        self.sensor_health = sensor_health if sensor_health is not None else {}
        self.bus_health = bus_health if bus_health is not None else BusHealth()
        # per sensor: pending half "A" (seq, x, y) and "B" (seq, z, ticks, valid, sat)
        self._pending: dict[tuple[SensorKind, int], dict[str, tuple]] = {}

    def health_of(self, key) -> SensorHealth:
        h = self.sensor_health.get(key)
        if h is None:
            h = self.sensor_health[key] = SensorHealth()
        return h

    def feed(self, frame_id: int, data, *, is_extended: bool = False, is_remote: bool = False,
             is_error: bool = False, is_fd: bool = False) -> RawReading | RawTime | None:
        bh = self.bus_health
        bh.frames_in += 1
        if is_error or is_remote or is_fd:
            bh.bad_frames += 1
            return None
        entry = None if is_extended else self.codec.by_id.get(frame_id)
        if entry is None:
            bh.unknown_id += 1
            return None
        kind, sid, half, msg = entry
        key = (kind, sid)
        h = self.health_of(key)
        h.frames += 1
        data = bytes(data)
        if len(data) != CLASSIC_DLC:
            h.decode_errors += 1
            return None
        if data[7] != e2e_crc(frame_id, data[:7]):
            h.crc_errors += 1
            return None
        try:
            sig = msg.decode(data, scaling=False, decode_choices=False)
        except Exception:  # cantools raises its own errors for undecodable payloads
            h.decode_errors += 1
            return None
        seq = sig["SEQ"]
        if half == "T":
            return RawTime(kind, sid, seq, SEQ_MOD, sig["TIME"], FULL_TIME_MOD, TIME_MOD,
                           self.codec.tick_s, sig["BOOT"], BOOT_MOD)
        pend = self._pending.setdefault(key, {})
        if half == "A":
            mine, other_half = (seq, sig["X"], sig["Y"]), "B"
        else:
            mine, other_half = (seq, sig["Z"], sig["TIME"], sig["VALID"], sig["SAT"]), "A"
        other = pend.get(other_half)
        if other is not None and other[0] == seq:
            del pend[other_half]
            if half in pend:           # a stale same-half frame left over
                del pend[half]
                h.unpaired += 1
            a, b = (mine, other) if half == "A" else (other, mine)
            lsb = self.codec.scale[key]
            return RawReading(kind, sid, seq, SEQ_MOD, b[2], TIME_MOD, self.codec.tick_s,
                              (a[1] * lsb, a[2] * lsb, b[1] * lsb), bool(b[3]), bool(b[4]))
        h.unpaired += len(pend)         # whatever was waiting lost its partner
        pend.clear()
        pend[half] = mine
        return None
