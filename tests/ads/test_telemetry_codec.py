"""Codec round trips: Estimate and status -> bytes on the wire -> decoded dataclasses."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ads.rotations import quat_normalize
from ads.samples import Estimate, SensorKind
from ads.telemetry import codec


def _wire(msgs):
    """Pack with one MAVLink object, parse with another (what the ground does)."""
    tx, rx = codec.new_mav(None, sysid=7, compid=1), codec.new_mav(None, sysid=255, compid=190)
    buf = b"".join(m.pack(tx) for m in msgs)
    out = rx.parse_buffer(buf)
    assert len(out) == len(msgs)
    return out


def _spd(rng, n):
    A = rng.normal(size=(n, n)) * 1e-3
    return A @ A.T + np.eye(n) * 1e-8


def _estimate(rng, n, mode="sun"):
    q = quat_normalize(rng.normal(size=4))
    dom = rng.normal(size=3) * 1e-4 if n == 9 else np.full(3, np.nan)
    return Estimate(t_s=1234.56789, q_ib=q, omega_B=rng.normal(size=3) * 0.01,
                    bias_B=rng.normal(size=3) * 1e-4, domega_B=dom, P=_spd(rng, n), mode=mode,
                    nis=1.7, nis_dof=3, rejected=1, fused=2)


@pytest.mark.parametrize("n", [6, 9])
def test_estimate_round_trip(n):
    rng = np.random.default_rng(n)
    est = _estimate(rng, n, mode="eclipse")
    aq, aqc, e_msg, c_msg = _wire(codec.estimate_messages(codec.new_mav(None), est, step=42))
    assert aq.get_type() == "ATTITUDE_QUATERNION" and aqc.get_type() == "ATTITUDE_QUATERNION_COV"
    # ATTITUDE_QUATERNION q1 = w: the scalar-first convention crosses unchanged
    np.testing.assert_allclose([aq.q1, aq.q2, aq.q3, aq.q4], est.q_ib, atol=1e-7)
    assert aq.time_boot_ms == 1234567
    np.testing.assert_allclose(np.reshape(aqc.covariance, (3, 3)), est.P[:3, :3], rtol=1e-6)

    e = codec.decode(e_msg)
    c = codec.decode(c_msg)
    assert isinstance(e, codec.EstimateMsg) and isinstance(c, codec.CovarianceMsg)
    assert e.t_s == pytest.approx(1234.567890, abs=1e-6) and c.t_s == e.t_s
    assert e.mode == "eclipse" and e.nis_dof == 3 and e.fused == 2 and e.rejected == 1
    assert e.step == 42 and c_msg.step == 42
    np.testing.assert_allclose(e.q_ib, est.q_ib, atol=1e-7)
    np.testing.assert_allclose(e.sigma_att, est.sigma_att, rtol=1e-6)
    if n == 6:
        assert np.all(np.isnan(e.domega_B))
    else:
        np.testing.assert_allclose(e.domega_B, est.domega_B, rtol=1e-6)
    assert c.n_states == n
    np.testing.assert_allclose(c.P, est.P, rtol=1e-6, atol=1e-12)
    back = codec.estimate_from_messages(e, c)
    assert back.P.shape == (n, n) and back.mode == "eclipse"
    np.testing.assert_allclose(back.sigma_att, est.sigma_att, rtol=1e-6)


def test_six_state_covariance_is_the_21_entry_triangle_then_nan():
    P = np.arange(36, dtype=float).reshape(6, 6)
    P = P + P.T
    packed = codec.pack_upper(P)
    assert packed.shape == (45,) and packed.dtype == np.float32
    assert packed[0] == P[0, 0] and packed[1] == P[0, 1] and packed[6] == P[1, 1]
    assert np.all(np.isfinite(packed[:21])) and np.all(np.isnan(packed[21:]))
    np.testing.assert_array_equal(codec.unpack_upper(packed, 6), P)


@settings(max_examples=50, deadline=None)
@given(n=st.sampled_from([6, 9]), seed=st.integers(0, 2**32 - 1))
def test_pack_unpack_keeps_a_covariance_symmetric_positive_definite(n, seed):
    P = _spd(np.random.default_rng(seed), n)
    back = codec.unpack_upper(codec.pack_upper(P), n)
    np.testing.assert_array_equal(back, back.T)
    np.testing.assert_allclose(back, P, rtol=1e-6, atol=1e-13)
    assert np.all(np.linalg.eigvalsh(back) > 0)


def test_bad_covariance_shape_is_a_clear_error():
    with pytest.raises(ValueError, match="square"):
        codec.pack_upper(np.zeros((10, 10)))
    with pytest.raises(ValueError, match="n_states"):
        codec.unpack_upper(np.zeros(45), 0)


def test_unknown_mode_name_goes_out_as_other():
    est = _estimate(np.random.default_rng(0), 6, mode="dynamics-only")
    e = codec.decode(_wire(codec.estimate_messages(codec.new_mav(None), est))[2])
    assert e.mode == "other"


def test_status_round_trips():
    fs = codec.FilterStatus(t_s=10.0, mode="sun", mode_request="eclipse", nis=3.25, nis_dof=2,
                            q_dy=2.0**-10, fused_total=70000, rejected_sun=3, rejected_mag=4,
                            rejected_dyn=5, flags=0b100001, mode_changes=2, resets=1,
                            cmd_accepted=6, cmd_rejected_unsigned=7, cmd_rejected_badsig=8,
                            cmd_invalid=9)
    ss = codec.SensorStatus(kind=SensorKind.SUN, sensor_id=3, t_s=10.0, health="silent",
                            age_s=2.5, samples=100, invalid=2, rejected=1, late=4,
                            out_of_order=5, seq_gaps=6, silent_events=1, driver_errors=11)
    ls = codec.LoopStatus(t_s=10.0, time_slip_s=0.05, speed=10.0, cpu_load=0.02,
                          latency_max_s=0.003, steps=200, missed_samples=1, late=2,
                          out_of_order=3, overruns=0, log_bytes=2**33 + 5, log_errors=0,
                          log_files=2, tx_dropped=1)
    mav = codec.new_mav(None)
    msgs = [codec.filter_status_message(mav, fs), codec.sensor_status_message(mav, ss),
            codec.loop_status_message(mav, ls)]
    f2, s2, l2 = (codec.decode(m) for m in _wire(msgs))
    assert f2 == fs
    assert s2 == ss
    assert l2.log_bytes == 5  # wraps at 2^32, documented
    l2.log_bytes = ls.log_bytes
    assert l2.time_slip_s == pytest.approx(0.05) and l2.cpu_load == pytest.approx(0.02)
    l2.time_slip_s, l2.cpu_load, l2.latency_max_s = ls.time_slip_s, ls.cpu_load, ls.latency_max_s
    assert l2 == ls
    d = codec.to_dict(s2)
    assert d["kind"] == "sun" and d["health"] == "silent"


def test_counters_saturate_rather_than_wrap():
    fs = codec.FilterStatus(cmd_accepted=10**6)
    (m,) = _wire([codec.filter_status_message(codec.new_mav(None), fs)])
    assert m.cmd_accepted == 0xFFFF


@pytest.mark.parametrize("kind,value", [("reset", None), ("set_q_dy", 1e-3),
                                        ("force_mode", "eclipse"), ("force_mode", "auto")])
def test_command_round_trip(kind, value):
    (m,) = _wire([codec.command_message(codec.new_mav(None), kind, value, target_system=7)])
    cmd = codec.decode(m)
    assert cmd.kind == kind and cmd.src_system == 7 and not cmd.signed
    if kind == "set_q_dy":
        assert cmd.value == pytest.approx(1e-3)
    else:
        assert cmd.value == value


@pytest.mark.parametrize("kind,value", [("launch", None), ("set_q_dy", -1.0),
                                        ("set_q_dy", math.nan), ("force_mode", "night")])
def test_bad_command_is_refused_when_built(kind, value):
    with pytest.raises(ValueError):
        codec.command_message(codec.new_mav(None), kind, value)


def test_heartbeat_and_statustext():
    mav = codec.new_mav(None)
    hb, st_ = _wire([codec.heartbeat_message(mav, "eclipse", critical=True),
                     codec.statustext_message(mav, "mode sun -> eclipse " + "x" * 80)])
    assert hb.get_srcComponent() == 1
    assert hb.type == codec.mavlink.MAV_TYPE_SPACECRAFT_ORBITER
    assert hb.custom_mode == codec.mavlink.ADS_FILTER_MODE_ECLIPSE
    assert hb.system_status == codec.mavlink.MAV_STATE_CRITICAL
    assert st_.text.startswith("mode sun -> eclipse") and len(st_.text) == 50


@pytest.mark.parametrize("sun_valid", [True, False])
def test_vectors_round_trip(sun_valid):
    rng = np.random.default_rng(5)
    sun_B = rng.normal(size=3)
    sun_B /= np.linalg.norm(sun_B)
    v = codec.VectorsMsg(t_s=321.4, sun_B=sun_B if sun_valid else np.full(3, np.nan),
                         mag_B=rng.normal(size=3) * 3e-5, sun_I=np.array([0.0, 0.6, 0.8]),
                         mag_I=rng.normal(size=3) * 3e-5, sun_age_s=0.05 if sun_valid else 612.3,
                         mag_age_s=0.0, eclipse=not sun_valid, sun_rejected=sun_valid,
                         mag_rejected=False, sun_id=3, step=77)
    (m,) = _wire([codec.vectors_message(codec.new_mav(None), v)])
    assert m.get_type() == "ADS_VECTORS" and m.get_msgId() == 47005
    back = codec.decode(m)
    assert isinstance(back, codec.VectorsMsg)
    assert back.t_s == pytest.approx(321.4, abs=1e-6) and back.step == 77 and back.sun_id == 3
    assert (back.eclipse, back.sun_rejected, back.mag_rejected) == (not sun_valid, sun_valid, False)
    if sun_valid:
        np.testing.assert_allclose(back.sun_B, sun_B, rtol=1e-6)
    else:
        assert np.all(np.isnan(back.sun_B))
    # float32 on the wire: ~1e-7 relative, also for fields of 3e-5 T
    np.testing.assert_allclose(back.mag_B, v.mag_B, rtol=1e-6)
    np.testing.assert_allclose(back.mag_I, v.mag_I, rtol=1e-6)
    np.testing.assert_allclose(back.sun_I, v.sun_I, rtol=1e-6)
    assert back.sun_age_s == pytest.approx(v.sun_age_s, rel=1e-6) and back.mag_age_s == 0.0
    d = codec.to_dict(back)
    assert d["sun_id"] == 3 and len(d["mag_I"]) == 3


def test_default_vectors_record_is_all_nan_and_encodes():
    (m,) = _wire([codec.vectors_message(codec.new_mav(None), codec.VectorsMsg())])
    back = codec.decode(m)
    for a in (back.sun_B, back.mag_B, back.sun_I, back.mag_I):
        assert np.all(np.isnan(a))
    assert math.isnan(back.sun_age_s) and math.isnan(back.mag_age_s)


def test_standard_status_round_trips_in_the_common_fields():
    """SYS_STATUS and ESTIMATOR_STATUS: the fields as common.xml names them, the sun's ratio in
    the field the codec names, "not sent"/"not available" values per the standard."""
    R = codec.mavlink
    bits = codec.SYS_SENSOR_BITS
    parts = bits["gyro"] | bits["mag"] | bits["sun"] | bits["ahrs"]
    ss = codec.SysStatus(present=parts, enabled=parts, health=parts & ~bits["gyro"], load=0.2346,
                         drop_rate=0.0123, errors_comm=70000)
    es = codec.EstimatorStatus(t_s=12.5, flags=R.ESTIMATOR_ATTITUDE, mag_ratio=0.25, sun_ratio=3.5)
    mav = codec.new_mav(None)
    ws, we = _wire([codec.sys_status_message(mav, ss), codec.estimator_status_message(mav, es)])
    assert ws.onboard_control_sensors_health == parts & ~R.MAV_SYS_STATUS_SENSOR_3D_GYRO
    assert (ws.load, ws.drop_rate_comm, ws.errors_comm) == (235, 123, 0xFFFF)
    assert (ws.voltage_battery, ws.current_battery, ws.battery_remaining) == (0xFFFF, -1, -1)
    s2 = codec.decode(ws)
    assert s2.healthy("gyro") is False and s2.healthy("sun") is True
    assert s2.load == pytest.approx(0.235) and s2.drop_rate == pytest.approx(0.0123)
    assert we.time_usec == 12_500_000 and we.flags == R.ESTIMATOR_ATTITUDE
    assert we.mag_ratio == 0.25 and getattr(we, codec.SUN_RATIO_FIELD) == 3.5 == we.vel_ratio
    assert we.pos_horiz_ratio == we.pos_vert_ratio == we.hagl_ratio == we.tas_ratio == 0.0
    assert math.isnan(we.pos_horiz_accuracy) and math.isnan(we.pos_vert_accuracy)
    assert codec.decode(we) == es
    # not measured, out of range: 0 and the full scale, never an exception
    unknown = codec.SysStatus(load=math.nan, drop_rate=math.inf)
    (w,) = _wire([codec.sys_status_message(mav, unknown)])
    assert (w.load, w.drop_rate_comm) == (0, 0)
    (w,) = _wire([codec.sys_status_message(mav, codec.SysStatus(load=3.0))])
    assert w.load == 1000
    assert codec.SysStatus().healthy("sun") is None


def test_timesync_reply_mirrors_ts1_and_never_sends_tc1_zero():
    rx = codec.new_mav(None, sysid=255, compid=190)
    (req,) = _wire([rx.timesync_encode(0, 987654321)])
    (rep,) = _wire([codec.timesync_reply_message(codec.new_mav(None), req, 5_000)])
    assert (rep.tc1, rep.ts1) == (5_000, 987654321)
    (rep,) = _wire([codec.timesync_reply_message(codec.new_mav(None), req, 0)])
    assert rep.tc1 != 0      # tc1 = 0 would read as a request
