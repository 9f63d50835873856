"""The flight loop on the truth simulator's sample stream (no transports: ``test_integration_fly``
runs the real ones): sensor time, reordering, late samples, watchdogs, commands, telemetry rates."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ads.filters import make_filter
from ads.flight import config as fc
from ads.flight.app import filter_tuning, onboard_reference
from ads.flight.link import LinkCounters
from ads.flight.loop import FlightLoop
from ads.samples import Sample, SensorKind, TruthSample
from ads.sim.scenarios import get_scenario
from ads.sim.truth import sample_stream
from ads.telemetry import codec

DURATION_S = 40.0


class StreamReader:
    """A stand-in for the drivers' reader: the simulator's samples, ``per_poll`` at a time,
    optionally delayed (``delay(sample) -> extra samples of lag``) or dropped (``drop(sample)``)."""

    def __init__(self, stream, per_poll=8, drop=None, delay=None, hold_until=None):
        self._it = iter(stream)
        self.per_poll = per_poll
        self.truth: dict[float, TruthSample] = {}
        self.drop = drop
        self.delay = delay
        self.hold_until = hold_until   # sample -> sensor time until which it is held (or None)
        self._burst: list[tuple[float, Sample]] = []
        self._held: list[tuple[int, Sample]] = []
        self._n = 0
        self.polls = 0
        self.now = 0.0   # a wall clock that runs with sensor time (1x real time)

    def poll(self, timeout_s=0.0):
        self.polls += 1
        out = []
        for item in self._it:
            if isinstance(item, TruthSample):
                self.truth[round(item.t_s, 6)] = item
                continue
            if self.drop is not None and self.drop(item):
                continue
            self._n += 1
            self.now = max(self.now, item.t_s)
            while self._burst and self._burst[0][0] <= item.t_s:
                out.append(self._burst.pop(0)[1])
            until = self.hold_until(item) if self.hold_until is not None else None
            lag = self.delay(item) if self.delay is not None else 0
            if until is not None:
                self._burst.append((until, item))
            elif lag:
                self._held.append((self._n + lag, item))
            else:
                out.append(item)
            due = [h for h in self._held if h[0] <= self._n]
            for h in due:
                self._held.remove(h)
                out.append(h[1])
            if len(out) >= self.per_poll:
                break
        if not out and (self._held or self._burst):
            out = [h[1] for h in self._held] + [b[1] for b in self._burst]
            self._held.clear()
            self._burst.clear()
        return out


class Capture:
    """A stand-in link: records what the loop sends (the real link is tested over UDP)."""

    signing = False

    def __init__(self):
        self.mav = codec.new_mav(None)
        self.sent = []
        self.counters = LinkCounters()
        self.inbox = []

    def send(self, msg):
        self.sent.append(msg)

    def send_all(self, msgs):
        self.sent.extend(msgs)

    def poll(self):
        out, self.inbox = self.inbox, []
        return out

    def of(self, type_):
        return [m for m in self.sent if m.get_type() == type_]

    def texts(self):
        return [m.text for m in self.of("STATUSTEXT")]


def make_loop(reader, scn, link=None, overrides=(), wall=None):
    cfg = fc.load(overrides=[f'mission.epoch_utc="{scn.epoch.isoformat()}"', "log.enabled=false",
                             "loop.wall_watchdog_s=1000", *overrides])
    tuning = filter_tuning(cfg)
    kw = {"wall": wall} if wall is not None else {}
    return FlightLoop(cfg, reader, link, lambda: make_filter(cfg.filter.name, tuning),
                      onboard_reference(cfg), **kw)


@pytest.fixture(scope="module")
def scn():
    return get_scenario("orbit", duration_s=DURATION_S)


@pytest.fixture(scope="module")
def samples(scn):
    return list(sample_stream(scn, seed=3))


def _run(samples, scn, **kw):
    overrides = kw.pop("overrides", ())
    link = kw.pop("link", None)
    speed = kw.pop("speed", None)   # run the wall clock at 1/speed of sensor time
    reader = StreamReader(samples, **kw)
    loop = make_loop(reader, scn, link=link, overrides=overrides,
                     wall=(lambda: reader.now / speed) if speed else None)
    loop.run(idle_exit_s=None, duration_s=DURATION_S - 1.0)
    return loop, reader


def test_in_order_stream_runs_at_the_configured_rates(samples, scn):
    link = Capture()
    loop, reader = _run(samples, scn, link=link)
    ls = loop.lstatus
    assert ls.steps >= 20 * (DURATION_S - 1.5) and ls.late == 0 and ls.out_of_order == 0
    assert ls.missed_samples == 0 and ls.time_slip_s == 0.0
    est = [codec.decode(m) for m in link.of("ADS_ESTIMATE")]
    t = np.array([e.t_s for e in est])
    # 10 Hz in sensor time, on the 0.1 s grid
    assert len(est) == pytest.approx(10 * (DURATION_S - 1.0), abs=12)
    np.testing.assert_allclose(np.diff(t), 0.1, atol=1e-6)
    assert len(link.of("ADS_COVARIANCE")) == len(est) == len(link.of("ATTITUDE_QUATERNION"))
    # status at 1 Hz: one filter status, one per head, one loop status each time (+ events)
    n_status = len(link.of("ADS_LOOP_STATUS"))
    assert DURATION_S - 3 <= n_status <= DURATION_S + 5
    assert len(link.of("ADS_SENSOR_STATUS")) == 7 * n_status
    assert link.of("HEARTBEAT"), "heartbeat at start (wall time)"
    # the filter initialised and its estimate is close to the truth
    last = est[-1]
    q_true = reader.truth[round(last.t_s, 6)].q_ib
    from ads.rotations import attitude_error_angle
    assert math.degrees(attitude_error_angle(q_true, last.q_ib)) < 2.0
    assert last.mode in ("sun", "eclipse")


def test_reordered_samples_give_the_same_estimates_and_are_counted(samples, scn):
    la, lb = Capture(), Capture()
    _run(samples, scn, link=la)
    # every sun sample arrives 3 samples late: still inside the 0.1 s window
    loop, _ = _run(samples, scn, link=lb, delay=lambda s: 3 if s.kind is SensorKind.SUN else 0)
    assert loop.lstatus.out_of_order > 100 and loop.lstatus.late == 0
    a = {m.time_usec: m for m in la.of("ADS_ESTIMATE")}
    b = {m.time_usec: m for m in lb.of("ADS_ESTIMATE")}
    common = sorted(set(a) & set(b))
    assert len(common) > 10 * (DURATION_S - 3)
    for t in common:  # bit for bit: reordering within the window changes nothing
        assert a[t].pack(la.mav)[10:-2] == b[t].pack(la.mav)[10:-2]


def test_samples_later_than_the_hold_are_dropped_and_counted(samples, scn):
    # at 1x real time the magnetometer's samples arrive ~80 samples (~0.5 s) late, longer than
    # the 0.25 s wall-time hold: the others go on without them, and they are dropped as late
    loop, _ = _run(samples, scn, speed=1.0,
                   delay=lambda s: 80 if s.kind is SensorKind.MAG else 0)
    mag = loop.tracks[(SensorKind.MAG, 0)].status
    assert mag.late > 0.8 * mag.samples and loop.lstatus.late == mag.late
    assert loop.tracks[(SensorKind.GYRO, 0)].status.late == 0


def test_a_burst_on_one_transport_is_merged_in_time_order(samples, scn):
    # at 10x, the serial port's sun heads lag the CAN bus by 100 samples (~1.25 s of sensor
    # time, 0.125 s of wall time): the watermark holds the others until they come; none is late
    loop, _ = _run(samples, scn, speed=10.0,
                   delay=lambda s: 100 if s.kind is SensorKind.SUN else 0)
    assert loop.lstatus.late == 0 and loop.lstatus.out_of_order > 0.9 * 5 * 10 * DURATION_S
    assert all(t.status.silent_events == 0 for t in loop._track_list)


def test_jitter_at_a_speed_up_is_not_silence(samples, scn):
    # at 20x, the sun heads' samples come in bursts 0.06 s of wall time apart (1.2 s of sensor
    # time, more than their 1 s watchdog): held and merged, never declared silent, none late
    def burst(s):   # held back to the end of their 1.2 s block, then all at once
        return (int(s.t_s / 1.2) + 1) * 1.2 if s.kind is SensorKind.SUN else None

    loop, _ = _run(samples, scn, speed=20.0, hold_until=burst)
    assert all(t.status.silent_events == 0 for t in loop._track_list)
    assert loop.lstatus.late == 0


def test_gyro_gap_counts_missed_samples_and_time_slip(samples, scn):
    loop, _ = _run(samples, scn, drop=lambda s: s.kind is SensorKind.GYRO and 10.0 < s.t_s < 12.0)
    # 39 samples missing (10.05 .. 11.95); the step across the gap bridges 2.0 s, 1.95 s too long
    assert loop.lstatus.missed_samples == 39
    assert loop.lstatus.time_slip_s == pytest.approx(1.95, abs=1e-6)


def test_silent_magnetometer_trips_the_watchdog_and_recovers(samples, scn):
    link = Capture()
    loop, _ = _run(samples, scn, link=link, speed=10.0,
                   drop=lambda s: s.kind is SensorKind.MAG and 15.0 <= s.t_s < 20.0)
    mag = loop.tracks[(SensorKind.MAG, 0)].status
    assert mag.silent_events == 1 and mag.health == "ok"
    texts = link.texts()
    assert any(t.startswith("mag0 silent") for t in texts)
    assert any(t.startswith("mag0 back") for t in texts)
    # the status sent while it was silent says so
    flagged = [codec.decode(m) for m in link.of("ADS_FILTER_STATUS")
               if m.flags & codec.mavlink.ADS_STATUS_FLAGS_MAG_SILENT]
    assert flagged and all(15.0 < f.t_s < 20.5 for f in flagged)


def test_all_sun_heads_silent_switch_the_hybrid_to_eclipse(samples, scn):
    link = Capture()
    loop, _ = _run(samples, scn, link=link, speed=10.0,
                   drop=lambda s: s.kind is SensorKind.SUN and s.t_s >= 20.0)
    assert loop.filter.mode == "eclipse"
    assert loop.fstatus.flags & codec.mavlink.ADS_STATUS_FLAGS_SUN_SILENT
    texts = link.texts()
    assert sum(t.startswith("sun") and "silent" in t for t in texts) == 5
    assert any("-> eclipse" in t for t in texts)
    heads = [t.status for t in loop._track_list if t.status.kind is SensorKind.SUN]
    assert all(h.health == "silent" and h.silent_events == 1 for h in heads)


def test_commands_act(samples, scn):
    link = Capture()
    reader = StreamReader(samples)
    loop = make_loop(reader, scn, link=link)
    loop.run(duration_s=10.0)
    assert loop.filter.mode == "sun"
    R = codec.mavlink
    ids = codec.COMMAND_IDS
    assert loop.handle_command(codec.Command("force_mode", "eclipse", ids["force_mode"])) \
        == R.MAV_RESULT_ACCEPTED
    assert loop.handle_command(codec.Command("set_q_dy", 1e-6, ids["set_q_dy"])) \
        == R.MAV_RESULT_ACCEPTED
    loop.run(duration_s=15.0)
    assert loop.filter.mode == "eclipse" and loop.filter.tuning.q_dy_rad2_s3 == 1e-6
    assert loop.fstatus.mode_request == "eclipse" and loop.fstatus.q_dy == 1e-6
    assert loop.handle_command(codec.Command("reset", None, ids["reset"])) == R.MAV_RESULT_ACCEPTED
    assert loop.filter.tuning.q_dy_rad2_s3 == 1e-6 and loop.filter.forced_mode == "eclipse"
    n_status = len(link.of("ADS_FILTER_STATUS"))
    # the common dialect's results: a bad parameter is DENIED, an unknown id UNSUPPORTED, one
    # of ours as COMMAND_INT COMMAND_LONG_ONLY; none of them acts or sends a status at once
    assert loop.handle_command(codec.Command("set_q_dy", -1.0, ids["set_q_dy"])) \
        == R.MAV_RESULT_DENIED
    assert loop.handle_command(codec.Command("force_mode", None, ids["force_mode"])) \
        == R.MAV_RESULT_DENIED
    assert loop.handle_command(codec.Command("unknown", None, R.MAV_CMD_REQUEST_MESSAGE)) \
        == R.MAV_RESULT_UNSUPPORTED
    assert loop.handle_command(codec.Command("command_int", None, ids["reset"])) \
        == R.MAV_RESULT_COMMAND_LONG_ONLY
    assert loop.handle_command(codec.Command("command_int", None, R.MAV_CMD_DO_SET_MODE)) \
        == R.MAV_RESULT_UNSUPPORTED
    assert len(link.of("ADS_FILTER_STATUS")) == n_status
    assert loop.filter.tuning.q_dy_rad2_s3 == 1e-6 and loop.filter.forced_mode == "eclipse"
    loop.run(duration_s=25.0)
    assert loop.fstatus.cmd_accepted == 3 and loop.fstatus.cmd_invalid == 5
    assert loop.fstatus.resets >= 1
    acks = link.of("COMMAND_ACK")
    assert [(a.command, a.result) for a in acks] == [
        (ids["force_mode"], 0), (ids["set_q_dy"], 0), (ids["reset"], 0), (ids["set_q_dy"], 2),
        (ids["force_mode"], 2), (R.MAV_CMD_REQUEST_MESSAGE, 3), (ids["reset"], 7),
        (R.MAV_CMD_DO_SET_MODE, 3)]


class PokingGcs(Capture):
    """A stand-in link whose ground station sends an unsupported command every ``every_s`` of
    the loop's wall clock (as MAVProxy asks for messages it misses)."""

    def __init__(self, wall, every_s=2.0):
        super().__init__()
        self.wall, self.every_s, self.next_s, self.asked = wall, every_s, 0.0, 0

    def poll(self):
        if self.wall() < self.next_s:
            return []
        self.next_s += self.every_s
        self.asked += 1
        return [codec.Command("unknown", None, codec.mavlink.MAV_CMD_REQUEST_MESSAGE, 255, 190)]


