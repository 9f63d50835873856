"""Disturbance torques: eq. (14)-(17) and Table 3 against hand computation; physical models."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ads.models import disturbance as d

# Hand computation (Table 2 parameters, R0 = 6728.137 km):
#   R0^3 = 6.728137e6^3 = 3.0456815e20 m^3
#   gg   = 3 * 3.99e14 / (2 * 3.0456815e20) * |0.008 - 0.003| * sin(4 deg)
#        = 1.9650775e-6 * 0.005 * 0.06975647 = 6.85384e-10 N m        (paper 6.46e-10)
#   sp   = 1358 / 3e8 * 0.068 * (1 + 0.6) * 1 * 0.005
#        = 4.526667e-6 * 0.068 * 1.6 * 0.005 = 2.46251e-9 N m         (paper 2.46e-9)
#   mag  = 1e-2 * 2 * 7.96e15 / 3.0456815e20 = 1e-2 * 5.227073e-5 = 5.22707e-7 N m (paper 4.93e-7)
#   aero = 0.5 * 2.8e-12 * 2.0 * 1e-2 * 7610^2 * 0.005
#        = 0.5 * 5.6e-14 * 5.79121e7 * 0.005 = 8.10769e-9 N m         (paper 1.62e-8 = without 1/2)
#   total = 6.85384e-10 + 2.46251e-9 + 5.22707e-7 + 8.10769e-9 = 5.33963e-7 N m
HAND = {
    "gravity_gradient": 6.85384e-10,
    "solar_pressure": 2.46251e-9,
    "magnetic": 5.22707e-7,
    "aerodynamic": 8.10769e-9,
    "total": 5.33963e-7,
}


def test_table3_matches_hand_computation_and_lists_the_paper_values():
    rows = {r["model"]: r for r in d.table3()}
    assert list(rows) == ["gravity_gradient", "solar_pressure", "magnetic", "aerodynamic", "total"]
    for model, value in HAND.items():
        assert rows[model]["computed_Nm"] == pytest.approx(value, rel=2e-5), model
        assert rows[model]["paper_Nm"] == d.PAPER_TABLE3[model]
        assert rows[model]["note"]
    # The paper's aero value is exactly eq. (17) without its 1/2.
    assert d.aerodynamic_eq17(half=False) == pytest.approx(1.62e-8, rel=2e-3)
    # The discrepancies are named in the notes.
    notes = " ".join(r["note"] for r in rows.values())
    for phrase in ("350 km", "2M/R0", "without", "cos(i) = 1", "7.68 km/s", "1.85e-4", "1.81e-4"):
        assert phrase in notes, phrase
    # Table 3's gg and magnetic values need R0 ~ 6860-6880 km.
    assert "R0 = 68" in rows["gravity_gradient"]["note"]
    assert "R0 = 68" in rows["magnetic"]["note"]


def test_table3_reproduced_with_the_radius_the_paper_must_have_used():
    p = d.DisturbanceParams(R0_m=6870e3)
    rows = {r["model"]: r for r in d.table3(p)}
    assert rows["gravity_gradient"]["computed_Nm"] == pytest.approx(6.46e-10, rel=0.01)
    assert rows["magnetic"]["computed_Nm"] == pytest.approx(4.93e-7, rel=0.01)


def test_physical_gravity_gradient_reduces_to_eq14():
    # z axis 2 deg from the position vector in the x-z plane: |tau| = 3mu/R^3 |Iz-Ix| sin t cos t
    th = math.radians(2.0)
    r_hat_B = np.array([math.sin(th), 0.0, math.cos(th)])
    J = np.array([0.003, 0.007, 0.008])
    p = d.DisturbanceParams(mu_m3_s2=3.986004418e14)
    tau = d.gravity_gradient_B(r_hat_B, p.R0_m, J)
    assert np.linalg.norm(tau) == pytest.approx(d.gravity_gradient_eq14(p), rel=1e-12)
    # r x J r with r = (s, 0, c): y-component = rz*Jx*rx - rx*Jz*rz = s c (Jx - Jz) < 0
    assert tau[1] < 0 and abs(tau[0]) < 1e-25 and abs(tau[2]) < 1e-25
    # no torque along a principal axis
    assert np.allclose(d.gravity_gradient_B(np.array([0, 0, 1.0]), 7e6, J), 0.0, atol=1e-30)


def test_physical_magnetic_aero_and_solar_directions():
    B = np.array([0.0, 0.0, 2 * 7.96e15 / 6728.137e3 ** 3])
    m = np.array([1e-2, 0.0, 0.0])
    tau = d.magnetic_B(m, B)
    assert np.linalg.norm(tau) == pytest.approx(d.magnetic_eq16(), rel=1e-12)
    assert tau[1] < 0  # x cross z = -y
    # drag along -v applied at +x offset: v along +y -> F along -y -> tau = x * (-y) = -z
    ta = d.aerodynamic_B(np.array([0.0, 1.0, 0.0]))
    assert ta[2] == pytest.approx(-d.aerodynamic_eq17(), rel=1e-12)
    ts = d.solar_pressure_B(np.array([0.0, 1.0, 0.0]), 1.0)
    assert ts[2] == pytest.approx(-d.solar_pressure_eq15(), rel=1e-12)
    assert np.all(d.solar_pressure_B(np.array([0.0, 1.0, 0.0]), 0.0) == 0.0)
    # broadcasting over a run axis
    v = np.tile([0.0, 1.0, 0.0], (5, 1))
    assert d.aerodynamic_B(v).shape == (5, 3)


def test_sinusoid_amplitude_frequency_phase():
    u = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    tau = d.sinusoid_B(1000.0, 5e-7, 1.85e-4, u, np.array([0.0, math.pi / 2]))
    assert tau[0, 2] == pytest.approx(5e-7 * math.sin(2 * math.pi * 0.185))
    assert tau[1, 0] == pytest.approx(5e-7 * math.cos(2 * math.pi * 0.185))
