"""The pure codecs: round trips, quantisation vs noise, and fuzzing (no bus, no device)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ads.config import GRADES, SUITE_DEFAULT
from ads.samples import SensorKind
from drivers.base import BusHealth, RawReading
from drivers.codecs import lsb_si
from drivers.codecs import can_frames as cf
from drivers.codecs import serial_frames as sf

KEYS = [(SensorKind.GYRO, 0), (SensorKind.MAG, 0)] + [(SensorKind.SUN, i) for i in range(5)]
CODEC = cf.CanFrameCodec()


def _raw_can(kind, sid, seq, t_s, v, valid=True):
    return RawReading(kind, sid, seq, cf.SEQ_MOD, round(t_s / CODEC.tick_s), cf.TIME_MOD,
                      CODEC.tick_s, tuple(v), valid, False)


def _raw_ser(kind, sid, seq, t_s, v, valid=True):
    return RawReading(kind, sid, seq, sf.SEQ_MOD, round(t_s / sf.TICK_S), sf.TIME_MOD,
                      sf.TICK_S, tuple(v), valid, False)


def test_crc8_is_autosar_8h2f():
    assert cf.crc8_autosar(b"123456789") == 0xDF     # the catalogue check value


def _undetected_3bit_errors(poly: int) -> int:
    """Errors of 1-3 bits over ID (16) + data (56) + CRC (8) bits that a CRC misses."""
    import crcmod

    lin = crcmod.mkCrcFun(poly, initCrc=0, rev=False, xorOut=0)   # the linear part
    syn = [lin((1 << b).to_bytes(9, "big")) for b in range(72)] + [1 << b for b in range(8)]
    n = 0
    for k in (1, 2, 3):
        for combo in itertools.combinations(range(80), k):
            s = 0
            for b in combo:
                s ^= syn[b]
            n += s == 0
    return n


def test_e2e_crc_detects_every_error_of_up_to_three_bits():
    assert _undetected_3bit_errors(0x12F) == 0       # CRC-8/AUTOSAR, the one used
    assert _undetected_3bit_errors(0x11D) == 362     # SAE J1850 would miss some (why not it)


def test_dbc_declares_every_sensor_twice_with_distinct_ids():
    ids = [i for pair in CODEC.ids.values() for i in pair]
    assert len(ids) == len(set(ids)) == 2 * (2 + 8)
    assert all(i < 0x800 for i in ids)                # 11-bit standard IDs


def test_dbc_cycle_times_are_the_shipped_rates_and_its_value_tables_are_the_codecs_flags():
    """cantools reads the cycle times (GenMsgCycleTime) and the flag value tables, and they say
    what the configuration and the codec do: a reading the codec encodes as valid / saturated
    decodes, with the DBC's choices, as "valid" / "saturated"."""
    from ads.flight import config as fc
    from ads.sim.scenarios import get_scenario

    cfg = fc.load(None)
    scn = get_scenario("pass")
    rate = {SensorKind.GYRO: cfg.sensors.gyro.rate_hz, SensorKind.MAG: cfg.sensors.mag.rate_hz,
            SensorKind.SUN: cfg.sensors.sun.rate_hz}
    assert rate == {SensorKind.GYRO: scn.gyro_hz, SensorKind.MAG: scn.mag_hz,
                    SensorKind.SUN: scn.sun_hz}
    for (kind, sid), (id_a, id_b) in CODEC.ids.items():
        for fid in (id_a, id_b):
            msg = CODEC.by_id[fid][3]
            assert msg.cycle_time == round(1000.0 / rate[kind]), msg.name
        b = CODEC.by_id[id_b][3]
        assert b.get_signal_by_name("VALID").choices == {0: "invalid", 1: "valid"}
        assert b.get_signal_by_name("SAT").choices == {0: "in_range", 1: "saturated"}
    big = 2.0 * cf.INT24_MAX * CODEC.scale[(SensorKind.GYRO, 0)]     # beyond the int24 range
    for value, valid, want in (((0.01, 0.02, 0.03), True, ("valid", "in_range")),
                               ((0.01, 0.02, big), True, ("valid", "saturated")),
                               ((0.01, 0.02, 0.03), False, ("invalid", "in_range"))):
        (_, _), (id_b, data_b) = CODEC.encode(_raw_can(SensorKind.GYRO, 0, 7, 1.0, value, valid))
        sig = CODEC.by_id[id_b][3].decode(data_b, decode_choices=True)
        assert (str(sig["VALID"]), str(sig["SAT"])) == want
        got = cf.CanFrameDecoder(CODEC)
        for fid, data in CODEC.encode(_raw_can(SensorKind.GYRO, 0, 7, 1.0, value, valid)):
            r = got.feed(fid, data)
        assert (r.valid, r.saturated) == (want[0] == "valid", want[1] == "saturated")


