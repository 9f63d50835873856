"""The fuzz harness (tests/ground/fuzz.py) on the ground's receive path: no input crashes it,
every real packet interleaved with the junk over real UDP on 127.0.0.1 is recorded, in order.
``ADS_FUZZ_N`` sets the count of the slow runs (default 100 000)."""

from __future__ import annotations

import math
import os

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ads.telemetry import codec
from ground.app import Pipeline
from ground.receiver import Receiver, _raw_bytes, classify, packets_from_tlog, parse_datagram
from ground.synth import synth_stream

from . import fuzz
from .conftest import free_udp_port

KEY = bytes(range(32))
N_SLOW = int(os.environ.get("ADS_FUZZ_N", "100000"))


def _in_order(sub: list[bytes], seq: list[bytes]) -> bool:
    it = iter(seq)
    return all(any(x == y for y in it) for x in sub)


def _direct(tmp_path, n, key=None, seed=0):
    real = [p.data for p in synth_stream(60.0, seed=1, key=key)]
    pipe = fuzz.station(tmp_path)
    res = fuzz.run_direct(pipe, fuzz.corpus(n, real, seed=seed), key=key)
    pipe.close()
    pipe.view.rec.flush()
    print(res.line(), res.by_category)
    assert res.crashes == 0, res.first_crash
    assert pipe.sink_errors == 0 and pipe.view.bad_rows == 0
    assert res.inputs == n and set(res.by_category) == set(fuzz.CATEGORIES)
    # the view and the alarms were fed (the corpus holds in-range frames of the dialect too)
    # and the out-of-range ones were refused, never shown
    assert pipe.view.handled > 0 and sum(pipe.refused.values()) > 0
    return pipe


def _udp(tmp_path, n, key=None, seed=0):
    real = [p.data for p in synth_stream(120.0, seed=1, key=key)]
    pipe = fuzz.station(tmp_path)
    rx = Receiver(f"udpin:127.0.0.1:{free_udp_port()}", key=key)
    try:
        res = fuzz.run_udp(pipe, rx, fuzz.corpus(n, real, seed=seed, causal=True), real)
    finally:
        rx.close()
        pipe.close()
        pipe.view.rec.flush()
    recorded = [p.raw for p in packets_from_tlog(tmp_path / "pass.tlog")]
    rec_set = set(recorded)
    res.real_recorded = sum(1 for r in real if r in rec_set)
    print(res.line())
    assert res.crashes == 0, res.first_crash
    assert pipe.sink_errors == 0 and pipe.view.bad_rows == 0
    assert res.real_recorded == len(real)
    assert _in_order(real, recorded)
    if key is not None:                       # a signed link records signed packets only
        assert rec_set <= set(real)
    return res


def test_fuzz_direct(tmp_path):
    _direct(tmp_path, 20_000)


def test_fuzz_over_udp_with_a_real_stream(tmp_path):
    _udp(tmp_path, 20_000)


def test_fuzz_over_udp_on_a_signed_link(tmp_path):
    _udp(tmp_path, 20_000, key=KEY, seed=1)


@pytest.mark.slow
def test_fuzz_direct_many(tmp_path):
    _direct(tmp_path, N_SLOW, seed=2)


@pytest.mark.slow
def test_fuzz_over_udp_many(tmp_path):
    _udp(tmp_path, N_SLOW, seed=3)


# -- properties (Hypothesis) -------------------------------------------------------------------
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=400))
def test_any_datagram_is_classified_never_raises(data):
    mav = codec.new_mav(None)
    pipe = Pipeline()
    for m in parse_datagram(mav, data):
        pipe.handle_packet(classify(m, _raw_bytes(m), 1.8e9, mav))
    assert sum(pipe.stats.counts.values()) >= (1 if data else 0)


floats32 = st.floats(width=32, allow_nan=True, allow_infinity=True)


@settings(max_examples=300, deadline=None)
@given(t=st.integers(0, 2 ** 64 - 1), q=st.lists(floats32, min_size=4, max_size=4),
       w=st.lists(floats32, min_size=3, max_size=3), nis=floats32)
def test_an_estimate_with_any_values_is_shown_only_in_range(t, q, w, nis):
    mav = codec.new_mav(None)
    frame = bytes(mav.ads_estimate_encode(t, q, w, [0.0] * 3, [math.nan] * 3, [0.01] * 3, nis, 3,
                                          1, 1, 0, 1).pack(mav))
    shown = []

    class View:                                # records what the pipeline hands the view
        def handle_decoded(self, name, d, t_on, t_rx):
            shown.append((d, t_on))

        def log_event(self, *a):
            pass

        def log_link(self, *a):
            pass

    pipe = Pipeline(view=View())
    for m in parse_datagram(codec.new_mav(None), frame):
        pipe.handle_packet(classify(m, _raw_bytes(m), 1.8e9))
    assert len(shown) + sum(pipe.refused.values()) == 1
    for d, t_on in shown:
        assert 0.0 <= t_on <= 3.2e8
        n = math.sqrt(sum(x * x for x in d.q_ib))
        assert abs(n - 1.0) <= 0.05 or all(math.isnan(x) for x in d.q_ib)
        assert all(math.isnan(x) or abs(x) <= 35.0 for x in d.omega_B)
        assert math.isnan(d.nis) or 0.0 <= d.nis <= 1e12
