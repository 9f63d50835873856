"""The reader (SensorBus.poll) on in-process transports: python-can ``virtual`` and ``loop://``.

Each test that moves samples is written once and runs on both backends (STYLE habit 6).
"""

from __future__ import annotations

import itertools

import can
import numpy as np
import pytest
import serial
from hypothesis import given
from hypothesis import strategies as st

from ads.samples import Sample, SensorKind
from ads.sim.truth import sample_stream
from drivers.base import (DriverConfigError, SensorConfig, SensorGroup, SensorLayout,
                          head_mounting)
from drivers.can import CanSensorBus
from drivers.codecs import lsb_si
from drivers.faults import FaultConfig, FaultInjector
from drivers.registry import open_sensors, parse_spec
from drivers.serial import SerialSensorBus
from drivers.simheads import CanHeadWriter, SerialHeadWriter, SimHeads

_chan = itertools.count()


class FakeClock:
    """A wall clock the test moves; every reading advances it by 10 us so deadlines expire."""

    def __init__(self):
        self.t = 100.0

    def __call__(self):
        self.t += 1e-5
        return self.t


@pytest.fixture(params=["can-virtual", "serial-loop"])
def link(request):
    """(reader factory, writer) on one in-process transport."""
    if request.param == "can-virtual":
        name = f"test-reader-{next(_chan)}"
        tx = can.Bus(interface="virtual", channel=name)
        opened = []

        def reader(**kw):
            r = open_sensors(f"can:virtual:{name}", **kw)
            opened.append(r)
            return r

        yield reader, (lambda faults=None: CanHeadWriter(tx, faults))
        for r in opened:
            r.close()
        tx.shutdown()
    else:
        port = serial.serial_for_url("loop://", timeout=0)

        def reader(**kw):
            return SerialSensorBus(port, **kw)

        yield reader, (lambda faults=None: SerialHeadWriter(port, faults))
        port.close()


def _send(writer, heads, s, sent=None):
    """What a head sends for sample ``s`` (``sent``: the faulted one): the sample's frames, then
    its time frame when one is due (its clock, not a faulted timestamp)."""
    sent = s if sent is None else sent
    first = heads.booting(s)
    rt = heads.time_frame(s, writer.tick_s, writer.seq_mod, writer.full_mod, writer.t_mod)
    if first:
        writer.send_time(rt)
    writer.send(heads.reading(sent, writer.tick_s, writer.seq_mod, writer.t_mod))
    if rt is not None and not first:
        writer.send_time(rt)


def _pump(samples, layout, writer, reader, faults=None, time_frames=True):
    """Send samples step by step and poll after each; returns (sent samples, received)."""
    heads = SimHeads(layout)
    got, sent = [], []
    for s in samples:
        out = s
        if faults is not None:
            out, _ = faults.sample(s)
        if out is not None:
            if time_frames:
                _send(writer, heads, s, out)
            else:
                writer.send(heads.reading(out, writer.tick_s, writer.seq_mod, writer.t_mod))
            writer.flush()
            sent.append(s)
        got += reader.poll(0.0)
    got += reader.poll(0.05)
    return sent, got


def _stream(name="paper-1000s", seconds=60.0, seed=3):
    from ads.sim.scenarios import get_scenario

    scn = get_scenario(name, duration_s=seconds)
    return scn, [s for s in sample_stream(scn, seed, truth=False)]


def _tol(kind):
    """Two counts, plus the renormalisation of a sun vector after the mounting rotation."""
    return 2 * lsb_si(kind) + (2e-6 if kind is SensorKind.SUN else 0.0)