@pytest.mark.parametrize("kind,noise", [
    (SensorKind.GYRO, min(g.gyro.white_sigma_rad_s() for g in GRADES.values())),  # quietest
    (SensorKind.MAG, SUITE_DEFAULT.mag.noise_T),
    (SensorKind.SUN, SUITE_DEFAULT.sun.noise_rad),                # per component ~ angle
])
def test_quantisation_far_below_noise(kind, noise):
    q_sigma = lsb_si(kind) / math.sqrt(12)           # uniform quantisation noise, 1 sigma
    assert q_sigma < noise / 100                     # docs/drivers.md: 108x, 1732x, 12092x


def test_int24_range_covers_each_sensor_range():
    top = (1 << 23) * 0.999
    assert lsb_si(SensorKind.GYRO) * top >= SUITE_DEFAULT.gyro.range_rad_s
    assert lsb_si(SensorKind.MAG) * top >= SUITE_DEFAULT.mag.range_T
    assert lsb_si(SensorKind.SUN) * top >= 1.0


FULL = {SensorKind.GYRO: 30.0, SensorKind.MAG: 7e-4, SensorKind.SUN: 1.0}   # near full scale
vec = st.lists(st.floats(-1, 1, allow_nan=False), min_size=3, max_size=3)


def _can_trip(raw):
    dec = cf.CanFrameDecoder(CODEC)
    frames = CODEC.encode(raw)
    assert [len(d) for _, d in frames] == [8, 8]
    assert dec.feed(*frames[0]) is None
    return dec.feed(*frames[1])


def _serial_trip(raw):
    pkt = sf.encode_packet(raw)
    assert len(pkt) == sf.ENCODED_LEN + 1 and pkt.count(0) == 1 and pkt[-1] == 0
    (out,) = sf.Deframer().feed(pkt)
    return out


@pytest.mark.parametrize("make,trip", [(_raw_can, _can_trip), (_raw_ser, _serial_trip)],
                         ids=["can", "serial"])
@given(key=st.sampled_from(KEYS), seq=st.integers(0, 100_000), t_s=st.floats(0, 1e5),
       v=vec, valid=st.booleans())
def test_round_trip(make, trip, key, seq, t_s, v, valid):
    kind, sid = key
    v = [x * FULL[kind] for x in v]
    raw = make(kind, sid, seq, t_s, v, valid)
    out = trip(raw)
    assert (out.kind, out.sensor_id, out.valid) == (kind, sid, valid)
    assert out.seq == seq % raw.seq_mod and out.t_ticks == raw.t_ticks % raw.t_mod
    assert np.allclose(out.value_S, v, atol=lsb_si(kind) / 2 * 1.0001, rtol=0)


def test_can_values_beyond_range_saturate_and_are_flagged():
    raw = _raw_can(SensorKind.GYRO, 0, 1, 0.0, (100.0, 0.0, 0.0))
    dec = cf.CanFrameDecoder(CODEC)
    a, b = CODEC.encode(raw)
    dec.feed(*a)
    out = dec.feed(*b)
    assert out.saturated and out.value_S[0] == pytest.approx(cf.INT24_MAX * lsb_si(SensorKind.GYRO))


