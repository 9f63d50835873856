"""Link statistics from sequence numbers, the alarm table on packet time, NIS bounds (golden)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from ground.alarms import AlarmTable, load_rules, rules_from_dicts, signals_from
from ground.decode import nis_bounds
from ground.linkstats import LinkStats
from ground.receiver import Packet, PacketKind

ALARMS = Path(__file__).resolve().parents[2] / "ground" / "alarms.toml"


def pkt(seq, t, kind=PacketKind.OK, src=(1, 1), n=20):
    return Packet(None, b"\xfd" + bytes(n - 1), t, kind, seq % 256, src[0], src[1])


def test_loss_from_sequence_gaps_with_wrap_and_reorder():
    st = LinkStats(window_s=100.0)
    seqs = list(range(250, 256)) + [0, 1, 2, 5, 6, 4, 7]      # wrap, 3 and 4 missing, 4 late
    for i, s in enumerate(seqs):
        st.update(pkt(s, 1000.0 + 0.1 * i))
    snap = st.snapshot(1000.0 + 0.1 * len(seqs))
    # pymavlink's count (mavutil.post_message): 3 and 4 skipped when 5 arrived (2); the late 4
    # after 6 is a jump of 253, then 7 after 4 skips 5 and 6 again (2).
    assert snap.lost == 2 + 253 + 2
    assert snap.seq_jumps == 1             # the jump back to 4
    assert snap.received == len(seqs)
    assert snap.loss_pct_total == pytest.approx(100 * snap.lost / (len(seqs) + snap.lost))


def test_sources_tracked_separately_and_bad_frames_do_not_advance():
    st = LinkStats()
    for i in range(10):
        st.update(pkt(i, 10.0 + i * 0.01, src=(1, 1)))
        st.update(pkt(100 + i, 10.0 + i * 0.01, src=(2, 1)))
    st.update(pkt(77, 10.2, kind=PacketKind.CRC))      # garbage header: ignored for loss
    st.update(pkt(10, 10.3))
    snap = st.snapshot(10.3)
    assert (snap.lost, snap.sources, snap.crc_errors) == (0, 2, 1)


def test_windowed_rate_and_loss():
    st = LinkStats(window_s=10.0)
    t = 0.0
    for i in range(200):                    # 20 Hz for 10 s, no loss
        st.update(pkt(i, t))
        t += 0.05
    for i in range(200, 400, 2):            # then 5 s with every other packet lost
        st.update(pkt(i, t))
        t += 0.05
    snap = st.snapshot(t)
    # Last 10 s: 100 clean + 100 received with 100 lost.
    assert snap.rate_hz == pytest.approx(20.0, rel=0.02)
    assert snap.loss_pct == pytest.approx(100.0 / 3.0, abs=1.0)
    assert snap.loss_pct_total == pytest.approx(100 * 99 / 399, abs=0.5)


def test_nis_bounds_against_scipy():
    from scipy import stats          # dev extra (through filterpy)
    for k in (1, 3, 6, 9, 12):
        lo, hi = nis_bounds(k)
        assert lo == pytest.approx(stats.chi2.ppf(0.025, k), rel=1e-5)
        assert hi == pytest.approx(stats.chi2.ppf(0.975, k), rel=1e-5)
    for k in (15, 30):                      # Wilson-Hilferty beyond the table
        lo, hi = nis_bounds(k)
        assert hi == pytest.approx(stats.chi2.ppf(0.975, k), rel=2e-3)
        assert lo == pytest.approx(stats.chi2.ppf(0.025, k), rel=5e-3)
    assert all(math.isnan(x) for x in nis_bounds(0))


def test_example_table_loads():
    rules = load_rules(ALARMS)
    names = {r.name for r in rules}
    assert {"attitude_3sigma", "nis_bound", "sensor_stale", "packet_loss"} <= names


def test_raise_after_persistence_clear_with_hysteresis():
    table = AlarmTable(rules_from_dicts([{"name": "a", "signal": "x", "above": 10.0, "for_s": 2.0,
                                          "clear": 8.0}]))
    ev = []
    for t, v in [(0, 5), (1, 11), (2, 12), (2.9, 12), (3.0, 12), (4, 9), (5, 7.9), (6, 11)]:
        ev += [(t, e.kind) for e in table.evaluate({"x": v}, t, 1e9 + t)]
    assert ev == [(3.0, "raise"), (5, "clear")]
    assert table.raised == {"a": 1} and table.active == 0


def test_pattern_rules_make_one_alarm_per_signal_and_nan_keeps_state():
    table = AlarmTable(rules_from_dicts([{"name": "stale", "signal": "sensor.*.age_s", "above": 1.0}]))
    ev = table.evaluate({"sensor.gyro0.age_s": 2.0, "sensor.mag0.age_s": 0.1}, 0.0, 0.0)
    assert [(e.signal, e.kind) for e in ev] == [("sensor.gyro0.age_s", "raise")]
    assert table.evaluate({"sensor.gyro0.age_s": math.nan}, 1.0, 1.0) == []
    assert table.active_alarms() == [("stale", "sensor.gyro0.age_s")]
    ev = table.evaluate({"sensor.gyro0.age_s": 0.2, "sensor.mag0.age_s": 3.0}, 2.0, 2.0)
    assert sorted((e.signal, e.kind) for e in ev) == [("sensor.gyro0.age_s", "clear"),
                                                      ("sensor.mag0.age_s", "raise")]


@pytest.mark.parametrize("bad, match", [
    ({"name": "a", "signal": "x"}, "exactly one of"),
    ({"name": "a", "signal": "x", "above": 1, "below": 0}, "exactly one of"),
    ({"name": "a", "signal": "x", "above": 1, "colour": "red"}, "unknown key"),
    ({"name": "a", "signal": "x", "above": 1, "severity": "meh"}, "severity"),
    ({"signal": "x", "above": 1}, "'name'"),
    ({"name": "a", "signal": "x", "above": "ten"}, "alarm #1"),
])
def test_bad_tables_name_the_rule(bad, match):
    with pytest.raises(ValueError, match=match):
        rules_from_dicts([bad], source="t.toml")


def test_duplicate_names_and_unknown_top_level(tmp_path):
    with pytest.raises(ValueError, match="duplicate"):
        rules_from_dicts([{"name": "a", "signal": "x", "above": 1}] * 2)
    f = tmp_path / "a.toml"
    f.write_text("[limits]\nx = 1\n")
    with pytest.raises(ValueError, match=str(f)):
        load_rules(f)


def test_replay_raises_the_same_alarms_as_live():
    """Packet time only: the same messages at other wall-clock speeds give identical events."""
    from ads.telemetry import codec
    from ground.decode import decode, onboard_time_s
    from ground.synth import synth_stream

    mav = codec.new_mav()
    msgs = [m for p in synth_stream(30.0) for m in mav.parse_buffer(p.data)]

    def run(recv_offset):
        table = AlarmTable.from_file(ALARMS)
        out = []
        for m in msgs:
            d = decode(m)
            sig = signals_from(m.get_type(), d) if d is not None else {}
            if sig:
                t_on = onboard_time_s(m)
                out += [(e.rule, e.kind, e.onboard_s) for e in
                        table.evaluate(sig, t_on, recv_offset + t_on, t_on)]
        return out

    live, replay = run(1.7e9), run(1.9e9)
    assert live == replay and ("attitude_3sigma", "raise", pytest.approx(live[0][2])) in live
    assert np.isfinite(live[0][2])


def test_persistence_restarts_when_onboard_time_goes_back():
    """A flight-loop restart sets mission time back to 0: persistence is measured afresh."""
    table = AlarmTable(rules_from_dicts([{"name": "a", "signal": "x", "above": 1.0, "for_s": 5.0}]))
    assert table.evaluate({"x": 2.0}, 100.0, 0.0) == []      # limit first exceeded at t = 100
    assert table.evaluate({"x": 2.0}, 1.0, 1.0) == []        # restart: now t = 1
    assert table.evaluate({"x": 2.0}, 5.0, 5.0) == []
    assert [e.kind for e in table.evaluate({"x": 2.0}, 6.0, 6.0)] == ["raise"]
