"""Filter kinds and the packing of a tuning into the core's parameter record.

A *kind* is a set of mode flags of the one core (:mod:`ads.filters.core`): which error-state
blocks run while the sun is usable and while it is not, and how the attitude is propagated.
The paper's four filters and this project's own variants are all kinds, not subclasses:

==================  ==========================================  ==================================
kind                sun usable                                  sun unusable (eclipse, blind zone)
==================  ==========================================  ==================================
``conventional``    6 states, gyro propagation, sun + mag       6 states, gyro, mag only (2.1)
``bias-aided``      as conventional                             + eq. (6): gyro minus an
                                                                uncorrected Euler rate, H = [0, I]
``dynamics``        9 states, attitude by the Euler rate,       9 states, H of (13) (2.2)
                    gyro through eq. (7), H of (12)
``hybrid``          conventional (6 states)                     dynamics-aided (9 states) (Fig. 1)
``fused``           9 states: attitude by the gyro, the Euler   as in the sun (the study's own
                    rate beside it, eq. (7) watching the bias   variant, docs/filters.md)
==================  ==========================================  ==================================

:func:`pack_params` turns a :class:`~ads.filters.tuning.FilterTuning`, a spacecraft and a kind
into the flat record :data:`ads.filters.layout.PARAMS`; every derived number (gates, the inverse
inertia) is computed here, so a changed tuning re-packed into a running filter changes what the
next step computes (nothing in the core caches a tuning value).
"""

from __future__ import annotations

import math

import numpy as np

from ads.config import SNUSAT1, SpacecraftSpec
from ads.filters.layout import PARAMS
from ads.filters.tuning import FilterTuning, chi2_quantile

__all__ = ["FILTER_KINDS", "pack_params", "check_kind", "uses_q_dy", "inertia_tensor"]

#: kind -> flags of PARAMS: rate-model states (dyn_in_*) and attitude by the gyro while they are
#: active (gyro_att_*), in the sun and without it; the eq.-(6) aid; a stuck axis sends the filter
#: to the dynamics; the mode named by the attitude's source
FILTER_KINDS: dict[str, dict[str, int]] = {
    "conventional": dict(dyn_in_sun=0, dyn_in_eclipse=0, bias_aid=0, gyro_att_sun=0,
                         gyro_att_eclipse=0, stuck_to_dynamics=0, mode_by_dynamics=0),
    "bias-aided": dict(dyn_in_sun=0, dyn_in_eclipse=0, bias_aid=1, gyro_att_sun=0,
                       gyro_att_eclipse=0, stuck_to_dynamics=0, mode_by_dynamics=0),
    "dynamics": dict(dyn_in_sun=1, dyn_in_eclipse=1, bias_aid=0, gyro_att_sun=0,
                     gyro_att_eclipse=0, stuck_to_dynamics=0, mode_by_dynamics=0),
    # Fig. 1; a stuck gyro axis also sends it to the dynamics mode (the model replaces the axis)
    "hybrid": dict(dyn_in_sun=0, dyn_in_eclipse=1, bias_aid=0, gyro_att_sun=0,
                   gyro_att_eclipse=0, stuck_to_dynamics=1, mode_by_dynamics=1),
    "fused": dict(dyn_in_sun=1, dyn_in_eclipse=1, bias_aid=0, gyro_att_sun=1,
                  gyro_att_eclipse=1, stuck_to_dynamics=0, mode_by_dynamics=0),
}


def check_kind(name: str) -> None:
    if name not in FILTER_KINDS:
        raise ValueError(f"unknown filter {name!r}; known: {', '.join(FILTER_KINDS)}")


def uses_q_dy(name: str) -> bool:
    """True for the kinds whose result depends on q_dy (the ones with a dynamics state)."""
    check_kind(name)
    k = FILTER_KINDS[name]
    return bool(k["dyn_in_sun"] or k["dyn_in_eclipse"])


def inertia_tensor(spacecraft: SpacecraftSpec) -> np.ndarray:
    """The (3, 3) inertia tensor, checked symmetric positive definite (kg m^2)."""
    J = np.asarray(spacecraft.J, dtype=float)
    if J.shape != (3, 3) or not np.all(np.isfinite(J)):
        raise ValueError(f"inertia tensor must be 3x3 and finite, got {J.tolist()}")
    if not np.allclose(J, J.T, rtol=0.0, atol=1e-12 * np.abs(J).max()):
        raise ValueError(f"inertia tensor must be symmetric, got {J.tolist()}")
    if np.linalg.eigvalsh(J).min() <= 0.0:
        raise ValueError(f"inertia tensor must be positive definite, got {J.tolist()}")
    return J