@pytest.mark.parametrize("repeat_s", [10.0, 0.0])
def test_a_refusal_repeated_every_2_s_is_acked_every_time_and_told_once_per_interval(
        samples, scn, repeat_s):
    reader = StreamReader(samples)
    wall = lambda: reader.now          # noqa: E731 - wall time runs with sensor time (1x)
    link = PokingGcs(wall)
    loop = make_loop(reader, scn, link=link, wall=wall,
                     overrides=[f"link.statustext_repeat_s={repeat_s}"])
    loop.run(idle_exit_s=None, duration_s=DURATION_S - 1.0)
    acks = link.of("COMMAND_ACK")
    assert link.asked >= 19 and len(acks) == link.asked
    assert {a.result for a in acks} == {codec.mavlink.MAV_RESULT_UNSUPPORTED}
    told = [t for t in link.texts() if t.startswith(f"command {codec.mavlink.MAV_CMD_REQUEST_MESSAGE}")]
    if repeat_s == 0:
        assert len(told) == link.asked
        return
    # the first at once, then one summary per 10 s interval with the repeats it held (at 2 s:
    # 4 in the first interval, which the first request opened, 5 in each after), and at the end
    # one for those still held: every request is told or counted
    text = f"command {codec.mavlink.MAV_CMD_REQUEST_MESSAGE} unsupported"
    assert told[0] == text and len(told) == 1 + (link.asked - 1) // 5
    assert told[1:-1] == [f"{text} (+4 in 10 s)"] + [f"{text} (+5 in 10 s)"] * (len(told) - 3)
    n_told = len(told)
    loop.close()
    told = [t for t in link.texts() if t.startswith(text)]
    assert len(told) == n_told + 1
    held = [int(t.split("(+")[1].split()[0]) for t in told[1:]]
    assert 1 + sum(held) == link.asked