@pytest.mark.parametrize("frames", [True, False], ids=["time-frames", "no-time-frames"])
def test_samples_arrive_in_order_in_si_body_frame(link, frames):
    reader_f, writer_f = link
    scn, stream = _stream(seconds=60.0)         # > the 41.9 s CAN time wrap
    layout = SensorLayout.from_scenario(scn)
    reader = reader_f(layout=layout)
    sent, got = _pump(stream, layout, writer_f(), reader, time_frames=frames)
    assert reader.time_source == ("frames" if frames else "legacy")
    assert len(got) == len(sent) == len(stream)
    # arrival order: each sensor's samples in order; across sensors only the first reading of
    # each sensor may come late (held until the bus has a time reference)
    key = lambda x: (x.kind.value, x.sensor_id)          # noqa: E731
    sent = sorted(sent, key=key)                          # stable: per-sensor order kept
    n_late = sum(1 for i, g in enumerate(got[1:]) if g.t_s < got[i].t_s)
    assert n_late <= len(layout.sensors)
    got = sorted(got, key=key)
    for s, g in zip(sent, got):
        assert (g.kind, g.sensor_id, g.seq, g.valid) == (s.kind, s.sensor_id, s.seq, s.valid)
        assert g.t_s == pytest.approx(s.t_s, abs=1e-6)
        if s.valid:
            assert np.allclose(g.value, s.value, atol=_tol(s.kind), rtol=0)
        else:
            assert np.all(np.isnan(g.value))
    h = reader.health()
    assert sum(d.get("samples", 0) for d in h.values()) == len(stream)
    assert all(d.get("dropouts", 0) == 0 and d.get("time_jumps", 0) == 0 for d in h.values())


def test_dropouts_counted_and_time_jumps_never_reach_the_caller(link):
    reader_f, writer_f = link
    scn, stream = _stream(seconds=60.0)
    layout = SensorLayout.from_scenario(scn)
    reader = reader_f(layout=layout)
    faults = FaultInjector(FaultConfig(dropout=0.05, time_jump=0.03, seed=5))
    truth_t = {(s.kind, s.sensor_id, s.seq): s.t_s for s in stream}
    _, got = _pump(stream, layout, writer_f(), reader, faults)
    for g in got:                                # every time returned is the true one
        assert truth_t[(g.kind, g.sensor_id, g.seq)] == pytest.approx(g.t_s, abs=1e-6)
    h = reader.health()
    dropped = faults.counts["dropout"]
    jumps = faults.counts["time_jump"]
    assert dropped > 20 and jumps > 10
    # with time frames a jumped timestamp does not chain: held until the next time frame, then
    # counted undecided (never placed)
    counted = sum(d.get("time_jumps", 0) + d.get("stale", 0) + d.get("undecided", 0)
                  for k, d in h.items())
    assert counted == jumps
    dropouts = sum(d.get("dropouts", 0) for d in h.values())
    # a lost sample at the very end of a sensor's stream cannot be seen as a gap
    assert dropped + jumps - 8 <= dropouts <= dropped + jumps
    assert len(got) == len(stream) - dropped - jumps


def test_mounting_rotation_is_applied(link):
    reader_f, writer_f = link
    R = ((0.0, -1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0))      # gyro turned 90 deg about z
    layout = SensorLayout((SensorConfig(SensorKind.GYRO, 0, 20.0, 30.0, R),))
    reader = reader_f(layout=layout)
    writer = writer_f()
    heads = SimHeads(SensorLayout((SensorConfig(SensorKind.GYRO, 0, 20.0, 30.0),)))
    for i in range(2):                       # the head says +x in its own frame
        _send(writer, heads, Sample(SensorKind.GYRO, i * 0.05, np.array([0.1, 0.0, 0.0]),
                                    True, 0, i))
    writer.flush()
    got = reader.poll(0.1)
    assert len(got) == 2
    assert np.allclose(got[0].value, [0.0, 0.1, 0.0], atol=1e-5)   # = +y in the body


def test_out_of_range_and_saturated(link):
    reader_f, writer_f = link
    layout = SensorLayout((SensorConfig(SensorKind.MAG, 0, 10.0, 100e-6),))
    reader = reader_f(layout=layout)
    writer = writer_f()
    heads = SimHeads(layout)
    for i, v in enumerate(([20e-6, 0, 0], [150e-6, 0, 0], [0, 30e-6, 0])):
        _send(writer, heads, Sample(SensorKind.MAG, i * 0.1, np.array(v), True, 0, i))
    writer.flush()
    got = reader.poll(0.1) + reader.poll(0.02)
    assert [g.seq for g in got] == [0, 2]
    assert reader.health()["mag0"]["out_of_range"] == 1
    assert reader.health()["mag0"]["dropouts"] == 0       # the rejected one was not a gap


