"""Environment models against independent references (provenance in each test)."""

from __future__ import annotations

import datetime as dt
import math

import numpy as np
import pytest

from ads.config import ORBIT_TABLE1, OrbitSpec
from ads.models import environment as env

UTC = dt.timezone.utc
DEG = math.pi / 180


def test_gmst_vallado_example_3_5():
    # Vallado, Fundamentals of Astrodynamics and Applications, Example 3-5:
    # 1992 Aug 20 12:14 UT1 -> GMST = 152.578787810 deg.
    g = env.gmst_rad(dt.datetime(1992, 8, 20, 12, 14, tzinfo=UTC))
    assert math.degrees(float(g)) == pytest.approx(152.578787810, abs=1e-6)


def test_sun_meeus_example_25a_within_almanac_accuracy():
    # Meeus, Astronomical Algorithms (2nd ed.), Example 25.a: 1992 Oct 13.0 TD,
    # apparent RA 13h13m31.4s = 198.38083 deg, Dec -7.78507 deg, R = 0.99766 AU.
    s = env.sun_position(dt.datetime(1992, 10, 13, tzinfo=UTC))
    r = np.linalg.norm(s)
    ra = math.degrees(math.atan2(s[1], s[0])) % 360
    dec = math.degrees(math.asin(s[2] / r))
    assert ra == pytest.approx(198.38083, abs=0.01)   # the almanac's stated 0.01 deg
    assert dec == pytest.approx(-7.78507, abs=0.01)
    assert r / env.AU_M == pytest.approx(0.99766, abs=2e-4)
    u = env.sun_direction(dt.datetime(1992, 10, 13, tzinfo=UTC), np.array([0.0, 86400.0]))
    assert u.shape == (2, 3) and np.allclose(np.linalg.norm(u, axis=1), 1.0)
    # about 0.9856 deg a day along the ecliptic
    assert math.degrees(math.acos(u[0] @ u[1])) == pytest.approx(0.99, abs=0.03)


def test_sgp4_vallado_verification_vector():
    # Vallado et al., "Revisiting Spacetrack Report #3" (AIAA 2006-6753), SGP4-VER.TLE satellite
    # 00005: TEME r, v at tsince = 0 and 360 min.
    l1 = "1 00005U 58002B   00179.78495062  .00000023  00000-0  28098-4 0  4753"
    l2 = "2 00005  34.2682 348.7242 1859667 331.7664  19.3264 10.82419157413667"
    epoch = dt.datetime(2000, 1, 1, tzinfo=UTC) + dt.timedelta(days=179.78495062 - 1)
    orb = env.TLEOrbit(l1, l2, epoch)
    r, v = orb.rv(np.array([0.0, 360 * 60.0]))
    np.testing.assert_allclose(r[0] / 1e3, [7022.46529266, -1400.08296755, 0.03995155], atol=1e-3)
    np.testing.assert_allclose(v[0] / 1e3, [1.893841015, 6.405893759, 4.534807250], atol=1e-6)
    np.testing.assert_allclose(r[1] / 1e3, [-7154.03120202, -3783.17682504, -3536.19412294], atol=1e-3)
    np.testing.assert_allclose(v[1] / 1e3, [4.741887409, -4.151817765, -2.093935425], atol=1e-6)
    r0, _ = orb.rv(0.0)
    assert r0.shape == (3,)
    with pytest.raises(ValueError):
        env.TLEOrbit("1 garbage", "2 garbage", epoch)


def _geodetic_to_ecef(lat_deg, lon_deg, h_m):
    a, e2 = 6378137.0, 0.00669437999014
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    n = a / math.sqrt(1 - e2 * math.sin(lat) ** 2)
    r = np.array([(n + h_m) * math.cos(lat) * math.cos(lon), (n + h_m) * math.cos(lat) * math.sin(lon),
                  (n * (1 - e2) + h_m) * math.sin(lat)])
    north = np.array([-math.sin(lat) * math.cos(lon), -math.sin(lat) * math.sin(lon), math.cos(lat)])
    east = np.array([-math.sin(lon), math.cos(lon), 0.0])
    up = np.array([math.cos(lat) * math.cos(lon), math.cos(lat) * math.sin(lon), math.sin(lat)])
    return r, north, east, up


@pytest.mark.parametrize("lat, lon, ned_nT", [
    (80.0, 10.0, (6526.1, 725.8, 54641.9)),
    (80.0, 100.0, (1707.5, 1167.5, 58517.5)),
])
def test_igrf_against_noaa_calculator(lat, lon, ned_nT):
    # NOAA NCEI magnetic field calculator (IGRF, 2020-01-01, 5 km above WGS-84), as shipped in
    # ppigrf's test data (test/data/2020-01-01/b_{n,e,z}.csv). Our path is independent of
    # ppigrf's geodetic one: ECEF -> geocentric spherical -> igrf_gc -> ECEF -> local NED.
    r, north, east, up = _geodetic_to_ecef(lat, lon, 5e3)
    B = env.igrf_field_ecef(r, dt.datetime(2020, 1, 1))[0]
    got = np.array([B @ north, B @ east, -(B @ up)]) * 1e9
    # IGRF-14's definitive 2020 coefficients differ from the calculator's IGRF-13 by a few nT.
    np.testing.assert_allclose(got, ned_nT, atol=5.0)


