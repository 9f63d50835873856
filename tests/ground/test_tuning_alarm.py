"""The ground's tuning alarm: the windowed NIS test of ``ads estimate`` on the telemetry stream.

Real parts: ADS_ESTIMATE encoded with the project's codec, parsed by pymavlink, classified and
handed to the ground's :class:`ground.app.Pipeline` with the shipped alarm table and a Rerun view
(the ``.rrd`` read back). The chi-square band of the window is checked by seeded draws.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from ads.samples import Estimate
from ads.telemetry import codec
from ads.tuning_check import ALPHA, WINDOW, NisWindows, nis_band, window_band
from ground.alarms import AlarmTable, estimate_sensor
from ground.app import Pipeline
from ground.receiver import _raw_bytes, classify, parse_datagram
from ground.view import TelemetryView

from .test_view_rrd import read_rrd

ALARMS = Path(__file__).resolve().parents[2] / "ground" / "alarms.toml"
HZ = 10.0


def estimate_datagrams(nis: np.ndarray, mode: str = "sun", dof: int = 2, t0_s: float = 0.0,
                       rejected: int = 0, mav=None):
    """One datagram per message of an estimate at 10 Hz, each with the given NIS (``mav``: the
    sender, to go on with its sequence numbers)."""
    mav = mav or codec.new_mav(None, sysid=1, compid=1)
    P = np.diag([1e-6] * 3 + [1e-10] * 3 + [1e-12] * 3)
    out = []
    for k, v in enumerate(nis):
        t = t0_s + k / HZ
        est = Estimate(t_s=t, q_ib=np.array([1.0, 0, 0, 0]), omega_B=np.zeros(3),
                       bias_B=np.zeros(3), domega_B=np.zeros(3), P=P, mode=mode,
                       nis=float(v), nis_dof=dof, fused=2, rejected=rejected)
        for m in codec.estimate_messages(mav, est, step=k):
            out.append((t, bytes(m.pack(mav))))
            mav.seq = (mav.seq + 1) % 256
    return out


def feed(pipe: Pipeline, datagrams) -> None:
    mav = codec.new_mav()
    for t, d in datagrams:
        for m in parse_datagram(mav, d):
            pipe.handle_packet(classify(m, _raw_bytes(m), 1.7e9 + t, mav))


def events(pipe):
    """The tuning alarm's events (a NIS of 500 also raises the per-step ``nis_bound``)."""
    return [(e.rule, e.signal, e.kind, round(e.onboard_s, 1)) for e in pipe.alarm_events
            if e.rule.startswith("tuning")]


def test_overconfident_windows_raise_with_the_suggestion_and_clear_when_it_fits(tmp_path):
    """Two windows in a row above the band raise (the shipped rule's for_s: one window alone is
    not enough, a healthy pass has those); the first that fits again clears."""
    rng = np.random.default_rng(12)
    n = WINDOW
    fits = rng.chisquare(2, 3 * n)                 # 3 windows that fit
    high = 3.0 * rng.chisquare(2, 2 * n)           # two windows with NIS 3x too high
    back = rng.chisquare(2, 2 * n)                 # and fitting again
    rec = rr.RecordingStream("cubesat-ads-test")
    rrd = tmp_path / "tuning.rrd"
    rec.save(str(rrd))
    view = TelemetryView(rec)
    pipe = Pipeline(alarms=AlarmTable.from_file(ALARMS), view=view)
    feed(pipe, estimate_datagrams(np.concatenate([fits, high, back])))
    view.close()
    rec.flush()
    rec.disconnect()

    t_end_high = (5 * n - 1) / HZ          # the second high window's last value completes it
    t_end_next = (6 * n - 1) / HZ
    assert events(pipe) == [
        ("tuning_overconfident", "tuning.sun.nis_over_band", "raise", round(t_end_high, 1)),
        ("tuning_overconfident", "tuning.sun.nis_over_band", "clear", round(t_end_next, 1))]
    raised = pipe.alarm_events[0]
    assert "overconfident" in raised.text
    assert "ads estimate --adaptive" in raised.text and "ads tune allan" in raised.text
    assert raised.value == pytest.approx(high[n:].mean() / window_band(n, 2)[1], rel=1e-6)
    assert pipe.alarms.active == 0
    fits_seen = pipe.tuning.last["sun"]
    assert fits_seen.verdict == "fits" and fits_seen.n == n
    # Rerun: one row per complete window (7), the means of the high windows among them
    rows, _, batches = read_rrd(rrd)
    assert rows["/tuning/sun"] == 7
    vals = np.concatenate([np.asarray(b.column("Scalars:scalars").to_pylist())
                           for b in batches["/tuning/sun"]])
    assert vals.shape == (7, 3)
    np.testing.assert_allclose(vals[3, 0], high[:n].mean(), rtol=1e-6)  # float32 on the wire
    np.testing.assert_allclose(vals[4, 0], high[n:].mean(), rtol=1e-6)
    np.testing.assert_allclose(vals[:, 1:], [window_band(n, 2)] * 7)


