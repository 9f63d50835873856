"""Disturbance torques: the paper's magnitude formulas (eq. 14-17, Table 3) and physical models.

Two layers:

1. :func:`table3` evaluates eq. (14)-(17) with the Table 2 parameters (:data:`TABLE2`) and sets
   each value beside the paper's Table 3, with the discrepancy explained in a ``note``.
2. State-dependent torques for the truth simulator (:func:`gravity_gradient_B`,
   :func:`magnetic_B`, :func:`aerodynamic_B`, :func:`solar_pressure_B`, :func:`physical_torque_B`)
   and the paper's section-4.1 sinusoid (:func:`sinusoid_B`).

Discrepancies between the paper's equations, tables and text (PAPER.md), stated not hidden
-----------------------------------------------------------------------------------------
* R0: Table 1 gives a = 6728.137 km, which is a 350 km altitude over R_E = 6378.137 km, not the
  380 km Table 1 also states (380 km would be a = 6758.137 km).
* Table 3's gravity-gradient (6.46e-10) and magnetic (4.93e-7) values correspond to R0 of about
  6860-6880 km (~500 km altitude), not 6728.137 km: with R0 = 6728.137 km eq. (14) gives
  6.85e-10 N m and eq. (16) 5.23e-7 N m.
* Eq. (16) is printed ``B = 2M/R0``; dimensionally it must be ``2M/R0^3`` (the polar dipole
  field), which is what Table 3's order of magnitude uses.
* Eq. (17) has the 1/2 of dynamic pressure, ``F = 1/2 rho Cd A V^2``, but Table 3's aero value
  (1.62e-8) equals ``rho Cd A V^2 (cp - cg)`` without it: with the 1/2 it is 8.11e-9 N m.
* Eq. (15) uses the incidence factor cos(i) with i = 0 (normal incidence, the worst case).
* Table 2's V = 7.61 km/s is not the circular speed at 380 km (7.68 km/s) nor at 350 km
  (7.70 km/s).
* Section 4.1's sinusoid frequency 1.85e-4 Hz (a 90.1 min period) is not the orbital frequency
  of 380 km (1.81e-4 Hz) nor of 6728.137 km (1.82e-4 Hz).

Physical models (for the simulator; every vector in the body frame, SI)
-----------------------------------------------------------------------
* Gravity gradient: ``tau = 3 mu / R^3 (r_B x J r_B)`` with ``r_B`` the unit position vector
  in the body and J the full inertia tensor (products of inertia allowed) (Markley & Crassidis, Fundamentals of Spacecraft Attitude Determination and
  Control, sec. 3.3.6).
* Residual dipole: ``tau = m_B x B_B`` with ``|m_B| = D`` (Table 2, 1e-2 A m^2).
* Aerodynamic drag: ``F = -1/2 rho Cd A V^2 v_hat_B`` applied at the centre of pressure,
  ``tau = r_cp x F`` with ``r_cp`` the cp - cg offset (Table 2, 5 mm) along body +x (the long
  axis). Constant frontal area A (Table 2), atmosphere at rest in ECI (co-rotation, ~0.5 km/s,
  neglected), constant density (Table 2).
* Solar radiation pressure: ``F = -(Fs/c) As (1 + q) s_hat_B`` when lit (scaled by the lit
  fraction in penumbra), same offset: the paper's normal-incidence (cos i = 1) worst case.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ads.config import MU_EARTH

__all__ = [
    "DisturbanceParams",
    "TABLE2",
    "PAPER_TABLE3",
    "gravity_gradient_eq14",
    "solar_pressure_eq15",
    "magnetic_eq16",
    "aerodynamic_eq17",
    "table3",
    "gravity_gradient_B",
    "magnetic_B",
    "aerodynamic_B",
    "solar_pressure_B",
    "physical_torque_B",
    "drag_force",
    "srp_force",
    "surface_torque_B",
    "sinusoid_B",
]


@dataclass(frozen=True)
class DisturbanceParams:
    """Table 2 of the paper (SI). ``R0_m`` is Table 1's semi-major axis."""

    mu_m3_s2: float = 3.99e14
    R0_m: float = 6728.137e3
    Ix_kg_m2: float = 0.003
    Iz_kg_m2: float = 0.008
    theta_rad: float = math.radians(2.0)     # departure of the z axis from nadir
    Fs_W_m2: float = 1358.0
    c_m_s: float = 3e8
    As_m2: float = 0.068
    cp_cg_m: float = 0.005
    q_reflect: float = 0.6
    incidence_rad: float = 0.0               # cos(i) = 1: normal incidence (paper)
    D_A_m2: float = 1e-2                     # residual dipole
    M_T_m3: float = 7.96e15                  # Earth dipole strength
    rho_kg_m3: float = 2.8e-12
    Cd: float = 2.0
    V_m_s: float = 7.61e3
    A_m2: float = 1e-2


TABLE2 = DisturbanceParams()