def test_clock_step_is_reacquired_after_two_agreeing_samples():
    cfg = SensorConfig(SensorKind.GYRO, 0, 20.0, 30.0)
    from drivers.base import GyroChannel, RawReading

    ch = GyroChannel(cfg)

    def raw(seq):
        return RawReading(SensorKind.GYRO, 0, seq % 256, 256, 0, 1 << 22, 1e-5, (0.0, 0.0, 0.0))

    assert len(ch.accept(raw(0), 1.00)) == 1
    assert len(ch.accept(raw(1), 1.05)) == 1
    assert ch.accept(raw(2), 7.10) == ()                   # stepped by +6 s
    assert ch.health.time_jumps == 1
    (s,) = ch.accept(raw(3), 7.15)                          # agrees with the step
    assert s.t_s == 7.15 and ch.health.time_resyncs == 1
    assert ch.accept(raw(3), 7.15) == () and ch.health.stale == 1   # duplicate
    assert len(ch.accept(raw(4), 7.20)) == 1
    assert len(ch.accept(raw(10), 7.50)) == 1 and ch.health.dropouts == 5
    # a step the bus contradicts is never re-acquired
    assert ch.accept(raw(11), 9.55, bus_ok=False) == ()
    assert ch.accept(raw(12), 9.60, bus_ok=False) == ()
    assert ch.health.time_resyncs == 1 and ch.health.time_jumps == 3


def test_first_reading_is_held_until_the_second_confirms_it():
    from drivers.base import GyroChannel, RawReading

    ch = GyroChannel(SensorConfig(SensorKind.GYRO, 0, 20.0, 30.0))

    def raw(seq):
        return RawReading(SensorKind.GYRO, 0, seq, 256, 0, 1 << 22, 1e-5, (0.0, 0.0, 0.0))

    assert ch.accept(raw(0), 16.0, anchored=False) == ()   # a jumped first timestamp
    assert ch.accept(raw(1), 1.05, anchored=False) == ()   # disagrees: the first is dropped
    got = ch.accept(raw(2), 1.10, anchored=False)          # confirms the second
    assert [g.t_s for g in got] == [1.05, 1.10] and ch.health.time_jumps == 1


def test_can_time_unwraps_across_silences_with_the_reader_clock():
    """Heads without time frames: a 100 s silence is longer than the 41.9 s CAN time wrap, and
    the reader's clock bridges it (right only while no frame waited in a buffer meanwhile)."""
    clock = FakeClock()
    name = f"test-reader-{next(_chan)}"
    tx = can.Bus(interface="virtual", channel=name)
    layout = SensorLayout((SensorConfig(SensorKind.GYRO, 0, 20.0, 30.0),))
    with open_sensors(f"can:virtual:{name}", layout=layout, clock=clock,
                      time_frames="none") as reader:
        w = CanHeadWriter(tx)
        heads = SimHeads(layout)
        got = []
        prev = 5.0
        for seq, t in ((0, 5.0), (1, 5.05), (2, 105.1)):
            clock.t += t - prev
            prev = t
            w.send(heads.reading(Sample(SensorKind.GYRO, t, np.zeros(3), True, 0, seq),
                                 w.tick_s, w.seq_mod, w.t_mod))
            got += reader.poll(0.0)           # virtual delivers at once
        assert [g.t_s for g in got] == pytest.approx([5.0, 5.05, 105.1], abs=1e-6)
    tx.shutdown()


