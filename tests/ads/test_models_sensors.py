"""Sensor models: noise statistics, chunk invariance, fields of view and blind zones."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ads.config import GYRO_DEFAULT, MAG_DEFAULT, SUN_DEFAULT
from ads.models.sensors import GyroModel, MagModel, SunHeads, combine_sun_heads
from ads.rotations import random_quat, rotate_inverse

DEG = math.pi / 180


def test_gyro_white_noise_and_bias_random_walk_statistics():
    g = GyroModel(GYRO_DEFAULT, 10.0)
    rng = np.random.default_rng(1)
    K, N = 2000, 400
    z = np.stack([g.draw(rng, K) for _ in range(N)])
    omega = np.zeros((N, K, 3))
    gyro, bias, nxt = g.measure(omega, np.zeros((N, 3)), z)
    white = gyro - bias
    assert white.std() == pytest.approx(GYRO_DEFAULT.arw_rad_sqrt_s * math.sqrt(10.0), rel=0.02)
    # bias random walk: var(b_K) = K_rrw^2 * K * dt
    expect = GYRO_DEFAULT.rrw_rad_s_sqrt_s * math.sqrt(K * 0.1)
    assert nxt.std() == pytest.approx(expect, rel=0.08)
    assert np.all(bias[:, 0] == 0.0)


def test_gyro_draws_are_chunk_invariant_and_clipped():
    g = GyroModel(GYRO_DEFAULT, 20.0)
    a = g.draw(np.random.default_rng(5), 300)
    r = np.random.default_rng(5)
    b = np.concatenate([g.draw(r, 120), g.draw(r, 180)])
    np.testing.assert_array_equal(a, b)
    w = np.full((300, 3), 0.1)
    b0 = np.array([1e-3, -2e-3, 5e-4])
    g1, bias1, n1 = g.measure(w, b0, a)
    g2a, bias2a, n2a = g.measure(w[:120], b0, a[:120])
    g2b, bias2b, n2b = g.measure(w[120:], n2a, a[120:])
    np.testing.assert_array_equal(g1, np.concatenate([g2a, g2b]))   # bit for bit
    np.testing.assert_array_equal(n1, n2b)
    big, _, _ = g.measure(np.full((1, 3), 100.0), b0, a[:1])
    assert np.all(big == GYRO_DEFAULT.range_rad_s)


def test_magnetometer_frame_bias_and_noise():
    m = MagModel(MAG_DEFAULT)
    rng = np.random.default_rng(2)
    q = random_quat(rng)
    B_I = np.array([2e-5, -1e-5, 3e-5])
    bias = m.hard_iron(rng)
    z = m.draw(rng, 5000)
    out = m.measure(np.tile(B_I, (5000, 1)), np.tile(q, (5000, 1)), bias, z)
    resid = out - rotate_inverse(q, B_I) - bias
    assert resid.std() == pytest.approx(MAG_DEFAULT.noise_T, rel=0.03)
    assert abs(resid.mean()) < 3e-9


def test_sun_heads_field_of_view_blind_zone_and_eclipse():
    heads = SunHeads(SUN_DEFAULT)          # five faces, no -X head, 60 deg half angle
    assert heads.n_heads == 5
    q = np.array([1.0, 0, 0, 0])
    # directions at a given angle from -X (in the x-y plane)
    def seen(angle_from_minus_x_deg, lit=True):
        a = math.radians(angle_from_minus_x_deg)
        s = np.array([[-math.cos(a), math.sin(a), 0.0]])
        h, v = heads.measure(s, q[None], np.array([lit]), np.zeros((1, 5, 3)))
        return v[0], h[0]
    v, _ = seen(0.0)
    assert not v.any()                      # -X: blind
    v, _ = seen(29.0)
    assert not v.any()                      # inside the 30 deg blind cone
    v, h = seen(31.0)
    assert v.tolist() == [False, True, False, False, False]   # +Y head only (59 deg off it)
    v, _ = seen(120.0, lit=False)
    assert not v.any()                      # eclipse: nothing
    # noise: angular error about noise_rad * sqrt(2) rms, unit output
    rng = np.random.default_rng(3)
    s = np.tile([[0.3, 0.2, 0.93]], (4000, 1))
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    h, v = heads.measure(s, np.tile(q, (4000, 1)), np.ones(4000, bool), heads.draw(rng, 4000))
    hz = h[:, 3]                             # +Z head
    assert v[:, 3].all()
    ang = np.arccos(np.clip(np.sum(hz * s, 1), -1, 1))
    assert np.sqrt(np.mean(ang ** 2)) == pytest.approx(SUN_DEFAULT.noise_rad * math.sqrt(2), rel=0.05)
    assert np.allclose(np.linalg.norm(hz, axis=1), 1.0)


def test_blind_zone_fraction_of_the_sky():
    heads = SunHeads(SUN_DEFAULT)
    rng = np.random.default_rng(4)
    d = rng.normal(size=(200_000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    blind = ~heads.visible(d).any(axis=1)
    # Independent: a direction at angle a from -X and azimuth phi is seen by a side head iff
    # sin(a) max(|cos phi|, |sin phi|) >= cos 60 = 1/2, so the blind fraction is
    # 1/(4 pi) * integral over phi of (1 - sqrt(1 - 1/(4 m(phi)^2))): between the 30 deg
    # inscribed cone (6.7 %) and the 45 deg circumscribed one (14.6 %).
    phi = (np.arange(200_000) + 0.5) * (2 * np.pi / 200_000)     # midpoint rule
    m = np.maximum(np.abs(np.cos(phi)), np.abs(np.sin(phi)))
    expect = np.mean(1 - np.sqrt(1 - 1 / (4 * m * m))) * 2 * np.pi / (4 * np.pi)
    assert 0.067 < expect < 0.146
    assert blind.mean() == pytest.approx(expect, abs=0.002)


def test_combine_sun_heads():
    h = np.full((3, 5, 3), np.nan)
    h[0, 1] = [0, 1, 0]
    h[0, 3] = [0, 0, 1]
    h[1, 2] = [1, 0, 0]
    out = combine_sun_heads(h)
    np.testing.assert_allclose(out[0], [0, 1 / math.sqrt(2), 1 / math.sqrt(2)])
    np.testing.assert_allclose(out[1], [1, 0, 0])
    assert np.isnan(out[2]).all()
    valid = np.zeros((3, 5), bool)
    valid[0, 1] = True
    np.testing.assert_allclose(combine_sun_heads(h, valid)[0], [0, 1, 0])