# The paper's Table 3 (N m).
PAPER_TABLE3 = {
    "gravity_gradient": 6.46e-10,
    "solar_pressure": 2.46e-9,
    "magnetic": 4.93e-7,
    "aerodynamic": 1.62e-8,
    "total": 5e-7,
}


def gravity_gradient_eq14(p: DisturbanceParams = TABLE2) -> float:
    """Eq. (14): ``3 mu / (2 R0^3) |Iz - Ix| sin(2 theta)`` (N m)."""
    return 3.0 * p.mu_m3_s2 / (2.0 * p.R0_m ** 3) * abs(p.Iz_kg_m2 - p.Ix_kg_m2) * math.sin(2 * p.theta_rad)


def solar_pressure_eq15(p: DisturbanceParams = TABLE2) -> float:
    """Eq. (15): ``Fs/c As (1 + q) cos(i) (cp - cg)`` (N m)."""
    return p.Fs_W_m2 / p.c_m_s * p.As_m2 * (1 + p.q_reflect) * math.cos(p.incidence_rad) * p.cp_cg_m


def magnetic_eq16(p: DisturbanceParams = TABLE2) -> float:
    """Eq. (16) with the ``R0^3`` restored: ``D 2 M / R0^3`` (N m)."""
    return p.D_A_m2 * 2.0 * p.M_T_m3 / p.R0_m ** 3


def aerodynamic_eq17(p: DisturbanceParams = TABLE2, half: bool = True) -> float:
    """Eq. (17): ``1/2 rho Cd A V^2 (cp - cg)`` (N m); ``half=False`` reproduces Table 3."""
    k = 0.5 if half else 1.0
    return k * p.rho_kg_m3 * p.Cd * p.A_m2 * p.V_m_s ** 2 * p.cp_cg_m


def table3(p: DisturbanceParams = TABLE2) -> list[dict]:
    """Table 3 recomputed from Table 2 beside the paper's values.

    Returns a list of rows ``{"model", "computed_Nm", "paper_Nm", "ratio", "note"}`` for
    gravity_gradient, solar_pressure, magnetic, aerodynamic and total (the sum of the
    computed magnitudes, an upper bound since the torques need not be parallel). The notes
    state the discrepancies of the paper (module docstring): R0 = 6728.137 km is 350 km, not
    380 km, altitude; Table 3's gg and magnetic values need R0 ~ 6860-6880 km; eq. (16)'s
    ``2M/R0`` must be ``2M/R0^3``; Table 3's aero value lacks eq. (17)'s 1/2; eq. (15) takes
    cos(i) = 1; Table 2's V = 7.61 km/s is not the circular 7.68 km/s (380 km); the sinusoid's
    1.85e-4 Hz is not the orbital 1.81e-4 Hz (380 km) / 1.82e-4 Hz (6728.137 km).
    """
    R0_km = p.R0_m / 1e3
    r_match = (3 * p.mu_m3_s2 / 2 * abs(p.Iz_kg_m2 - p.Ix_kg_m2) * math.sin(2 * p.theta_rad)
               / PAPER_TABLE3["gravity_gradient"]) ** (1 / 3) / 1e3
    r_match_m = (2 * p.M_T_m3 * p.D_A_m2 / PAPER_TABLE3["magnetic"]) ** (1 / 3) / 1e3
    rows = [
        ("gravity_gradient", gravity_gradient_eq14(p),
         f"eq. (14) with R0 = {R0_km:.3f} km (Table 1; that is 350 km altitude, not the 380 km "
         f"Table 1 states). The paper's value needs R0 = {r_match:.0f} km (~500 km altitude)."),
        ("solar_pressure", solar_pressure_eq15(p),
         "eq. (15) with cos(i) = 1 (normal incidence, worst case), as the paper; agrees."),
        ("magnetic", magnetic_eq16(p),
         f"eq. (16) printed B = 2M/R0 (a typo); B = 2M/R0^3 = "
         f"{2 * p.M_T_m3 / p.R0_m ** 3 * 1e6:.2f} uT at R0 = {R0_km:.3f} km. The paper's value "
         f"needs R0 = {r_match_m:.0f} km."),
        ("aerodynamic", aerodynamic_eq17(p),
         f"eq. (17) with its 1/2: the paper's Table 3 value equals rho Cd A V^2 (cp - cg) without "
         f"the 1/2 ({aerodynamic_eq17(p, half=False):.3g} N m). V = 7.61 km/s is Table 2's; the "
         f"circular speed is 7.68 km/s at 380 km, 7.70 km/s at 350 km."),
    ]
    total = sum(v for _, v, _ in rows)
    rows.append(("total", total,
                 "sum of magnitudes (upper bound); the paper says 'about 5e-7', dominated by the "
                 "magnetic torque, which section 4.1 models as a sinusoid at 1.85e-4 Hz (a "
                 "90.1 min period; the orbital frequency is 1.82e-4 Hz at 6728.137 km and "
                 "1.81e-4 Hz at 380 km)."))
    return [
        {"model": m, "computed_Nm": v, "paper_Nm": PAPER_TABLE3[m],
         "ratio": v / PAPER_TABLE3[m], "note": note}
        for m, v, note in rows
    ]