def test_raw_log_errors_are_reported_and_flight_goes_on(samples, scn, tmp_path):
    from ads.flight.rawlog import RawLog

    link = Capture()
    reader = StreamReader(samples)
    loop = make_loop(reader, scn, link=link)
    loop.rawlog = RawLog(tmp_path, "", rotate_bytes=1 << 20)
    loop.run(duration_s=5.0)
    loop.rawlog.samples.f.close()            # the file goes away under the logger
    loop.run(duration_s=10.0)
    loop.rawlog.close()
    assert loop.rawlog.errors == 1 and loop.lstatus.steps > 190
    assert any(t.startswith("raw log write error") for t in link.texts())
    assert len(loop.rawlog.files_of("samples")) == 2    # logging went on in the next file


def _angle_deg(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    c = np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b))
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def test_vectors_go_with_every_estimate_and_agree_with_it(samples, scn):
    from ads.rotations import rotate_inverse

    link = Capture()
    loop, reader = _run(samples, scn, link=link)
    est = {m.time_usec: codec.decode(m) for m in link.of("ADS_ESTIMATE")}
    vec = [codec.decode(m) for m in link.of("ADS_VECTORS")]
    # one per estimate (default rate = estimate rate), at the estimate's time and step
    assert len(vec) == len(est) > 300
    sent = link.sent
    for i, m in enumerate(sent):
        if m.get_type() == "ADS_VECTORS":       # right after the ADS_COVARIANCE of its step
            assert sent[i - 1].get_type() == "ADS_COVARIANCE" and sent[i - 1].time_usec == m.time_usec
    for v in vec:
        e = est[codec.time_usec(v.t_s)]
        assert v.step == e.step
        assert 0.0 <= v.mag_age_s < 0.1 + 1e-6       # magnetometer at 10 Hz
        assert np.linalg.norm(v.mag_I) == pytest.approx(np.linalg.norm(v.mag_B), rel=0.05)
        if np.all(np.isfinite(v.sun_B)):
            assert 0.0 <= v.sun_age_s <= 0.5 + 1e-6 and abs(np.linalg.norm(v.sun_B) - 1) < 1e-5
    # the estimate rotates the references onto the measurements (after convergence)
    late = [v for v in vec if v.t_s > 20.0]
    mag_err = [_angle_deg(rotate_inverse(est[codec.time_usec(v.t_s)].q_ib, v.mag_I), v.mag_B)
               for v in late]
    assert max(mag_err) < 3.0
    sunlit = [v for v in late if np.all(np.isfinite(v.sun_B))]
    assert sunlit, "the orbit scenario has the sun in view"
    sun_err = [_angle_deg(rotate_inverse(est[codec.time_usec(v.t_s)].q_ib, v.sun_I), v.sun_B)
               for v in sunlit]
    assert max(sun_err) < 3.0
    # and the truth does so to the sensors' noise
    q_true = reader.truth[round(sunlit[-1].t_s - sunlit[-1].sun_age_s, 6)].q_ib
    assert _angle_deg(rotate_inverse(q_true, sunlit[-1].sun_I), sunlit[-1].sun_B) < 1.0