def test_sensor_group_merges_two_buses():
    names = [f"test-reader-{next(_chan)}" for _ in range(2)]
    txs = [can.Bus(interface="virtual", channel=n) for n in names]
    scn, stream = _stream(seconds=5.0)
    layout = SensorLayout.from_scenario(scn)
    group = open_sensors(*(f"can:virtual:{n}" for n in names), layout=layout)
    assert isinstance(group, SensorGroup)
    writers = [CanHeadWriter(t) for t in txs]
    heads = SimHeads(layout)
    for s in stream:
        w = writers[0] if s.kind is SensorKind.SUN else writers[1]
        w.send(heads.reading(s, w.tick_s, w.seq_mod, w.t_mod))
    got = []
    for _ in range(50):
        got += group.poll(0.01)
    assert sorted((g.kind.value, g.sensor_id, g.seq) for g in got) == \
        sorted((s.kind.value, s.sensor_id, s.seq) for s in stream)
    h = group.health()
    assert {"bus0", "bus1", "gyro0", "sun0"} <= set(h)
    group.close()
    for t in txs:
        t.shutdown()


# --- configuration -----------------------------------------------------------------------

@pytest.mark.parametrize("text,scheme,iface,channel,extra", [
    ("can:socketcan:can0", "can", "socketcan", "can0", {}),
    ("can:virtual:chan0", "can", "virtual", "chan0", {}),
    ("can:slcan:/dev/pts/3@1000000", "can", "slcan", "/dev/pts/3@1000000", {}),
    ("can:slcan:/dev/ttyACM0@115200?bitrate=500000&sleep_after_open=0.5&listen_only=true",
     "can", "slcan", "/dev/ttyACM0@115200",
     {"bitrate": 500000, "sleep_after_open": 0.5, "listen_only": True}),
])
def test_parse_can_spec(text, scheme, iface, channel, extra):
    s = parse_spec(text)
    assert (s.scheme, s.interface, s.channel, s.options) == (scheme, iface, channel, extra)


@pytest.mark.parametrize("text,port,baud", [
    ("serial:/dev/ttyUSB0@921600", "/dev/ttyUSB0", 921600),
    ("serial:/dev/ttyS1", "/dev/ttyS1", 921600),
    ("serial:loop://", "loop://", 921600),
    ("serial:loop://?logging=debug@115200", "loop://?logging=debug", 115200),
])
def test_parse_serial_spec(text, port, baud):
    s = parse_spec(text)
    assert (s.scheme, s.channel, s.baudrate) == ("serial", port, baud)


@pytest.mark.parametrize("text,needle", [
    ("can:udp_multicast:224.0.0.1", "not allowed"),
    ("can:nosuch:x", "unknown python-can interface"),
    ("can:virtual", "expected can:INTERFACE:CHANNEL"),
    ("can:virtual:x?bitrate", "KEY=VALUE"),
    ("usb:thing", "unknown scheme"),
    ("can0", "expected"),
])
def test_bad_specs_raise_naming_the_string(text, needle):
    with pytest.raises(DriverConfigError, match=needle) as e:
        parse_spec(text)
    assert repr(text) in str(e.value)


def test_layout_from_dict_and_errors():
    lay = SensorLayout.from_dict({"sensor": [
        {"kind": "gyro", "rate_hz": 50},
        {"kind": "sun", "id": 0, "boresight_B": [0, 0, -1]}]})
    assert lay.get(SensorKind.GYRO).rate_hz == 50
    R = np.asarray(lay.get(SensorKind.SUN, 0).R_BS)
    assert np.allclose(R @ [0, 0, 1], [0, 0, -1])
    with pytest.raises(DriverConfigError, match="kind"):
        SensorLayout.from_dict({"sensor": [{"kind": "lidar"}]})
    with pytest.raises(DriverConfigError, match="unknown keys"):
        SensorLayout.from_dict({"sensor": [{"kind": "gyro", "rate": 5}]})
    with pytest.raises(DriverConfigError, match="rotation"):
        SensorConfig(SensorKind.MAG, 0, R_BS=((2, 0, 0), (0, 1, 0), (0, 0, 1)))


@pytest.mark.parametrize("n", [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 0, -1), (1, 1, 1)])
def test_head_mounting_is_a_rotation_with_z_along_the_boresight(n):
    R = np.asarray(head_mounting(n))
    assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(R[:, 2], np.asarray(n) / np.linalg.norm(n))