def test_igrf_degree_one_is_the_tilted_dipole_in_eci():
    # Hand-checkable limit: IGRF truncated at degree 1 is the centred tilted dipole of g10, g11,
    # h11; at 2025.0 both use the same coefficients. Checks the frame rotations and the dipole.
    epoch = dt.datetime(2025, 1, 1, tzinfo=UTC)
    orb = env.KeplerOrbit(ORBIT_TABLE1)
    t = np.linspace(0, 5000, 7)
    r, _ = orb.rv(t)
    gm = env.gmst_rad(epoch, t)
    b1 = env.ecef_to_eci(env.igrf_field_ecef(env.eci_to_ecef(r, gm), epoch, max_degree=1), gm)
    b2 = env.tilted_dipole_field(r, epoch, t)
    np.testing.assert_allclose(b1, b2, atol=1e-12)   # 1 pT
    # and the full IGRF differs from it by the non-dipole field: microtesla, not more
    b13 = env.igrf_field(r, epoch, t)
    dif = np.linalg.norm(b13 - b2, axis=1)
    assert 1e-7 < dif.max() < 2e-5


def test_aligned_dipole_equator_and_pole():
    M = env.M_EARTH_DIPOLE_T_M3
    R = 6728.137e3
    b_eq = env.dipole_field(np.array([R, 0, 0]))
    b_np = env.dipole_field(np.array([0, 0, R]))
    np.testing.assert_allclose(b_eq, [0, 0, M / R ** 3], rtol=1e-12)      # northward at equator
    np.testing.assert_allclose(b_np, [0, 0, -2 * M / R ** 3], rtol=1e-12)  # downward at N pole


def test_kepler_orbit_circular_and_eccentric():
    orb = env.KeplerOrbit(ORBIT_TABLE1)
    t = np.linspace(0, orb.period_s, 50)
    r, v = orb.rv(t)
    assert np.allclose(np.linalg.norm(r, axis=1), ORBIT_TABLE1.a_m, rtol=1e-12)
    assert np.allclose(np.linalg.norm(v, axis=1), math.sqrt(3.986004418e14 / ORBIT_TABLE1.a_m), rtol=1e-12)
    np.testing.assert_allclose(r[-1], r[0], atol=1e-3)
    h = np.cross(r, v)
    assert np.allclose(h[:, 2] / np.linalg.norm(h, axis=1), math.cos(98.6 * DEG))
    assert orb.period_s == pytest.approx(5492.3, abs=0.1)
    ecc = env.KeplerOrbit(OrbitSpec(a_m=7000e3, e=0.1, inc_rad=0.3, raan_rad=0.2, argp_rad=1.0, nu0_rad=0.5))
    r, v = ecc.rv(np.linspace(0, 6000, 40))
    energy = 0.5 * np.sum(v * v, 1) - 3.986004418e14 / np.linalg.norm(r, axis=1)
    np.testing.assert_allclose(energy, -3.986004418e14 / (2 * 7000e3), rtol=1e-10)
    # numerical derivative of r equals v
    r1, v1 = ecc.rv(100.0)
    r2, _ = ecc.rv(100.001)
    r0, _ = ecc.rv(99.999)
    np.testing.assert_allclose((r2 - r0) / 0.002, v1, rtol=1e-6)


def test_eclipse_fraction_of_table1_orbit_and_penumbra():
    e = env.Environment(dt.datetime(2025, 3, 20, 12, tzinfo=UTC), ORBIT_TABLE1, field="dipole")
    t = np.arange(0.0, e.orbit.period_s, 1.0)
    s = e.at(t)
    frac = s.eclipse.mean()
    # Beta ~ 0 (equinox, RAAN 0): shadow half-angle asin(R_E/a) = 71.5 deg -> 39.7 % cylindrical.
    assert 0.35 < frac < 0.41
    cyl = env.eclipse_cylindrical(s.r_I, s.sun_I)
    assert abs(cyl.mean() - frac) < 0.005
    penumbra = (s.lit > 0) & (s.lit < 1)
    assert 5 <= penumbra.sum() <= 40          # two penumbra passages of a few seconds each
    assert s.lit.min() == 0.0 and s.lit.max() == 1.0


def test_environment_shapes_and_onboard_reference():
    epoch = dt.datetime(2025, 3, 20, 12, tzinfo=UTC)
    for field in env.FIELD_MODELS:
        ref = env.OnboardReference(epoch, ORBIT_TABLE1, field=field)
        s1, m1, e1 = ref.at(1234.5)
        assert s1.shape == (3,) and m1.shape == (3,) and isinstance(e1, bool)
        s, m, e = ref.at(np.array([0.0, 1234.5, 2000.0]))
        assert s.shape == (3, 3) and m.shape == (3, 3) and e.shape == (3,)
        np.testing.assert_allclose(s[1], s1)
        np.testing.assert_allclose(m[1], m1, rtol=1e-12)
        assert 1.5e-5 < np.linalg.norm(m1) < 6e-5
    # the 1 s IGRF grid against direct evaluation: < 0.1 nT
    ref = env.OnboardReference(epoch, ORBIT_TABLE1, field="igrf")
    t = np.array([0.3, 17.77, 901.5, 3600.25])
    r, _ = ref.env.orbit.rv(t)
    direct = env.igrf_field(r, epoch, t)
    assert np.abs(ref.at(t)[1] - direct).max() < 1e-10
    # rebuilt from a log header
    meta = {"epoch": "2025-03-20T12:00:00.000000Z", "orbit": env.format_orbit(ORBIT_TABLE1),
            "field": "tilted-dipole"}
    r2 = env.OnboardReference.from_meta(meta)
    ref_td = env.OnboardReference(epoch, ORBIT_TABLE1, field="tilted-dipole")
    np.testing.assert_allclose(r2.at(t)[1], ref_td.at(t)[1], rtol=1e-12)
    with pytest.raises(ValueError, match="unknown field model"):
        env.Environment(epoch, field="wmm")