def test_vectors_rate_and_no_stale_sun(samples, scn):
    link = Capture()
    loop, _ = _run(samples, scn, link=link, overrides=["link.rates_hz.vectors=2.0"], speed=10.0,
                   drop=lambda s: s.kind is SensorKind.SUN and s.t_s >= 20.0)
    vec = [codec.decode(m) for m in link.of("ADS_VECTORS")]
    est_t = {m.time_usec for m in link.of("ADS_ESTIMATE")}
    t = np.array([v.t_s for v in vec])
    assert all(codec.time_usec(x) in est_t for x in t)
    np.testing.assert_allclose(np.diff(t), 0.5, atol=1e-6)        # 2 Hz, on estimate times
    after = [v for v in vec if v.t_s > 20.6]
    assert after and all(np.all(np.isnan(v.sun_B)) for v in after)   # sun gone: no stale arrow
    assert all(v.sun_age_s > v.t_s - 20.01 for v in after)           # its age keeps counting
    assert all(np.all(np.isfinite(v.sun_I)) and np.all(np.isfinite(v.mag_B)) for v in after)


def test_a_stuck_gyro_axis_is_told_counted_and_flagged_in_the_telemetry(samples, scn):
    """The gyro's y axis frozen from t = 20 s (FDIR on): a STATUSTEXT names the axis, the
    ADS_FILTER_STATUS after it carries the count and the GYRO_AXIS_FAULT flag (packed and parsed
    again by pymavlink)."""
    import dataclasses

    from ads.telemetry.codec import mavlink

    frozen = {}

    def freeze(s):
        if isinstance(s, Sample) and s.kind is SensorKind.GYRO and s.t_s >= 20.0:
            v = np.array(s.value, dtype=float)
            v[1] = frozen.setdefault("y", v[1])
            return dataclasses.replace(s, value=v)
        return s

    link = Capture()
    loop, _ = _run([freeze(s) for s in samples], scn, link=link,
                   overrides=("filter.gyro_fdir=true",))
    texts = [t for t in link.texts() if "gyro y axis faulty" in t]
    assert len(texts) == 1, link.texts()
    assert "t=20.4 s" in texts[0] or "t=20.5 s" in texts[0], texts
    mav = codec.new_mav(None)
    rx = codec.new_mav(None)
    status = []
    for m in link.of("ADS_FILTER_STATUS"):
        for p in rx.parse_buffer(m.pack(mav)) or []:
            status.append(codec.decode(p))
    last = status[-1]
    assert last.gyro_faults == 1
    assert last.flags & mavlink.ADS_STATUS_FLAGS_GYRO_AXIS_FAULT
    assert not last.flags & mavlink.ADS_STATUS_FLAGS_GYRO_LOST
    before = [s for s in status if s.t_s < 20.0]
    assert before and all(s.gyro_faults == 0 for s in before)