# --- fuzzing ------------------------------------------------------------------------------

def _bus_errors(bh: BusHealth) -> int:
    return bh.unknown_id + bh.bad_frames + bh.crc_errors


@settings(max_examples=400, suppress_health_check=[HealthCheck.too_slow])
@given(frames=st.lists(st.tuples(
    st.one_of(st.integers(0, 0x7FF), st.sampled_from(sorted(CODEC.by_id))),
    st.binary(min_size=0, max_size=64), st.booleans(), st.booleans(), st.booleans(),
    st.booleans()), max_size=60))
def test_can_decoder_never_raises_and_counts_every_frame(frames):
    dec = cf.CanFrameDecoder(CODEC)
    made = 0
    for fid, data, ext, rtr, err, fd in frames:
        made += dec.feed(fid, data, is_extended=ext, is_remote=rtr, is_error=err,
                         is_fd=fd) is not None
    bh = dec.bus_health
    assert bh.frames_in == len(frames)
    sensor_frames = sum(h.frames for h in dec.sensor_health.values())
    assert sensor_frames + bh.unknown_id + bh.bad_frames == len(frames)
    # a sensor frame either failed a check, is waiting for its partner, or made a reading
    # (two frames each) or was dropped as unpaired
    per = dec.sensor_health.values()
    failed = sum(h.decode_errors + h.crc_errors + h.unpaired for h in per)
    waiting = sum(len(p) for p in dec._pending.values())
    assert failed + waiting + 2 * made == sensor_frames


@settings(max_examples=400)
@given(chunks=st.lists(st.binary(max_size=200), max_size=20))
def test_deframer_never_raises_and_accounts_every_byte(chunks):
    d = sf.Deframer()
    for c in chunks:
        d.feed(c)
    bh = d.bus_health
    assert bh.bytes_in == sum(map(len, chunks))
    assert bh.bytes_in == bh.bytes_framed + bh.bytes_discarded + d.pending
    assert d.pending <= sf.ENCODED_LEN


@settings(max_examples=300)
@given(seqs=st.lists(st.integers(0, 65535), min_size=1, max_size=20),
       junk=st.lists(st.binary(max_size=40), min_size=21, max_size=21),
       cut=st.integers(1, 50))
def test_deframer_recovers_every_packet_between_garbage(seqs, junk, cut):
    """Garbage *with its own delimiter after it* never costs a good packet."""
    pkts = [sf.encode_packet(_raw_ser(SensorKind.MAG, 0, s, s * 0.1, (1e-5, -2e-5, 3e-5)))
            for s in seqs]
    stream = b"".join(j + b"\x00" + p for j, p in zip(junk, pkts)) + junk[-1]
    d = sf.Deframer()
    got = []
    for i in range(0, len(stream), cut):
        got += d.feed(stream[i:i + cut])
    assert [r.seq for r in got] == seqs
    bh = d.bus_health
    assert bh.bytes_in == bh.bytes_framed + bh.bytes_discarded + d.pending


def test_deframer_recovers_packets_around_a_destroyed_delimiter():
    p1, p2 = (sf.encode_packet(_raw_ser(SensorKind.GYRO, 0, s, s * 0.05, (0.1, 0.2, 0.3)))
              for s in (1, 2))
    d = sf.Deframer()
    got = d.feed(p1[:-1] + b"\x55" + p2)       # p1's delimiter hit
    assert [r.seq for r in got] == [1, 2]
    got = d.feed(b"\x13\x37junk" + p1)         # junk glued in front
    assert [r.seq for r in got] == [1]
    assert d.bus_health.bytes_discarded == 1 + 6 and d.bus_health.resyncs == 3