def _run_real_time(stream, layout, shift_of):
    """Send ``stream`` over virtual CAN in (fake) real time from heads without time frames, the
    time of each sample shifted by ``shift_of(sample)`` s; return (received, reader health)."""
    clock = FakeClock()
    name = f"test-reader-{next(_chan)}"
    tx = can.Bus(interface="virtual", channel=name)
    got = []
    with open_sensors(f"can:virtual:{name}", layout=layout, clock=clock,
                      time_frames="none") as reader:
        w = CanHeadWriter(tx)
        heads = SimHeads(layout)
        t_first = stream[0].t_s
        for s in stream:
            clock.t = 100.0 + (s.t_s - t_first)
            sent = Sample(s.kind, s.t_s + shift_of(s), s.value, s.valid, s.sensor_id, s.seq)
            w.send(heads.reading(sent, w.tick_s, w.seq_mod, w.t_mod))
            got += reader.poll(0.0)
        health = reader.health()
    tx.shutdown()
    return got, health


def test_a_jumped_first_timestamp_cannot_poison_the_bus_time():
    scn, stream = _stream("orbit", seconds=5.0)
    first = stream[0]
    got, h = _run_real_time(stream, SensorLayout.from_scenario(scn),
                            lambda s: 15.0 if s is first else 0.0)
    assert len(got) == len(stream) - 1
    assert all(abs(g.t_s - round(g.t_s * 20) / 20) < 1e-6 for g in got)   # all on the grid
    assert h["gyro0"]["time_jumps"] == 1


def test_a_sensor_with_a_wrong_clock_is_rejected_while_the_others_agree():
    scn, stream = _stream("orbit", seconds=5.0)
    got, h = _run_real_time(stream, SensorLayout.from_scenario(scn),
                            lambda s: 5.0 if s.kind is SensorKind.MAG and s.seq >= 20 else 0.0)
    mags = [g for g in got if g.kind is SensorKind.MAG]
    assert [g.seq for g in mags] == list(range(20))        # none after its clock went wrong
    assert h["mag0"]["time_jumps"] == 30 and h["mag0"]["time_resyncs"] == 0
    assert len(got) == len(stream) - 30


def test_a_step_of_every_clock_is_reacquired_after_the_quiet_time():
    """All heads' clocks step by +10 s (less than half the 41.9 s CAN time wrap, beyond which
    a step is indistinguishable from a smaller one)."""
    scn, stream = _stream("orbit", seconds=10.0)
    got, h = _run_real_time(stream, SensorLayout.from_scenario(scn),
                            lambda s: 10.0 if s.t_s >= 4.0 else 0.0)
    late = [g for g in got if g.t_s > 12.0]
    assert late and all(abs(g.t_s - round(g.t_s * 20) / 20) < 1e-6 for g in late)
    assert min(g.t_s for g in late) >= 14.0 + 2.0 - 0.1     # after the 2 s quiet time
    lost = len(stream) - len(got)
    # about the quiet time (2 s) of the whole bus, 80 samples/s, plus one per sensor
    assert 2.0 * 80 - 7 <= lost <= 2.6 * 80 + 7
    assert sum(d.get("time_resyncs", 0) for d in h.values()) >= 7


@given(t_true=st.floats(0.0, 1e6), offset=st.floats(-20.9, 20.9),
       wrap=st.sampled_from([((1 << 22), 1e-5), ((1 << 32), 1e-6)]))
def test_timebase_unwraps_any_time_within_half_a_wrap_of_the_prediction(t_true, offset, wrap):
    from drivers.base import RawReading, TimeBase

    t_mod, tick = wrap
    tb = TimeBase(t0_s=t_true + offset)
    ticks = round(t_true / tick)
    raw = RawReading(SensorKind.GYRO, 0, 0, 256, ticks % t_mod, t_mod, tick, (0.0, 0.0, 0.0))
    t_s, agrees = tb.place(raw)
    assert t_s == pytest.approx(ticks * tick, abs=1e-6) and agrees