def test_status_goes_out_while_the_filter_waits_for_its_first_sun(samples, scn):
    """A start (or a reset) in eclipse: the filter cannot initialise without a sun vector, and the
    ground must still see the sensors and the filter waiting: the status at its rate, mode init."""
    cap = Capture()
    reader = StreamReader(samples, drop=lambda s: s.kind is SensorKind.SUN)
    loop = make_loop(reader, scn, link=cap)
    loop.run(idle_exit_s=0.5)
    assert not loop.filter.initialized
    fs = [codec.decode(m) for m in cap.of("ADS_FILTER_STATUS")]
    assert {s.mode for s in fs} == {"init"}
    assert len(fs) >= DURATION_S - 2, len(fs)
    assert cap.of("ADS_ESTIMATE") == []


# ------------------------------------------------------------------ standard status (common)
def _wire(msgs):
    """``msgs`` packed and parsed again by pymavlink (what a GCS gets)."""
    tx, rx = codec.new_mav(None), codec.new_mav(None)
    return [p for m in msgs for p in rx.parse_buffer(m.pack(tx)) or []]


class Journal(Capture):
    """A stand-in link that also keeps, in the order they happened, the magnetometer tests of
    the filter (each sample's outcome and the NIS the step left), between the messages sent."""

    def __init__(self):
        super().__init__()
        self.log = []

    def send(self, msg):
        super().send(msg)
        self.log.append(("sent", msg))

    def watch(self, f):
        step = f.step

        def recorded(t, **kw):
            out = step(t, **kw)
            if "mag_B" in kw:
                self.log.append(("mag", out.mag, f.last_nis("mag")))
            return out

        f.step = recorded
        return f


