"""Sample time against the times that were sent, under arbitrary stalls, losses, head restarts
and reorders (Hypothesis). docs/drivers.md, "Sample time".

The heads are the simulated ones (``SimHeads``: samples, and time frames before a boot's first
sample, after every sample of its first second and then once a second), encoded as the real
CAN frames and serial packets and decoded by the real codecs; the reader is ``SensorBus`` with
its clock driven by the test. A stall holds the reader while the heads go on sending (a FIFO
buffer keeps everything); a loss drops a run of frames (a buffer that overflowed); a restart
starts a head's clock and sequence again from a new value, with a new boot counter; a reorder
swaps two neighbouring samples of one head. Properties:

* a sample of the boot the reader first anchored is returned at exactly the time it was sent;
* a sample of a later boot is returned at its head time plus one offset per boot, after every
  sample of the earlier boots, and each restart is counted and said;
* nothing is placed a wrap away: every returned sample is one of these, and the rest is
  counted (undecided, stale) or still held.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ads.samples import Sample, SensorKind
from drivers.base import SensorBus, SensorConfig, SensorLayout
from drivers.codecs import can_frames as cf
from drivers.codecs import serial_frames as sf
from drivers.simheads import SimHeads

LAYOUT = SensorLayout((SensorConfig(SensorKind.GYRO, 0, 20.0, 30.0),
                       SensorConfig(SensorKind.MAG, 0, 10.0, 1e-3)))
PERIOD_S = {SensorKind.GYRO: 0.05, SensorKind.MAG: 0.1}


class ListBus(SensorBus):
    """A backend whose 'transport' is the list of decoded readings the test hands it."""

    channel_info = "test:list"

    def __init__(self, clock, **kw):
        super().__init__(LAYOUT, clock=clock, **kw)
        self.inbox = []

    def _recv_raw(self, timeout_s):
        out, self.inbox = self.inbox, []
        return out


class Clock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


class Transport:
    """Encode with the real codec and decode with the real decoder (CAN or serial)."""

    def __init__(self, kind: str):
        self.kind = kind
        if kind == "can":
            self.codec = cf.CanFrameCodec()
            self.dec = cf.CanFrameDecoder(self.codec)
            self.tick_s, self.seq_mod, self.t_mod, self.full_mod = \
                self.codec.tick_s, cf.SEQ_MOD, cf.TIME_MOD, cf.FULL_TIME_MOD
        else:
            self.dec = sf.Deframer()
            self.tick_s, self.seq_mod, self.t_mod, self.full_mod = \
                sf.TICK_S, sf.SEQ_MOD, sf.TIME_MOD, sf.FULL_TIME_MOD

    def units(self, raw=None, rt=None):
        """The wire units (CAN frames / serial packets) of one reading or time frame."""
        if self.kind == "can":
            return self.codec.encode(raw) if raw is not None else self.codec.encode_time(rt)
        return [sf.encode_packet(raw) if raw is not None else sf.encode_time_packet(rt)]

    def decode(self, unit):
        if self.kind == "can":
            r = self.dec.feed(*unit)
            return [] if r is None else [r]
        return self.dec.feed(unit)


event = st.one_of(
    st.tuples(st.just("run"), st.integers(1, 120)),          # steps of 50 ms, read as they come
    st.tuples(st.just("stall"), st.floats(0.5, 120.0)),      # the reader stops, s; all buffered
    st.tuples(st.just("loss"), st.floats(0.2, 120.0)),       # s of frames lost (buffer overflow)
    st.tuples(st.just("restart"), st.integers(0, 10 ** 7), st.booleans()),  # new clock, 10 ms
    st.tuples(st.just("reorder"), st.booleans()),            # the next two samples swapped
)

#: a sample's value says which it is: x = seq * SCALE, y = boot * SCALE (sensor frame)
SCALE = {SensorKind.GYRO: 1e-3, SensorKind.MAG: 1e-8}


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(transport=st.sampled_from(["can", "serial"]), t0_ticks=st.integers(0, 10 ** 8),
       events=st.lists(event, min_size=1, max_size=12))
def test_sample_time_is_the_time_sent(transport, t0_ticks, events):
    tp = Transport(transport)
    clock = Clock()
    bus = ListBus(clock)
    kinds = tuple(PERIOD_S)
    boots = {k: 0 for k in kinds}
    t_head = {k: t0_ticks * 0.01 for k in kinds}        # the heads' clocks, s
    seq = {k: 0 for k in kinds}
    heads = {k: SimHeads(LAYOUT, boot=7) for k in kinds}
    sent = {}              # (kind, boot, seq) -> head time, s, of what reached the wire
    last_sent = {}
    got = []
    swap = {k: False for k in kinds}
    # a head's output is one FIFO: a reorder swaps two samples (each with its time frame) of
    # one boot; nothing of a boot goes before the time frame that opens it
    first_of_boot = {k: True for k in kinds}

    def units_of(k):
        """One sample of head k and its time frame when due, as wire units; the head's clock
        and counter advance."""
        s = Sample(k, t_head[k], np.array([(seq[k] % 25000) * SCALE[k], boots[k] * SCALE[k], 0.0]),
                   True, 0, seq[k])
        h = heads[k]
        first = h.booting(s)
        rt = h.time_frame(s, tp.tick_s, tp.seq_mod, tp.full_mod, tp.t_mod)
        units = tp.units(rt=rt) if first else []
        units += tp.units(raw=h.reading(s, tp.tick_s, tp.seq_mod, tp.t_mod))
        if rt is not None and not first:
            units += tp.units(rt=rt)
        key = (k, boots[k], seq[k] % 25000)
        seq[k] += 1
        t_now = t_head[k]
        t_head[k] = round((t_head[k] + PERIOD_S[k]) / tp.tick_s) * tp.tick_s
        return key, t_now, units

    def step(wire, lose=False):
        """50 ms of the heads: a gyro sample, a magnetometer sample every other step."""
        held = {}
        for k in kinds:
            if k is SensorKind.MAG and seq[SensorKind.GYRO] % 2:
                continue
            key, t, units = units_of(k)
            if lose:
                continue
            sent[key] = t
            last_sent[k] = key
            if swap[k] and not first_of_boot[k]:
                held[k] = units
                continue
            first_of_boot[k] = False
            wire.append(units)
        for k, units in held.items():        # a reordered sample comes after the next one
            swap[k] = False
            key, t, nxt = units_of(k)
            sent[key] = t
            last_sent[k] = key
            wire.append(nxt)
            wire.append(units)

    def read(wire):
        for units in wire:
            for u in units:
                bus.inbox.extend(tp.decode(u))
            got.extend(bus.poll(0.0))
        wire.clear()

    wire: list = []
    for ev in events:
        if ev[0] == "run":
            for _ in range(ev[1]):
                step(wire)
                clock.t += 0.05
                read(wire)
        elif ev[0] == "stall":
            for _ in range(int(ev[1] / 0.05)):
                step(wire)
            clock.t += ev[1]
            read(wire)
        elif ev[0] == "loss":
            for _ in range(int(ev[1] / 0.05)):
                step(wire, lose=True)
            clock.t += ev[1]
        elif ev[0] == "restart":
            k = SensorKind.GYRO if ev[2] else SensorKind.MAG
            boots[k] += 1
            heads[k] = SimHeads(LAYOUT, boot=7 + boots[k])
            t_head[k] = ev[1] * 0.01
            seq[k] = 0
            first_of_boot[k] = True
        else:
            swap[SensorKind.GYRO if ev[1] else SensorKind.MAG] = True
    for _ in range(45):                      # 2.25 s more: every head sends a time frame
        step(wire)
        clock.t += 0.05
        read(wire)

    health = bus.health()
    for k in kinds:
        name = f"{k.value}0"
        mine = [g for g in got if g.kind is k]
        keys = [(k, round(g.value[1] / SCALE[k]), round(g.value[0] / SCALE[k])) for g in mine]
        assert len(set(keys)) == len(keys), f"{name}: a sample returned twice"
        assert all(key in sent for key in keys), f"{name}: a sample that was never sent"
        assert last_sent[k] in keys, f"{name}: the last sample was not returned"
        first_boot = min(b for _, b, _ in keys)
        offsets = {}
        newest = {}
        for g, key in zip(mine, keys):
            off = g.t_s - sent[key]
            b = key[1]
            if b == first_boot:
                assert off == pytest.approx(0.0, abs=1e-6), (name, key, g.t_s, sent[key])
            offsets.setdefault(b, off)
            assert off == pytest.approx(offsets[b], abs=1e-6), (name, key, off, offsets[b])
            newest[b] = max(newest.get(b, -math.inf), g.t_s)
        for b in offsets:
            earlier = [newest[a] for a in newest if a < b]
            if earlier:
                first_t = min(g.t_s for g, key in zip(mine, keys) if key[1] == b)
                assert first_t > max(earlier), f"{name}: boot {b} placed before boot {b - 1}"
        later = sum(1 for b in offsets if b > first_boot)
        assert health[name]["restarts"] + health[name]["time_resyncs"] >= later


def _feed(tp, bus, heads, k, t_s, seq, got):
    """One sample of head ``k`` at head time ``t_s`` with its time frame when due; read at once."""
    s = Sample(k, t_s, np.array([1e-3, 0.0, 0.0]) * (1.0 if k is SensorKind.GYRO else 1e-3),
               True, 0, seq)
    first = heads.booting(s)
    rt = heads.time_frame(s, tp.tick_s, tp.seq_mod, tp.full_mod, tp.t_mod)
    units = (tp.units(rt=rt) if first else []) + \
        tp.units(raw=heads.reading(s, tp.tick_s, tp.seq_mod, tp.t_mod)) + \
        (tp.units(rt=rt) if rt is not None and not first else [])
    for u in units:
        bus.inbox.extend(tp.decode(u))
    got.extend(bus.poll(0.0))


@pytest.mark.parametrize("transport", ["can", "serial"])
def test_a_restarted_head_comes_back_re_anchored_and_said(transport):
    """A head (and its clock and counter) restarted after 15 s off: it comes back at the mission
    time it came back at, not where its old clock or the wrap would put it; counted and said."""
    tp, clock = Transport(transport), Clock()
    bus = ListBus(clock, time_frames="required")
    k = SensorKind.GYRO
    got: list = []
    heads = SimHeads(LAYOUT, boot=3)
    for i in range(100):                                  # 5 s from head time 239 s
        _feed(tp, bus, heads, k, 239.0 + i * 0.05, i, got)
        clock.t += 0.05
    assert [g.t_s for g in got] == pytest.approx([239.0 + i * 0.05 for i in range(100)], abs=1e-6)
    clock.t += 15.0                                       # off for 15 s; its clock starts at 0
    heads = SimHeads(LAYOUT, boot=4)
    back = []
    for i in range(40):
        _feed(tp, bus, heads, k, i * 0.05, i, back)
        clock.t += 0.05
    assert len(back) == 40                                # every sample of the new boot
    t_back = 239.0 + 99 * 0.05 + 15.0 + 0.05              # the bus's mission time then
    assert back[0].t_s == pytest.approx(t_back, abs=0.1)
    assert np.diff([g.t_s for g in back]) == pytest.approx(0.05, abs=1e-6)
    h = bus.health()["gyro0"]
    assert h["restarts"] == 1 and h["undecided"] == 0
    (text,) = bus.events()
    assert text.startswith("gyro0 restart b3->4 re-anchored +") and len(text) <= 50


def test_a_backlog_after_a_loss_longer_than_a_wrap_is_placed_exactly():
    """60 s of frames lost (a buffer that overflowed while the reader stood still), then more:
    the first samples after the loss wait for the next time frame and are placed from it."""
    tp, clock = Transport("can"), Clock()
    bus = ListBus(clock, time_frames="required")
    heads = SimHeads(LAYOUT, boot=1)
    k = SensorKind.GYRO
    got: list = []
    for i in range(200):
        _feed(tp, bus, heads, k, 10.0 + i * 0.05, i, got)
    lost = 1200                                           # 60 s of samples and frames
    for i in range(200 + lost, 200 + lost + 60):
        _feed(tp, bus, heads, k, 10.0 + i * 0.05, i, got)
    want = [10.0 + i * 0.05 for i in list(range(200)) + list(range(200 + lost, 200 + lost + 60))]
    assert [g.t_s for g in got] == pytest.approx(want, abs=1e-6)
    h = bus.health()["gyro0"]
    assert h["undecided"] == 0 and h["dropouts"] == lost