def test_one_window_outside_alone_raises_nothing():
    rng = np.random.default_rng(13)
    n = WINDOW
    pipe = Pipeline(alarms=AlarmTable.from_file(ALARMS))
    feed(pipe, estimate_datagrams(np.concatenate([rng.chisquare(2, n), 3.0 * rng.chisquare(2, n),
                                                  rng.chisquare(2, 2 * n)])))
    assert events(pipe) == []
    assert pipe.tuning.last["sun"].verdict == "fits"


def test_underconfident_window_in_eclipse_is_the_magnetometer():
    rng = np.random.default_rng(3)
    n = WINDOW
    pipe = Pipeline(alarms=AlarmTable.from_file(ALARMS))
    feed(pipe, estimate_datagrams(rng.chisquare(2, 2 * n) / 3.0, mode="eclipse"))   # specs 3x large
    assert [e[:3] for e in events(pipe)] == [
        ("tuning_underconfident", "tuning.mag.nis_under_band", "raise")]
    assert "underconfident" in pipe.alarm_events[0].text
    assert pipe.alarms.active == 1         # raised by the second window as low, once


def test_consistent_stream_and_gated_steps_raise_nothing():
    """Consistent NIS of all three sensors: no alarm. Steps with a measurement gated out carry a
    NIS that is not of a clean fusion and stay out of the windows, as in ``ads estimate``."""
    rng = np.random.default_rng(5)
    n = WINDOW
    pipe = Pipeline(alarms=AlarmTable.from_file(ALARMS))
    tx = codec.new_mav(None, sysid=1, compid=1)
    feed(pipe, estimate_datagrams(rng.chisquare(2, 4 * n), mode="sun", mav=tx))
    feed(pipe, estimate_datagrams(rng.chisquare(3, 4 * n), mode="sun", dof=3, t0_s=4 * n / HZ,
                                  mav=tx))
    feed(pipe, estimate_datagrams(rng.chisquare(2, 4 * n), mode="eclipse", t0_s=8 * n / HZ,
                                  mav=tx))
    assert pipe.alarm_events == []
    assert {k: v.verdict for k, v in pipe.tuning.last.items()} == {
        "sun": "fits", "gyro": "fits", "mag": "fits"}
    gated = Pipeline(alarms=AlarmTable.from_file(ALARMS))
    tx = codec.new_mav(None, sysid=1, compid=1)
    feed(gated, estimate_datagrams(np.full(2 * n, 500.0), rejected=1, mav=tx))
    assert events(gated) == [] and gated.tuning.last == {}
    feed(gated, estimate_datagrams(np.full(2 * n, 500.0), t0_s=2 * n / HZ, mav=tx))  # fused
    assert [e[:3] for e in events(gated)] == [
        ("tuning_overconfident", "tuning.sun.nis_over_band", "raise")]


def test_sensor_attribution():
    assert estimate_sensor(3, "sun") == "gyro"
    assert estimate_sensor(2, "sun") == "sun"
    assert estimate_sensor(2, "eclipse") == "mag"
    assert estimate_sensor(6, "eclipse") == "dof6"


def test_window_restarts_when_time_goes_back():
    w = NisWindows(window=3)
    assert w.add("sun", 2, 100.0, 10.0) is None
    assert w.add("sun", 2, 100.0, 10.1) is None
    assert w.add("sun", 2, 2.0, 0.0) is None        # a flight-loop restart: afresh
    assert w.add("sun", 2, 2.0, 0.1) is None
    fit = w.add("sun", 2, 2.0, 0.2)
    assert fit.mean_nis == pytest.approx(2.0) and fit.t0_s == 0.0


@pytest.mark.parametrize("n, dof", [(WINDOW, 2), (WINDOW, 3), (20, 2)])
def test_the_chi_square_band_of_a_window_mean(n, dof):
    """The mean of ``n`` true chi-square(dof) draws lies inside :func:`nis_band` with
    probability 1 - alpha (checked on 20 000 seeded windows, to 3 binomial sigma), and inside the
    widened band of the alarm far more often; NIS 3x too high or too low leaves the widened band."""
    from scipy import stats

    lo, hi = nis_band(n, dof, ALPHA)
    assert lo == pytest.approx(stats.chi2.ppf(ALPHA / 2, n * dof) / n, rel=1e-6)
    assert hi == pytest.approx(stats.chi2.ppf(1 - ALPHA / 2, n * dof) / n, rel=1e-6)
    m = 20_000
    means = np.random.default_rng(n * 10 + dof).chisquare(dof, (m, n)).mean(axis=1)
    outside = np.mean((means < lo) | (means > hi))
    sd = np.sqrt(ALPHA * (1 - ALPHA) / m)
    assert abs(outside - ALPHA) < 3 * sd, outside
    wlo, whi = window_band(n, dof)
    assert np.mean((means < wlo) | (means > whi)) <= ALPHA
    if n >= WINDOW:
        assert np.all(3.0 * means > whi) and np.all(means / 3.0 < wlo)