def pack_params(tuning: FilterTuning, kind: str, spacecraft: SpacecraftSpec = SNUSAT1,
                out=None) -> list:
    """The PARAMS record (a list of floats, or written into ``out`` in place)."""
    check_kind(kind)
    J = inertia_tensor(spacecraft)
    Jinv = np.linalg.inv(J)
    t = tuning
    v = [0.0] * PARAMS.size

    def put(name, value):
        sl = PARAMS.slice(name)
        vals = np.ravel(np.asarray(value, dtype=float)).tolist()
        if len(vals) != sl.stop - sl.start:
            raise ValueError(f"PARAMS.{name}: {len(vals)} values")
        v[sl] = vals

    put("J", J)
    put("Jinv", Jinv)
    put("arw2", t.gyro_arw_rad_sqrt_s ** 2)
    put("rrw2", t.gyro_rrw_rad_s_sqrt_s ** 2)
    put("r_gyro", t.gyro_dyn_sigma_rad_s ** 2)
    put("sun_sigma", t.sun_sigma_rad)
    put("mag_sigma_T", t.mag_sigma_T)
    consider = bool(t.consider_mag_bias) and t.mag_bias_sigma_T > 0.0
    put("q_dy", t.q_dy_rad2_s3)
    put("p0_att", t.p0_att_rad)
    put("p0_bias", t.p0_bias_rad_s)
    put("p0_domega", t.p0_domega_rad_s)
    put("gate1", chi2_quantile(t.gate_prob, 1))
    put("gate2", chi2_quantile(t.gate_prob, 2))
    put("gate3", chi2_quantile(t.gate_prob, 3))
    put("sun_timeout", t.sun_timeout_s)
    put("pair_window", t.pair_window_s)
    put("sun_mag_tol", t.sun_mag_angle_tol_rad)
    put("consistency_window", t.consistency_window_s)
    put("stuck_window", t.stuck_window_s)
    put("stuck_rate_sigma", t.stuck_rate_sigma_rad_s)
    put("diverge_consecutive", t.diverge_consecutive)
    put("sigma_att_limit", t.sigma_att_limit_rad)
    put("reinit_att_sigma", t.reinit_att_sigma_rad)
    put("max_substep", t.max_substep_s)
    put("iekf_threshold", t.iekf_threshold_rad)
    put("iekf_max_iter", t.iekf_max_iter)
    put("gyro_range", t.gyro_range_rad_s)
    put("mag_range_T", t.mag_range_T)
    put("max_gap", t.max_gap_s)
    put("max_time", t.max_time_s)
    flags = dict(FILTER_KINDS[kind])
    if kind == "hybrid" and (t.estimate_dipole or t.gyro_fdir):
        # the rate model runs in the sun too (the gyro propagating the attitude there), so that
        # the dipole is learnt and the gyro watched before the eclipse
        flags.update(dyn_in_sun=1, gyro_att_sun=1)
    has_model = flags["dyn_in_sun"] or flags["dyn_in_eclipse"]
    for flag, val in flags.items():
        put(flag, val)
    estimate_magb = bool(t.estimate_mag_bias) and t.mag_bias_sigma_T > 0.0
    consider = (consider or estimate_magb) and t.mag_bias_sigma_T > 0.0
    put("magb_sigma_T", t.mag_bias_sigma_T if consider else 0.0)
    put("consider_magb", 1.0 if consider and not estimate_magb else 0.0)
    put("magb_estimate", 1.0 if estimate_magb else 0.0)
    put("magb_rw2", t.mag_bias_rw_T_sqrt_s ** 2)
    put("dipole_estimate", 1.0 if (t.estimate_dipole and has_model) else 0.0)
    put("dipole_sigma", t.dipole_sigma_A_m2)
    put("dipole_rw2", t.dipole_rw_A_m2_sqrt_s ** 2)
    put("fdir", 1.0 if t.gyro_fdir else 0.0)
    put("fdir_spike", t.fdir_spike_sigma)
    put("fdir_cusum_h", t.fdir_cusum_h)
    put("fdir_cusum_k", t.fdir_cusum_k)
    put("fdir_relearn", t.fdir_relearn_s)
    put("gyro_timeout", t.gyro_timeout_s)
    if t.gyro_fdir:
        put("stuck_window", min(t.stuck_window_s, t.fdir_stuck_s))
    if not all(math.isfinite(x) for x in v):
        raise ValueError("filter parameters must be finite")
    if out is not None:
        for i, x in enumerate(v):
            out[i] = x
        return out
    return v
