"""A stalled flight process is survived: ``ads fly`` stopped with SIGSTOP for 30 s and later for
60 s in the middle of a pass, then continued with SIGCONT.

The real chain of tests/test_integration_fly.py (``ads sim`` heads on slcan and serial pty
links, ``ads fly``, MAVLink over UDP on 127.0.0.1 parsed with pymavlink here) at real time, on
the ``orbit`` scenario (sunlit for its first 700 s). While ``ads fly`` is stopped the heads keep
sending until the pty links are full and then wait (back-pressure), so the flight side meets
tens of seconds of buffered samples, older than its own clock by more than half the 41.9 s CAN
time wrap, when it continues. Checked:

* every sample the loop processed has the time it was sent with (its value is the truth log's
  value at that time), and the estimate times have no jump: no sample placed a wrap off;
* the filter recovers: the attitude error against the truth is under 1 deg from 60 s after each
  stall on (the sun is seen throughout);
* STATUSTEXT says the loop did not run (with how long), and the counters say what was lost.

Prints the longest HEARTBEAT silence and the error at each stall and 60 s after it.
"""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest

from tests.ads.test_flight_link import _free_udp_port
from tests.test_integration_fly import Ground, _start_fly, _start_sim, _truth

pytestmark = pytest.mark.slow

SCENARIO = "orbit"
DURATION_S = 270.0
# (sensor time at which to stop, wall s stopped); the second 60 s after the first is over
STALLS = ((20.0, 30.0), (125.0, 60.0))
CAN_WRAP_S = (1 << 22) * 1e-5


class TimedGround(Ground):
    """The integration test's receiver, also keeping each message's arrival (monotonic) time."""

    def __init__(self, port: int):
        self.arrivals = []
        super().__init__(port)

    def _run(self):
        while not self._stop:
            m = self.conn.recv_match(blocking=True, timeout=0.2)
            if m is None or m.get_type() == "BAD_DATA":
                continue
            self.arrivals.append(time.monotonic())
            self.msgs.append(m)


def _newest_estimate_t(ground):
    from ads.telemetry import codec

    est = ground.of("ADS_ESTIMATE")
    return codec.decode(est[-1]).t_s if est else -1.0


@pytest.fixture(scope="module")
def stalled_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("stall")
    port = _free_udp_port()
    ground = TimedGround(port)
    sim, specs = _start_sim(tmp, DURATION_S, 1.0, scenario=SCENARIO)
    # its own session: a stopped process in a process group that another exit leaves orphaned
    # gets SIGHUP from the kernel (POSIX job control), which is not what is tested here
    fly = _start_fly(tmp, specs, port, scenario=SCENARIO, new_session=True)
    stalls = []
    try:
        for t_stop, hold_s in STALLS:
            deadline = time.monotonic() + t_stop + 120.0
            while _newest_estimate_t(ground) < t_stop:
                assert fly.poll() is None, (tmp / "fly.err").read_text()[-3000:]
                assert time.monotonic() < deadline, "the flight side did not reach the stall"
                time.sleep(0.05)
            os.kill(fly.pid, signal.SIGSTOP)
            w0 = time.monotonic()
            t_at = _newest_estimate_t(ground)
            time.sleep(hold_s)
            os.kill(fly.pid, signal.SIGCONT)
            stalls.append({"t_s": t_at, "hold_s": hold_s, "wall0": w0,
                           "wall1": time.monotonic()})
        sim.wait(timeout=DURATION_S + 200)
        fly.wait(timeout=90)
    finally:
        for p in (fly, sim):
            if p.poll() is None:
                os.kill(p.pid, signal.SIGCONT)
                p.kill()
        time.sleep(0.5)
        ground.close()
    return {"tmp": tmp, "ground": ground, "stalls": stalls, "fly_rc": fly.returncode,
            "sim_rc": sim.returncode}


def _estimates(run):
    from ads.telemetry import codec

    return [codec.decode(m) for m in run["ground"].of("ADS_ESTIMATE")]


def test_processes_ran_through_both_stalls(stalled_run):
    tmp = stalled_run["tmp"]
    assert stalled_run["sim_rc"] == 0, (tmp / "sim.err").read_text()[-3000:]
    assert stalled_run["fly_rc"] == 0, (tmp / "fly.err").read_text()[-3000:]
    assert len(stalled_run["stalls"]) == 2


def test_every_processed_sample_has_the_time_it_was_sent_with(stalled_run):
    """The raw log's samples (what the loop processed) against the truth log (what the heads
    sent, by time): a sample placed a wrap off would carry another time's value."""
    from ads.sensorlog import read_log

    tmp = stalled_run["tmp"]
    truth = read_log(tmp / "truth.csv", required=("t",))
    row = {round(float(t), 3): i for i, t in enumerate(truth.t)}
    (session,) = list((tmp / "rawlog").iterdir())
    samples = read_log(session / "samples_0000.csv", required=("t",))
    gyro = samples.gyro_B
    have = np.all(np.isfinite(gyro), axis=1)
    assert have.sum() > 0.9 * 20 * DURATION_S
    bad = []
    for t, g in zip(samples.t[have], gyro[have]):
        i = row.get(round(float(t), 3))
        if i is None or not np.allclose(truth.gyro_B[i], g, atol=2e-5, rtol=0):
            bad.append(float(t))
    assert not bad, f"{len(bad)} gyro samples at a time that is not theirs: {bad[:10]}"
    assert samples.t.max() <= DURATION_S + 1.0