def test_deframer_counts_crc_and_length_errors():
    p = bytearray(sf.encode_packet(_raw_ser(SensorKind.SUN, 2, 7, 1.0, (0, 0, 1))))
    d = sf.Deframer()
    bad = bytearray(p)
    bad[5] ^= 0x01 if bad[5] != 0x01 else 0x02
    assert d.feed(bytes(bad)) == []
    assert d.bus_health.crc_errors + d.bus_health.bad_frames == 1
    assert d.feed(bytes(p[:10]) + b"\x00") == []
    assert d.bus_health.bad_frames >= 1
    assert len(d.feed(bytes(p))) == 1


# --- fuzzing the whole reader: frames that pass the codec with arbitrary content -------------

def _reader_pair():
    import can

    from drivers.can import CanSensorBus

    name = f"fuzz-{next(_fuzz_chan)}"
    tx = can.Bus(interface="virtual", channel=name)
    return tx, CanSensorBus(can.Bus(interface="virtual", channel=name), max_skew_s=1e9)


_fuzz_chan = itertools.count()


def _pair(key, seq, a6, b6):
    id_a, id_b = CODEC.ids[key]
    a = a6 + bytes([seq])
    b = b6 + bytes([seq])
    return [(id_a, a + bytes([cf.e2e_crc(id_a, a)])), (id_b, b + bytes([cf.e2e_crc(id_b, b)]))]


reading_st = st.builds(_pair, st.sampled_from(sorted(CODEC.ids, key=str)), st.integers(0, 255),
                       st.binary(min_size=6, max_size=6), st.binary(min_size=6, max_size=6))


@settings(max_examples=150, deadline=None)
@given(pairs=st.lists(reading_st, max_size=60), drop=st.sets(st.integers(0, 119), max_size=10))
def test_reader_never_raises_and_accounts_every_reading(pairs, drop):
    """Random contents (values, time, flags, sequence) in well-formed frame pairs, some frames
    lost, reach every check of SensorBus.poll: nothing raises, every reading is returned or
    counted, and what is returned is in range."""
    frames = [f for i, f in enumerate(x for p in pairs for x in p) if i not in drop]
    import can

    tx, rx = _reader_pair()
    ref = cf.CanFrameDecoder(CODEC)
    readings = 0
    for fid, data in frames:
        readings += ref.feed(fid, data) is not None
        tx.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
    got = rx.poll(0.0)
    for s in got:
        cfg = rx.layout.get(s.kind, s.sensor_id)
        if s.valid:
            assert np.all(np.isfinite(s.value))
            if s.kind is SensorKind.SUN:
                assert abs(np.linalg.norm(s.value) - 1) < 1e-9
            else:
                assert np.max(np.abs(np.asarray(cfg.R_BS).T @ s.value)) <= cfg.range_si * 1.0001
        else:
            assert np.all(np.isnan(s.value))
    h = rx.sensor_health.values()
    judged = sum(x.samples + x.out_of_range + x.time_jumps + x.stale + x.undecided for x in h)
    held = sum(ch._held is not None for ch in rx._channels.values())   # awaiting a second
    held += len(rx._startup)                 # waiting to learn whether time frames come
    held += sum(len(ch._pending) for ch in rx._channels.values())   # awaiting a time frame
    assert judged + held + rx.bus_health.unknown_sensor == readings
    assert len(got) == sum(x.samples for x in h)
    assert readings >= len(pairs) - len(drop)
    rx.close()
    tx.shutdown()


@settings(max_examples=150, deadline=None)
@given(chunks=st.lists(st.binary(max_size=300), max_size=10))
def test_serial_reader_never_raises_on_random_bytes(chunks):
    import serial

    from drivers.serial import SerialSensorBus

    port = serial.serial_for_url("loop://", timeout=0)
    rx = SerialSensorBus(port)
    for c in chunks:
        port.write(c)
        rx.poll(0.0)
    bh = rx.bus_health
    assert bh.bytes_in == bh.bytes_framed + bh.bytes_discarded + rx.deframer.pending
    port.close()