# --- physical, state-dependent models (body frame) -------------------------------------------
def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a x b`` over the last axis with broadcasting; 10x cheaper than np.cross on small arrays."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def gravity_gradient_B(r_hat_B: np.ndarray, R_m, J_kg_m2: np.ndarray,
                       mu: float = MU_EARTH) -> np.ndarray:
    """``3 mu / R^3 (r_hat_B x J r_hat_B)`` (N m); ``r_hat_B`` (..., 3) unit; ``J_kg_m2`` the
    principal moments (3,) or the full (3, 3) tensor in body axes (products of inertia)."""
    J = np.asarray(J_kg_m2, dtype=float)
    Jr = r_hat_B * J if J.shape == (3,) else np.einsum("ij,...j->...i", J, r_hat_B)
    return (3.0 * mu / np.asarray(R_m, dtype=float) ** 3)[..., None] * _cross(r_hat_B, Jr)


def magnetic_B(m_B: np.ndarray, B_B: np.ndarray) -> np.ndarray:
    """Residual dipole torque ``m_B x B_B`` (N m); ``m_B`` in A m^2, ``B_B`` in T."""
    return _cross(m_B, B_B)


def drag_force(v_hat: np.ndarray, p: DisturbanceParams = TABLE2, speed_m_s=None) -> np.ndarray:
    """``-1/2 rho Cd A V^2 v_hat`` (N), in the frame ``v_hat`` is given in; ``(..., 3)``."""
    V = p.V_m_s if speed_m_s is None else np.asarray(speed_m_s, dtype=float)[..., None]
    return -0.5 * p.rho_kg_m3 * p.Cd * p.A_m2 * V ** 2 * np.asarray(v_hat, dtype=float)


def srp_force(s_hat: np.ndarray, lit, p: DisturbanceParams = TABLE2) -> np.ndarray:
    """``-(Fs/c) As (1+q) s_hat * lit`` (N, normal incidence), in the frame of ``s_hat``."""
    k = -(p.Fs_W_m2 / p.c_m_s) * p.As_m2 * (1 + p.q_reflect)
    return k * np.asarray(s_hat, dtype=float) * np.asarray(lit, dtype=float)[..., None]


def surface_torque_B(F_B: np.ndarray, p: DisturbanceParams = TABLE2,
                     r_cp_B: np.ndarray | None = None) -> np.ndarray:
    """``r_cp x F_B`` (N m): a force at the centre of pressure, cp-cg along body +x by default."""
    r_cp = np.array([p.cp_cg_m, 0.0, 0.0]) if r_cp_B is None else r_cp_B
    return _cross(r_cp, F_B)


def aerodynamic_B(v_hat_B: np.ndarray, p: DisturbanceParams = TABLE2, speed_m_s=None,
                  r_cp_B: np.ndarray | None = None) -> np.ndarray:
    """Drag torque ``r_cp x (-1/2 rho Cd A V^2 v_hat_B)`` (N m); ``r_cp`` default cp-cg along +x."""
    return surface_torque_B(drag_force(v_hat_B, p, speed_m_s), p, r_cp_B)


def solar_pressure_B(s_hat_B: np.ndarray, lit, p: DisturbanceParams = TABLE2,
                     r_cp_B: np.ndarray | None = None) -> np.ndarray:
    """SRP torque ``r_cp x (-(Fs/c) As (1+q) s_hat_B) * lit`` (N m); ``lit`` 0..1."""
    return surface_torque_B(srp_force(s_hat_B, lit, p), p, r_cp_B)


def physical_torque_B(r_hat_B, R_m, v_hat_B, speed_m_s, s_hat_B, lit, B_B, m_B, J_kg_m2,
                      p: DisturbanceParams = TABLE2) -> np.ndarray:
    """Sum of the four physical disturbance torques (N m, body), broadcasting over (...);
    ``J_kg_m2`` (3,) principal moments or (3, 3) tensor."""
    return (gravity_gradient_B(r_hat_B, R_m, J_kg_m2)
            + magnetic_B(m_B, B_B)
            + aerodynamic_B(v_hat_B, p, speed_m_s)
            + solar_pressure_B(s_hat_B, lit, p))


def sinusoid_B(t_s, amplitude_Nm: float, freq_hz: float, u_B: np.ndarray, phase_rad) -> np.ndarray:
    """Section 4.1's magnetic disturbance: ``tau u_B sin(2 pi f t + phase)`` (N m, body).

    ``u_B`` (..., 3) unit direction fixed in the body, ``phase_rad`` (...) per run; ``t_s``
    scalar. Broadcasts over a leading run axis.
    """
    s = np.sin(2.0 * math.pi * freq_hz * t_s + np.asarray(phase_rad, dtype=float))
    return amplitude_Nm * np.asarray(u_B) * s[..., None]