def test_estimate_times_have_no_jump(stalled_run):
    t = np.array([e.t_s for e in _estimates(stalled_run)])
    assert np.all(np.diff(t) > 0)
    assert np.diff(t).max() < CAN_WRAP_S / 2, f"a jump of {np.diff(t).max():.2f} s"
    assert t[-1] == pytest.approx(DURATION_S, abs=1.0)


def test_filter_recovers_within_60_s_and_the_operator_is_told(stalled_run):
    from ads.rotations import small_angle_error
    from ads.telemetry import codec

    tmp, g = stalled_run["tmp"], stalled_run["ground"]
    t_true, q_true, eclipse = _truth(tmp)
    index = {round(float(x), 3): i for i, x in enumerate(t_true)}
    rows = []
    for e in _estimates(stalled_run):
        i = index.get(round(e.t_s, 3))
        if i is not None and e.mode != "init":
            rows.append((e.t_s, np.degrees(np.linalg.norm(small_angle_error(q_true[i], e.q_ib))),
                         bool(eclipse[i])))
    t = np.array([r[0] for r in rows])
    t_all = np.array([e.t_s for e in _estimates(stalled_run)])
    print(f"\n{len(t_all)} estimates, {len(rows)} with truth; largest gaps (t, dt): "
          f"{sorted(zip(np.diff(t_all), t_all[:-1]))[-3:]}")
    err = np.array([r[1] for r in rows])
    assert not any(r[2] for r in rows), "the sun is seen throughout this test"

    def err_at(x):
        return float(err[np.argmin(np.abs(t - x))])

    # the longest HEARTBEAT silence (the ground's arrival times)
    hb = np.array([a for a, m in zip(g.arrivals, g.msgs) if m.get_type() == "HEARTBEAT"])
    gaps = np.diff(hb)
    print(f"\nlongest HEARTBEAT silence {gaps.max():.1f} s")
    stalls = stalled_run["stalls"]
    failures = []
    for k, st in enumerate(stalls):
        t_back = st["t_s"] + st["hold_s"]            # sensor time when the loop went on
        after = (t >= t_back + 60.0) & (t < (stalls[k + 1]["t_s"] if k + 1 < len(stalls) else 1e9))
        between = (t > st["t_s"]) & (t < t_back + 60.0)
        print(f"stall {k + 1}: {st['hold_s']:.0f} s at t = {st['t_s']:.1f} s: error at the stall "
              f"{err_at(st['t_s']):.3f} deg, 60 s after {err_at(t_back + 60.0):.3f} deg, max from "
              f"then on {err[after].max() if after.any() else float('nan'):.3f} deg "
              f"({after.sum()} estimates); max in between {err[between].max():.3f} deg")
        if after.sum() < 100:
            failures.append(f"stall {k + 1}: only {after.sum()} estimates from 60 s after it")
        elif err[after].max() >= 1.0:
            failures.append(f"stall {k + 1}: error {err[after].max():.2f} deg 60 s after")
    # the silence is the stall itself, no more than a few seconds longer
    if gaps.max() >= max(s["hold_s"] for s in stalls) + 5.0:
        failures.append(f"HEARTBEAT silent for {gaps.max():.1f} s")
    # outside the two stalls the HEARTBEAT never went silent for long
    in_stall = np.zeros(len(gaps), bool)
    for st in stalls:
        in_stall |= (hb[1:] >= st["wall0"]) & (hb[:-1] <= st["wall1"])
    print(f"longest HEARTBEAT silence outside the stalls {gaps[~in_stall].max():.2f} s")
    if gaps[~in_stall].max() >= 3.0:
        failures.append(f"HEARTBEAT silent for {gaps[~in_stall].max():.1f} s outside the stalls")
    texts = [m.text for m in g.of("STATUSTEXT")]
    told = [x for x in texts if x.startswith("loop stalled ")]
    print("STATUSTEXT:", told)
    held = sorted(float(x.split("stalled ")[1].split(" s")[0]) for x in told)
    if len(held) != 2 or abs(held[0] - 30.0) > 3.0 or abs(held[1] - 60.0) > 3.0:
        failures.append(f"STATUSTEXT of the stalls: {told}")
    loop = codec.decode(g.of("ADS_LOOP_STATUS")[-1])
    sensors = {}
    for m in g.of("ADS_SENSOR_STATUS"):
        s = codec.decode(m)
        sensors[f"{s.kind.value}{s.sensor_id}"] = s
    print(f"loop: steps {loop.steps}, missed {loop.missed_samples}, late {loop.late}, "
          f"reordered {loop.out_of_order}, time slip {loop.time_slip_s:.2f} s")
    print("per sensor (late, seq gaps, driver errors): " + ", ".join(
        f"{k} {v.late}/{v.seq_gaps}/{v.driver_errors}" for k, v in sorted(sensors.items())))
    # the heads waited on the full links: the drivers lost and refused nothing (the loop may
    # still drop a few as late while it catches up: counted in `late`)
    for name, v in sensors.items():
        if v.driver_errors or v.seq_gaps:
            failures.append(f"{name}: {v.seq_gaps} lost, {v.driver_errors} refused by the driver")
    if loop.missed_samples > 0.001 * loop.steps:
        failures.append(f"{loop.missed_samples} gyro samples missed")
    assert not failures, failures