def test_estimator_status_carries_the_magnetometer_test_ratio_of_the_step_before_it(samples, scn):
    """ESTIMATOR_STATUS goes with every status; its mag_ratio is the NIS of the last magnetometer
    test before it over the 2-dof chi-square gate (-2 ln(1 - p): computed here, not by the
    filter), and above 1 for an outlier the filter gated out."""
    import dataclasses

    from ads.filters import Outcome

    # the magnetometer sample just before the status of t = 21 s: turned by 90 degrees (an
    # outlier of the same magnitude)
    t_bad = max(s.t_s for s in samples if isinstance(s, Sample) and s.kind is SensorKind.MAG
                and s.t_s <= 21.0 + 1e-9)

    def outlier(s):
        if isinstance(s, Sample) and s.kind is SensorKind.MAG and s.t_s == t_bad:
            x, y, z = s.value
            return dataclasses.replace(s, value=np.array([y, -x, z]))
        return s

    link = Journal()
    reader = StreamReader([outlier(s) for s in samples])
    cfg_gate = -2.0 * math.log(1.0 - 0.999)           # flight.toml gate_prob, 2 dof
    loop = make_loop(reader, scn, link=link)
    loop.make_filter = (lambda mk: lambda: link.watch(mk()))(loop.make_filter)
    loop.filter = link.watch(loop.filter)
    assert loop.filter.tuning.gate_prob == 0.999
    loop.run(idle_exit_s=None, duration_s=DURATION_S - 1.0)
    n_status = len(link.of("ADS_LOOP_STATUS"))
    assert len(link.of("ESTIMATOR_STATUS")) == len(link.of("SYS_STATUS")) == n_status
    last_mag = None
    checked = gated = 0
    for entry in link.log:
        if entry[0] == "mag":
            last_mag = entry
            continue
        m = entry[1]
        if m.get_type() != "ESTIMATOR_STATUS":
            continue
        (w,) = _wire([m])
        d = codec.decode(w)
        if last_mag is None or last_mag[2] != last_mag[2]:
            assert w.mag_ratio == 0.0       # no test yet: 0, as for a source not in use
            continue
        _, out, nis = last_mag
        assert w.mag_ratio == pytest.approx(nis / cfg_gate, rel=1e-6), (d.t_s, out)
        assert (w.mag_ratio > 1.0) == (out is Outcome.GATED)
        checked += 1
        if out is Outcome.GATED:
            gated += 1
            assert abs(d.t_s - 21.0) < 1e-6 and w.mag_ratio > 10.0
        if d.t_s > 5.0:
            assert d.attitude_good and w.flags == codec.mavlink.ESTIMATOR_ATTITUDE
        # nothing claimed of a position: no ratio, no accuracy
        assert w.pos_horiz_ratio == w.pos_vert_ratio == w.hagl_ratio == w.tas_ratio == 0.0
        assert math.isnan(w.pos_horiz_accuracy) and math.isnan(w.pos_vert_accuracy)
    assert checked >= n_status - 2 and gated == 1
    # the sun's ratio rides in vel_ratio, and is a ratio too (in sunlight, some > 0)
    sun = [w.vel_ratio for w in _wire(link.of("ESTIMATOR_STATUS"))]
    assert max(sun) > 0.0 and all(0.0 <= r < 1e3 for r in sun)


