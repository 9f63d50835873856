"""Filter tuning: one frozen dataclass derived from the sensor specs of :mod:`ads.config`.

Q_dy units (the paper gives none): **continuous power spectral density, rad^2/s^3 per axis**, of
the unmodelled angular acceleration ``J^-1 d_tau`` in eq. (11-5); ``||Q_dy||`` is its spectral
norm, i.e. ``q_dy`` itself since ``Q_dy = q_dy I``. The rate-error variance it adds per step is
``q_dy * dt``.

Default ``q_dy`` and why: the unmodelled acceleration is the disturbance torque over the smallest
moment, ``a = tau_d / I_min``. With ``tau_d = 5e-7 N m`` (Table 3's total) and
``I_min = 0.003 kg m^2``, ``a = 1.7e-4 rad/s^2``. A random walk of PSD ``q`` has a 1-sigma growth
``sqrt(q T)`` over ``T``; asking it to cover the deterministic drift ``a T`` of the rate over one
second (a few gyro samples, the horizon over which the gyro-minus-dynamics measurement checks the
model) gives ``q = a^2 * 1 s = 2.8e-8 rad^2/s^3``. It is a physical prior, not a value fitted to
the study's results; the sweep of docs/filters.md shows the sensitivity.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace

from ads.config import DEG, SNUSAT1, SensorSuite, SUITE_DEFAULT

TAU_D_NOMINAL_N_M = 5e-7                    # Table 3: total disturbance, N m
Q_DY_DEFAULT = (TAU_D_NOMINAL_N_M / SNUSAT1.J_min_kg_m2) ** 2 * 1.0   # rad^2/s^3, see docstring
# With the residual dipole in the model (estimate_dipole) Q_dy covers only what is left: Table 3's
# gravity-gradient, solar-pressure and aerodynamic torques, 1.1e-8 N m, give (1.1e-8 / 0.003)^2
# = 1.4e-11; 1e-10 adds a margin for the dipole estimate's own error and the field model.
# Measured flat between 1.4e-11 and 1e-10 (orbit scenario, 8 seeds, both gyro grades;
# docs/filters.md), while the paper's default 2.8e-8 throws the dipole states' gain away.
Q_DY_DIPOLE_DEFAULT = 1e-10


@dataclass(frozen=True)
class FilterTuning:
    """Everything a filter is tuned with. SI units; the unit is in each name.

    Noise
        ``gyro_arw_rad_sqrt_s``: gyro white-rate noise (ARW), rad/s^0.5 (propagation noise of the
        conventional filter). ``gyro_rrw_rad_s_sqrt_s``: bias random walk, rad/s^1.5.
        ``gyro_dyn_sigma_rad_s``: 1-sigma per axis of the gyro-minus-dynamics measurement (7)/(6),
        the white noise of one gyro sample (ARW * sqrt(rate)), rad/s.
        ``sun_sigma_rad``: 1-sigma of the sun unit vector per axis (R = sigma^2 I3).
        ``mag_sigma_T``: 1-sigma magnetometer error per axis, white noise and residual hard-iron
        bias combined (the bias is not a state: it is treated as noise), T; divided by |B| per
        sample it gives the direction sigma in rad.
        ``q_dy_rad2_s3``: PSD of ``J^-1 d_tau`` (module docstring).
    Magnetometer bias (Schmidt "consider" treatment, :mod:`ads.filters.equations`)
        ``consider_mag_bias``: carry the residual hard-iron bias as a consider block of the
        covariance (never estimated) instead of folding it into ``mag_sigma_T``.
        ``mag_bias_sigma_T``: its 1-sigma per axis, body frame, T (the prior ``P_bb``); 0 turns
        the consider block off even when ``consider_mag_bias`` is set. With the consider block,
        ``mag_sigma_T`` should be the white noise alone (:meth:`from_suite` does so); a combined
        value would count the bias twice (conservative, not wrong).
        Off in the library default (the paper's form); ``ads estimate``, ``ads fly`` and the
        study's flight configuration switch it on.
    Initial covariance
        ``p0_att_rad``, ``p0_bias_rad_s``, ``p0_domega_rad_s`` (1-sigma per axis; ``p0_domega``
        applies when the rate is given, not derived from the gyro).
    Robustness
        ``gate_prob``: chi-square gate probability of the innovation test (2 dof per unit vector,
        1-3 for the gyro-minus-dynamics rows).
        ``sun_timeout_s``: sun judged invalid after this long without a valid sun sample.
        ``pair_window_s``: sun and mag samples closer than this form a TRIAD pair.
        ``sun_mag_angle_tol_rad``: a valid-flagged sun vector whose angle to the magnetic field
        differs by more than this from the reference angle is rejected (attitude-independent).
        ``consistency_window_s``: the magnetometer sample used for that check may be this old
        (carried to the sun sample's time by the filter's attitude change).
        ``stuck_window_s``: an axis whose raw output is bit-identical this long while another
        axis moves is flagged stuck. ``stuck_rate_sigma_rad_s``: 1-sigma rate error assumed on a
        stuck axis when it must still be used (gyro-driven mode).
        ``diverge_consecutive``: this many vector measurements gated out in a row (no acceptance
        in between) declares divergence; ``sigma_att_limit_rad``: so does a 1-sigma attitude
        above this. ``reinit_att_sigma_rad``: the attitude sigma restored on divergence.
        ``max_substep_s``: the dynamics model is integrated in steps no longer than this.
        ``iekf_threshold_rad``: a vector update whose attitude correction exceeds this is
        iterated (relinearised, up to ``iekf_max_iter`` times; see ``AttitudeFilter``).
    Input ranges (a sample outside is refused and counted as invalid: it would be a broken
    reading, not a measurement)
        ``gyro_range_rad_s``: per-axis full scale of the gyro (default 2000 deg/s, the
        ADIS16460 class). ``mag_range_T``: largest field magnitude accepted, T (default
        sqrt(3) x 800 uT, the RM3100 class per-axis range on every axis).
        ``max_gap_s``: a gyro gap longer than this is not propagated across: the time is taken
        and the attitude re-initialised (covariance re-inflated, TRIAD from the next sun +
        magnetometer pair; the magnetometer alone is accepted meanwhile). 30 s: one stale gyro
        sample held for longer than that says less than the sensors will after the gap.
        ``max_time_s``: a sample time of larger magnitude is refused (mission time counts from
        boot or from the configured epoch; 1e10 s is 317 years).
    Beyond the paper (docs/filters.md: what each is for and where it helps)
        ``estimate_mag_bias``: the magnetometer's residual bias as estimated states while the
        sun is usable (observable then: the sun fixes the attitude and the body turns in the
        field), carried as consider states when it is not; prior ``mag_bias_sigma_T``, random
        walk ``mag_bias_rw_T_sqrt_s`` (T/sqrt(s)).
        ``estimate_dipole``: the residual magnetic dipole ``m_B`` (A m^2, body) as states of the
        dynamics model: the torque ``m_B x B_B`` (field model rotated into the body) enters
        Euler's equation and F; learnt from the gyro-minus-dynamics residual while the gyro is
        good (the hybrid then runs its rate model in the sun too, with the gyro propagating the
        attitude) and carried through the eclipse. Prior ``dipole_sigma_A_m2`` per axis,
        random walk ``dipole_rw_A_m2_sqrt_s``. The rest of the torque stays Q_dy.
        ``gyro_fdir``: gyro fault detection, isolation and recovery from the gyro-minus-dynamics
        residual (normalised by its predicted sigma) and the raw samples: an axis whose
        residual exceeds ``fdir_spike_sigma`` for one sample is a spike (the sample's axis is
        replaced by the model); a CUSUM of the residual beyond ``fdir_cusum_h`` (drift
        ``fdir_cusum_k``) is a bias jump (the axis' bias variance re-opened to cover the step, the
        axis used unscreened for ``fdir_relearn_s`` while eq. (7) learns the new bias); an axis
        bit-identical
        for ``fdir_stuck_s`` is stuck (replaced by the model until it moves). The hybrid runs
        its rate model in the sun too when this is on.
        ``gyro_timeout_s``: no usable gyro sample for this long: the gyro is lost; filters with a
        rate model then propagate on the dynamics alone at each vector sample (gyro-less mode).
        ``adaptive``: the white-noise levels of the sun sensor, the magnetometer and the gyro
        estimated online from the second differences of each sensor's samples (mean over the
        last ``adapt_window`` samples; until 20 are in, its 95 % upper confidence bound, and
        the bound before the first), each variance kept within ``[1/adapt_bound,
        adapt_bound]`` times the configured one; with ``estimate_mag_bias``, the gyro's rate
        random walk too, from the bias estimate's increments over 300-s intervals (same
        bounds). ``adapt_q_dy``: Q_dy too, driven by the
        eq.-(7) innovations to ``E[NIS] = dof`` (same bounds). docs/filters.md, "Adaptive
        noise", says what each does and measured.
    """

    gyro_arw_rad_sqrt_s: float
    gyro_rrw_rad_s_sqrt_s: float
    gyro_dyn_sigma_rad_s: float
    sun_sigma_rad: float
    mag_sigma_T: float
    q_dy_rad2_s3: float = Q_DY_DEFAULT
    consider_mag_bias: bool = False
    mag_bias_sigma_T: float = 0.0
    p0_att_rad: float = 5.0 * DEG
    p0_bias_rad_s: float = 0.05 * DEG
    p0_domega_rad_s: float = 0.5 * DEG
    gate_prob: float = 0.999
    sun_timeout_s: float = 2.0
    pair_window_s: float = 0.2
    sun_mag_angle_tol_rad: float = 3.0 * DEG
    consistency_window_s: float = 2.0
    stuck_window_s: float = 2.0
    stuck_rate_sigma_rad_s: float = 1.0 * DEG
    diverge_consecutive: int = 50
    sigma_att_limit_rad: float = 50.0 * DEG
    reinit_att_sigma_rad: float = 30.0 * DEG
    max_substep_s: float = 0.25
    iekf_threshold_rad: float = 1.0 * DEG
    iekf_max_iter: int = 6
    gyro_range_rad_s: float = 2000.0 * DEG
    mag_range_T: float = math.sqrt(3.0) * 800e-6
    max_gap_s: float = 30.0
    max_time_s: float = 1e10
    estimate_mag_bias: bool = False
    mag_bias_rw_T_sqrt_s: float = 1e-10
    estimate_dipole: bool = False
    dipole_sigma_A_m2: float = 1e-2
    dipole_rw_A_m2_sqrt_s: float = 1e-6
    gyro_fdir: bool = False
    fdir_spike_sigma: float = 6.0
    fdir_cusum_h: float = 12.0
    fdir_cusum_k: float = 1.0
    fdir_stuck_s: float = 0.4
    fdir_relearn_s: float = 2.0
    gyro_timeout_s: float = 0.5
    adaptive: bool = False
    adapt_window: int = 200
    adapt_bound: float = 100.0
    adapt_q_dy: bool = False

    def __post_init__(self):
        for name in ("gyro_arw_rad_sqrt_s", "gyro_dyn_sigma_rad_s", "sun_sigma_rad", "mag_sigma_T",
                     "p0_att_rad", "p0_bias_rad_s", "p0_domega_rad_s", "sun_timeout_s",
                     "max_substep_s", "reinit_att_sigma_rad", "gyro_range_rad_s", "mag_range_T",
                     "max_gap_s", "max_time_s", "sigma_att_limit_rad", "dipole_sigma_A_m2",
                     "fdir_spike_sigma", "fdir_cusum_h", "fdir_cusum_k", "fdir_stuck_s", "fdir_relearn_s",
                     "gyro_timeout_s", "stuck_window_s", "pair_window_s",
                     "iekf_threshold_rad"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"FilterTuning.{name} must be a positive finite number, got {v!r}")
        for name in ("gyro_rrw_rad_s_sqrt_s", "q_dy_rad2_s3", "mag_bias_sigma_T"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"FilterTuning.{name} must be finite and >= 0, got {v!r}")
        for name in ("sun_mag_angle_tol_rad", "consistency_window_s", "stuck_rate_sigma_rad_s",
                     "mag_bias_rw_T_sqrt_s", "dipole_rw_A_m2_sqrt_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"FilterTuning.{name} must be finite and >= 0, got {v!r}")
        if not 0.5 < self.gate_prob < 1.0:
            raise ValueError(f"FilterTuning.gate_prob must be in (0.5, 1), got {self.gate_prob!r}")
        if not (math.isfinite(self.adapt_bound) and self.adapt_bound >= 1.0):
            raise ValueError(f"FilterTuning.adapt_bound must be >= 1, got {self.adapt_bound!r}")
        for name in ("diverge_consecutive", "iekf_max_iter", "adapt_window"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"FilterTuning.{name} must be an integer >= 1, got {v!r}")

    @classmethod
    def from_suite(cls, suite: SensorSuite = SUITE_DEFAULT, q_dy: float | None = None,
                   consider_mag_bias: bool = False, **overrides) -> "FilterTuning":
        """Tuning matched to a sensor suite of :mod:`ads.config` (the grade the log was made with).

        ``q_dy``: PSD of ``J^-1 d_tau`` in rad^2/s^3 (None: :data:`Q_DY_DEFAULT`, or
        :data:`Q_DY_DIPOLE_DEFAULT` when ``estimate_dipole`` is among the overrides).
        ``consider_mag_bias``: the magnetometer's residual bias (``suite.mag.bias_sigma_T``) as a
        consider block, R of the white noise alone; off: bias and noise combined in R (treated as
        white, which makes the filter overconfident; docs/filters.md).
        """
        g = suite.gyro
        m = suite.mag
        consider = bool(consider_mag_bias) and m.bias_sigma_T > 0.0
        t = cls(
            gyro_arw_rad_sqrt_s=g.arw_rad_sqrt_s,
            gyro_rrw_rad_s_sqrt_s=g.rrw_rad_s_sqrt_s,
            gyro_dyn_sigma_rad_s=g.white_sigma_rad_s(),
            sun_sigma_rad=suite.sun.noise_rad,
            mag_sigma_T=m.noise_T if consider else math.hypot(m.noise_T, m.bias_sigma_T),
            consider_mag_bias=consider,
            mag_bias_sigma_T=m.bias_sigma_T,
            q_dy_rad2_s3=(float(q_dy) if q_dy is not None else
                          Q_DY_DIPOLE_DEFAULT if overrides.get("estimate_dipole") else Q_DY_DEFAULT),
            p0_bias_rad_s=max(g.bias_init_sigma_rad_s, 1e-6),
            gyro_range_rad_s=g.range_rad_s,
            mag_range_T=math.sqrt(3.0) * m.range_T,
        )
        return replace(t, **overrides) if overrides else t


@functools.lru_cache(maxsize=256)
def chi2_quantile(p: float, dof: int) -> float:
    """Quantile of the chi-square distribution (integer ``dof``), by bisection on its CDF.

    Pure Python (the flight side has no SciPy); accurate to 1e-10 in x. Cached: every tuning
    packed asks for the same three gates (a millisecond each).
    """
    def cdf(x: float) -> float:
        # Regularised lower incomplete gamma P(dof/2, x/2) by its series (converges for all x).
        a, z = 0.5 * dof, 0.5 * x
        if z <= 0.0:
            return 0.0
        term = 1.0 / a
        total = term
        n = 1
        while abs(term) > 1e-16 * abs(total) and n < 10000:
            term *= z / (a + n)
            total += term
            n += 1
        return math.exp(-z + a * math.log(z) - math.lgamma(a)) * total

    lo, hi = 0.0, 10.0 * dof + 100.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if cdf(mid) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-10:
            break
    return 0.5 * (lo + hi)
