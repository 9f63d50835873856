"""The MAVLink parameter protocol of the flight side (ads/flight/params.py): the table and its
checks, the overlay file, and the loop answering a pymavlink ground over UDP loopback with the
set taking effect in the estimates. ``tests/test_integration_params.py`` runs it across
processes (``ads sim`` + ``ads fly``, a restart, MAVProxy)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from pymavlink import mavutil

from ads.flight import config as fc
from ads.flight.link import TelemetryLink
from ads.flight.params import PARAMS, FlightParams, SetRefused, render_overlay
from ads.telemetry import codec
from tests.ads.test_flight_link import _free_udp_port
from tests.ads.test_flight_loop import StreamReader, make_loop

mavlink = codec.mavlink


# ----------------------------------------------------------------------------- the table
def test_every_parameter_is_a_configuration_key_with_a_short_name_and_its_type():
    cfg = fc.load()
    p = FlightParams(cfg)
    assert len(p) == len(PARAMS)                    # the shipped config has every sensor
    assert len({s.name for s in PARAMS}) == len(PARAMS)
    for spec in PARAMS:
        assert len(spec.name) <= 16 and spec.name.startswith("ADS_")
        if spec.key:
            v = cfg
            for part in spec.key.split("."):
                v = getattr(v, part)
            want = {bool: mavlink.MAV_PARAM_TYPE_UINT8, float: mavlink.MAV_PARAM_TYPE_REAL32,
                    str: mavlink.MAV_PARAM_TYPE_INT32}[type(v)]
            assert spec.ptype == want, spec
    assert p.value(p.specs[p.index("ADS_Q_DY")]) == cfg.filter.q_dy_rad2_s3
    assert p.value(p.specs[p.index("ADS_FILTER")]) == 0.0          # hybrid
    assert p.value(p.specs[p.index("ADS_CONSIDER")]) == 1.0


def test_a_set_is_checked_as_the_configuration_file_is():
    p = FlightParams(fc.load())
    with pytest.raises(SetRefused, match=r"^ADS_Q_DY=-1 refused: out of range \(> 0\)$"):
        p.set("ADS_Q_DY", -1.0)
    with pytest.raises(SetRefused, match=r"ADS_RATE_STAT=20 refused: faster than estimate = 10.0"):
        p.set("ADS_RATE_STAT", 20.0)                # the whole configuration's consistency
    with pytest.raises(SetRefused, match="no parameter 'ADS_NOPE'"):
        p.set("ADS_NOPE", 1.0)
    with pytest.raises(SetRefused, match="0 or 1"):
        p.set("ADS_FDIR", 2.0)
    with pytest.raises(SetRefused, match="not an integer"):
        p.set("ADS_FILTER", 1.5)
    with pytest.raises(SetRefused, match="0..4"):
        p.set("ADS_FILTER", 7.0)
    with pytest.raises(SetRefused, match="not a finite number"):
        p.set("ADS_GATE_PROB", math.nan)
    with pytest.raises(SetRefused, match="ADS_Q_DY is float, not type 6"):
        p.set("ADS_Q_DY", 1.0, mavlink.MAV_PARAM_TYPE_INT32)
    assert p.cfg == fc.load() and p.sets == 0       # nothing changed by the refusals
    assert p.set("ADS_FILTER", 1.0).effect == "filter" and p.cfg.filter.name == "conventional"
    assert p.set("ADS_FDIR", 1.0) is not None and p.cfg.filter.gyro_fdir is True


def test_a_ground_writing_back_the_float32_it_read_changes_nothing():
    cfg = fc.load()
    p = FlightParams(cfg)
    f32 = float(np.float32(cfg.filter.q_dy_rad2_s3))
    assert f32 != cfg.filter.q_dy_rad2_s3            # 2.8e-8 is not a float32
    assert p.set("ADS_Q_DY", f32) is None
    assert p.cfg.filter.q_dy_rad2_s3 == cfg.filter.q_dy_rad2_s3 and p.sets == 0


def test_the_overlay_keeps_the_sets_and_a_restart_reads_it_back(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = fc.load(overlay=True)
    assert cfg.overlay == "" and cfg.params.overlay_file == "params-overlay.toml"
    p = FlightParams(cfg, cfg.params.overlay_file)
    p.set("ADS_Q_DY", 1e-9)
    p.set("ADS_FILTER", 1.0)
    p.set("ADS_RATE_VEC", 5.0)                      # first: vectors may not outrun estimates
    p.set("ADS_RATE_EST", 5.0)
    p.set("ADS_MODE", 2.0)                          # not kept, on purpose
    assert not (tmp_path / "params-overlay.toml.tmp").exists()
    again = fc.load(overlay=True)
    assert again.filter.q_dy_rad2_s3 == 1e-9 and again.filter.name == "conventional"
    assert again.link.rates_hz.estimate == 5.0
    assert sorted(again.overlay_keys) == ["filter.name", "filter.q_dy_rad2_s3",
                                          "link.rates_hz.estimate", "link.rates_hz.vectors"]
    # --set still wins over the overlay; a command that does not fly never reads it
    assert fc.load(None, ["filter.q_dy_rad2_s3=3e-9"], overlay=True).filter.q_dy_rad2_s3 == 3e-9
    assert fc.load().filter.q_dy_rad2_s3 == 2.8e-8


def test_an_overlay_with_a_key_that_is_not_a_parameter_is_refused_by_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "params-overlay.toml").write_text(
        render_overlay({"filter.q_dy_rad2_s3": 1e-9}) + "[link]\nurl = \"udpout:10.0.0.1:1\"\n")
    with pytest.raises(fc.ConfigError, match=r"params-overlay.toml: link.url is not a parameter"):
        fc.load(overlay=True)
    (tmp_path / "params-overlay.toml").write_text("[filter]\nq_dy_rad2_s3 = -2.0\n")
    with pytest.raises(fc.ConfigError, match=r"q_dy_rad2_s3 = -2.0 out of range"):
        fc.load(overlay=True)


# ----------------------------------------------------------------------- the loop over UDP
@pytest.fixture(scope="module")
def scn():
    from ads.sim.scenarios import get_scenario

    return get_scenario("pass", duration_s=200.0)


@pytest.fixture(scope="module")
def samples(scn):
    from ads.sim.truth import sample_stream

    return list(sample_stream(scn, seed=4))


def _recv_all(conn, type_, n, timeout=5.0, texts=None):
    """Up to ``n`` messages of ``type_``; STATUSTEXTs that come meanwhile go to ``texts``."""
    got, deadline = [], time.monotonic() + timeout
    while len(got) < n and time.monotonic() < deadline:
        m = conn.recv_match(type=[type_, "STATUSTEXT"], blocking=True, timeout=0.05)
        if m is not None and m.get_type() == "STATUSTEXT" and type_ != "STATUSTEXT":
            if texts is not None:
                texts.append(m.text)
        elif m is not None:
            got.append(m)
    return got


def test_a_pymavlink_ground_lists_reads_and_sets_over_udp(samples, scn):
    port = _free_udp_port()
    ground = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255,
                                        source_component=190)
    codec.attach(ground)
    link = TelemetryLink(f"udpout:127.0.0.1:{port}", sysid=1, allow_unsigned_commands=True)
    try:
        loop = make_loop(StreamReader(samples[:200]), scn, link=link)
        link.send(codec.heartbeat_message(link.mav, "init"))
        assert ground.recv_match(type="HEARTBEAT", blocking=True, timeout=5) is not None
        mav = ground.mav
        texts: list[str] = []

        def serve(want_type, n, send):
            send()
            deadline = time.monotonic() + 5
            got = []
            while len(got) < n and time.monotonic() < deadline:
                loop._service(loop.wall())
                got += _recv_all(ground, want_type, n - len(got), timeout=0.05, texts=texts)
            return got

        values = serve("PARAM_VALUE", len(loop.params),
                       lambda: mav.param_request_list_send(1, 1))
        names = [v.param_id for v in values]
        assert names == [s.name for s in loop.params.specs]
        assert {v.param_count for v in values} == {len(loop.params)}
        assert [v.param_index for v in values] == list(range(len(loop.params)))
        qdy = values[names.index("ADS_Q_DY")]
        assert qdy.param_type == mavlink.MAV_PARAM_TYPE_REAL32
        assert qdy.param_value == pytest.approx(2.8e-8, rel=1e-7)
        # read by name and by index
        (r,) = serve("PARAM_VALUE", 1, lambda: mav.param_request_read_send(1, 1, b"ADS_FILTER", -1))
        assert r.param_id == "ADS_FILTER" and r.param_value == 0.0
        (r,) = serve("PARAM_VALUE", 1, lambda: mav.param_request_read_send(1, 1, b"", 2))
        assert r.param_id == names[2]
        # a set: the new value comes back and the running filter computes with it
        (r,) = serve("PARAM_VALUE", 1, lambda: mav.param_set_send(
            1, 1, b"ADS_Q_DY", 1e-9, mavlink.MAV_PARAM_TYPE_REAL32))
        assert r.param_value == pytest.approx(1e-9, rel=1e-7)
        assert loop.filter.tuning.q_dy_rad2_s3 == pytest.approx(1e-9, rel=1e-7)
        # a refused set: the current value comes back, a STATUSTEXT says why
        (r,) = serve("PARAM_VALUE", 1, lambda: mav.param_set_send(
            1, 1, b"ADS_Q_DY", -5.0, mavlink.MAV_PARAM_TYPE_REAL32))
        assert r.param_value == pytest.approx(1e-9, rel=1e-7)
        assert "param ADS_Q_DY=-5 refused: out of range (> 0)" in texts, texts
        assert "param ADS_Q_DY = 1e-09" in texts, texts
        assert loop.params.refused == 1 and loop.fstatus.cmd_invalid == 1
        # a request for another system is not answered
        mav.param_request_list_send(9, 1)
        for _ in range(10):
            loop._service(loop.wall())
        assert _recv_all(ground, "PARAM_VALUE", 1, timeout=0.3) == []
    finally:
        link.close()
        ground.close()


def test_an_unsigned_set_is_refused_when_commands_must_be_signed(samples, scn):
    port = _free_udp_port()
    ground = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255,
                                        source_component=190)
    codec.attach(ground)
    link = TelemetryLink(f"udpout:127.0.0.1:{port}", sysid=1, key=bytes(range(32)))
    try:
        loop = make_loop(StreamReader(samples[:200]), scn, link=link)
        link.send(codec.heartbeat_message(link.mav, "init"))
        assert ground.recv_match(type="HEARTBEAT", blocking=True, timeout=5) is not None
        ground.mav.param_set_send(1, 1, b"ADS_Q_DY", 1e-9, mavlink.MAV_PARAM_TYPE_REAL32)
        ground.mav.param_request_read_send(1, 1, b"ADS_Q_DY", -1)      # a read needs no key
        got = []
        deadline = time.monotonic() + 3
        while not got and time.monotonic() < deadline:
            loop._service(loop.wall())
            got = _recv_all(ground, "PARAM_VALUE", 1, timeout=0.05)
        assert got and got[0].param_value == pytest.approx(2.8e-8, rel=1e-7)
        assert loop.filter.tuning.q_dy_rad2_s3 == 2.8e-8
        assert link.counters.rejected_unsigned == 1 and loop.params.sets == 0
        ground.setup_signing(bytes(range(32)), sign_outgoing=True, link_id=2)
        ground.mav.param_set_send(1, 1, b"ADS_Q_DY", 1e-9, mavlink.MAV_PARAM_TYPE_REAL32)
        deadline = time.monotonic() + 3
        while loop.params.sets == 0 and time.monotonic() < deadline:
            loop._service(loop.wall())
            time.sleep(0.01)
        assert loop.filter.tuning.q_dy_rad2_s3 == pytest.approx(1e-9, rel=1e-7)
    finally:
        link.close()
        ground.close()


def _run(loop, on_step=None):
    est = {}

    def record(f, step):
        if on_step is not None:
            on_step(f, step)
        e = f.estimate()
        est[round(e.t_s, 6)] = (e.q_ib.copy(), e.mode)

    loop.on_step = record
    loop.run(idle_exit_s=0.5)
    return est


def test_a_set_in_flight_changes_the_estimates_from_that_step_on_and_equals_a_filter_tuned_so(
        samples, scn):
    """Q_dy set mid-pass, through the loop's parameter handler: the estimates before the set are
    those of the unchanged run, bit for bit; after it, in the eclipse, they differ from the
    unchanged run and equal those of a run configured with that Q_dy from the start, once the
    two filters have the same state (the state after the set is the unchanged run's, so they
    are equal in the sun, where the hybrid runs gyro-driven and Q_dy plays no part)."""
    from tests.test_integration_fly import mission_overrides

    mission = mission_overrides(scn)[1::2]      # the onboard models on the pass's orbit

    def fresh(overrides=()):
        return make_loop(StreamReader(samples), scn, overrides=[*mission, *overrides])

    base = _run(fresh())
    t_set = 60.0           # in the sun: the eclipse starts at 120 s
    loop = fresh()

    def maybe_set(f, step):
        if f.t_s >= t_set and loop.params.sets == 0:
            loop.handle_param(codec.ParamRequest("set", "ADS_Q_DY", -1, 1e-10,
                                                 mavlink.MAV_PARAM_TYPE_REAL32))

    changed = _run(loop, maybe_set)
    other = _run(fresh(["filter.q_dy_rad2_s3=1e-10"]))
    assert loop.params.sets == 1 and loop.filter.tuning.q_dy_rad2_s3 == 1e-10
    ts = sorted(base)
    before = [t for t in ts if t < t_set]
    ecl = [t for t in ts if base[t][1] == "eclipse"]
    assert len(before) > 100 and len(ecl) > 100
    assert all(np.array_equal(base[t][0], changed[t][0]) for t in before)
    diff = max(float(np.max(np.abs(base[t][0] - changed[t][0]))) for t in ecl)
    same = max(float(np.max(np.abs(other[t][0] - changed[t][0]))) for t in ecl)
    assert diff > 1e-4, diff          # the set changed what the filter computes in eclipse
    assert same < 1e-12, same         # ... into what a filter tuned so from the start computes


def test_a_filter_kind_set_builds_a_new_filter_and_rates_change_the_schedule(samples, scn):
    from tests.ads.test_flight_loop import Capture

    cap = Capture()
    loop = make_loop(StreamReader(samples), scn, link=cap)
    loop.run(duration_s=20.0, idle_exit_s=0.5)
    n_est = len(cap.of("ADS_ESTIMATE"))
    loop.handle_param(codec.ParamRequest("set", "ADS_FILTER", -1, 1.0, mavlink.MAV_PARAM_TYPE_INT32))
    assert loop.filter.kind == "conventional" and not loop.filter.initialized
    loop.handle_param(codec.ParamRequest("set", "ADS_RATE_VEC", -1, 2.0, mavlink.MAV_PARAM_TYPE_REAL32))
    loop.handle_param(codec.ParamRequest("set", "ADS_RATE_EST", -1, 2.0, mavlink.MAV_PARAM_TYPE_REAL32))
    assert any("filter hybrid -> conventional" in t for t in cap.texts())
    loop.run(duration_s=40.0, idle_exit_s=0.5)
    t = np.array([m.time_usec for m in cap.of("ADS_ESTIMATE")[n_est:]]) * 1e-6
    assert len(t) > 20
    # 2 Hz from the set on (the first estimate is the new filter's first, off the grid)
    assert np.allclose(np.diff(t)[1:], 0.5, atol=1e-6), np.diff(t)
    assert codec.decode(cap.of("ADS_FILTER_STATUS")[-1]).mode != "init"


def test_hostile_sets_are_refused_or_applied_and_never_leave_a_bad_configuration():
    """Any name, any float32 value, any type: the table either applies the set (and the
    configuration still loads from its own TOML) or refuses it with SetRefused; nothing else."""
    from hypothesis import given, settings, strategies as st

    names = st.one_of(st.sampled_from([p.name for p in PARAMS]), st.text(max_size=16))
    values = st.floats(width=32, allow_nan=True, allow_infinity=True)
    types = st.sampled_from([0, 1, 2, 6, 9, 10, 255])
    base = fc.load()

    @settings(max_examples=150, deadline=None)
    @given(st.lists(st.tuples(names, values, types), max_size=12))
    def run(sets):
        p = FlightParams(base)
        for name, value, ptype in sets:
            try:
                p.set(name, value, ptype)
            except SetRefused:
                pass
            again = fc.from_dict(fc.tomllib.loads(fc.to_toml(p.cfg)))
            assert again == p.cfg

    run()