def _sys(link):
    return [(codec.decode(e), codec.decode(s)) for e, s in
            zip(_wire(link.of("ESTIMATOR_STATUS")), _wire(link.of("SYS_STATUS")), strict=True)]


def test_sys_status_bits_follow_the_gyro_watchdog(samples, scn):
    """SYS_STATUS: gyro, magnetometer, sun (OPTICAL_FLOW) and AHRS present and enabled; the gyro's
    health bit (and the AHRS's, and ESTIMATOR_ATTITUDE) cleared while the gyro is silent, set
    again once it is back."""
    R = codec.mavlink
    bits = codec.SYS_SENSOR_BITS
    link = Capture()
    _run(samples, scn, link=link, speed=10.0,
         drop=lambda s: s.kind is SensorKind.GYRO and 15.0 <= s.t_s < 20.0)
    status = _sys(link)
    want = (R.MAV_SYS_STATUS_SENSOR_3D_GYRO | R.MAV_SYS_STATUS_SENSOR_3D_MAG
            | R.MAV_SYS_STATUS_SENSOR_OPTICAL_FLOW | R.MAV_SYS_STATUS_AHRS)
    assert want == bits["gyro"] | bits["mag"] | bits["sun"] | bits["ahrs"]
    assert all(s.present == s.enabled == want for _, s in status)
    assert all(s.health & ~s.present == 0 for _, s in status)
    silent = [(e, s) for e, s in status if not s.healthy("gyro")]
    assert silent, "the status sent when the watchdog fired says so"
    assert all(15.0 < e.t_s < 20.5 for e, _ in silent)
    assert all(not s.healthy("ahrs") and not e.attitude_good for e, s in silent)
    assert all(s.healthy("mag") and s.healthy("sun") for _, s in silent)
    after = [(e, s) for e, s in status if e.t_s > 25.0]
    assert after and all(s.healthy("gyro") and s.healthy("ahrs") and e.attitude_good
                         for e, s in after)
    before = [s for e, s in status if 5.0 < e.t_s < 15.0]
    assert before and all(s.health == want for s in before)
    # battery not sent; load in permille; no receive errors on a stand-in link
    w = _wire(link.of("SYS_STATUS"))[-1]
    assert (w.voltage_battery, w.current_battery, w.battery_remaining) == (65535, -1, -1)
    assert 0 <= w.load <= 1000 and w.drop_rate_comm == 0 and w.errors_comm == 0


def test_sys_status_sun_bit_clears_when_a_sun_head_falls_silent(samples, scn):
    link = Capture()
    _run(samples, scn, link=link, speed=10.0,
         drop=lambda s: s.kind is SensorKind.SUN and s.sensor_id == 2 and s.t_s >= 20.0)
    status = _sys(link)
    assert all(s.healthy("sun") for e, s in status if e.t_s < 20.0)
    late = [s for e, s in status if e.t_s > 22.0]
    assert late and all(s.healthy("sun") is False and s.healthy("gyro") for s in late)


def test_sys_status_has_no_sun_bit_without_sun_heads(samples, scn):
    import dataclasses

    link = Capture()
    reader = StreamReader([s for s in samples if not (isinstance(s, Sample)
                                                      and s.kind is SensorKind.SUN)])
    cfg = fc.load(overrides=[f'mission.epoch_utc="{scn.epoch.isoformat()}"', "log.enabled=false"])
    cfg = dataclasses.replace(cfg, sensors=dataclasses.replace(cfg.sensors, sun=None))
    tuning = filter_tuning(cfg)
    truth0 = next(s for s in samples if isinstance(s, TruthSample))

    def started():      # no sun, no TRIAD: started from the truth
        f = make_filter(cfg.filter.name, tuning)
        f.initialize(truth0.t_s, truth0.q_ib)
        return f

    loop = FlightLoop(cfg, reader, link, started, onboard_reference(cfg))
    loop.run(idle_exit_s=None, duration_s=5.0)
    status = [s for _, s in _sys(link)]
    assert status and all(s.healthy("sun") is None and s.healthy("gyro") for s in status)


def test_a_status_sent_at_once_after_a_regular_one_does_not_divide_by_almost_nothing(samples, scn):
    """A mode change or a command sends the status at once, maybe a microsecond of sensor time
    after the regular one: the loop's speed and CPU load are over at least half a status period,
    so they keep the last values (once, a CPU load of 2.8e11 went out and the ground refused it)."""
    cap = Capture()
    cpu = iter(range(0, 10**9, 1))        # 1 CPU-second per reading: any tiny d_t would show
    loop = make_loop(StreamReader(samples), scn, link=cap)
    loop.cpu = lambda: float(next(cpu))
    loop.run(duration_s=10.0, idle_exit_s=0.5)
    t = loop.t_done
    loop._send_status(t)
    loop._send_status(t + 1e-9)
    loop._send_status(t + 2e-9)
    loads = [m.cpu_load for m in cap.of("ADS_LOOP_STATUS")]
    assert len(loads) > 10 and np.nanmax(loads) < 100.0, loads
