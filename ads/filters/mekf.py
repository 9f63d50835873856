"""The four sample-driven attitude filters (paper 2.1, eq. 6, 2.2 and Fig. 1).

All four share one engine, :class:`AttitudeFilter`, which holds the nominal state (``q_ib``, gyro
bias, and for the dynamics mode the Euler-propagated rate ``omega_dy``), the error-state
covariance in a preallocated 9x9 array (the first 6 rows/columns are used in the gyro-driven
mode), the counters, and the robustness logic. The subclasses differ only in which mode they run
when the sun is valid or not:

========================  ====================================  =============================
filter                    sun valid                             sun invalid (eclipse/blind)
========================  ====================================  =============================
``ConventionalMEKF``      6 states, gyro, sun + mag             6 states, gyro, mag only
``BiasAidedMEKF``         as conventional                       + eq. (6): gyro minus an
                                                                uncorrected Euler rate, H=[0,I]
``DynamicsAidedFilter``   9 states, Euler rate, (12)            9 states, Euler rate, (13)
``HybridFilter``          conventional (6 states)               dynamics-aided (9 states)
========================  ====================================  =============================

Sample flow (the caller owns time): ``propagate(t, gyro)`` advances the filter to ``t`` with one
gyro sample (and, in the dynamics mode, fuses the eq.-(7) measurement of that sample); then
``update_sun`` / ``update_mag`` fuse vector samples at the filter's current time (the caller
feeds the gyro sample of a time step first; vector samples are not propagated to their own
stamps, so feed them within a gyro period of it). The per-step outputs of :meth:`estimate`
(``rejected``, ``fused``, ``nis``) cover everything since the last ``propagate``.

Dynamics-mode reset (a decision the paper leaves open): ``omega_dy`` is the nominal rate and is
corrected with the estimated ``domega`` after each update (error-state reset,
``omega_dy <- omega_dy - domega``), so the linearisation of eq. (10) stays about the best rate
over a long eclipse. The reported ``domega_B`` (``dw_*`` in the estimate CSV) is the **running sum
of those corrections since the dynamics model was (re)started** (filter start, or eclipse entry
for the hybrid): ``omega_dy = Euler-only prediction - domega_B`` to first order, i.e. minus the
rate change that the known torque does not explain (the disturbance's integrated effect plus the
initial rate error). It is NaN when the filter has no dynamics state.

Robustness (issue item 6), per sensor and counted in :attr:`AttitudeFilter.counters`:

* NaN/inf samples are skipped (``nan_skipped``); a sample older than the filter time is skipped
  (``time_skipped``).
* Chi-square innovation gate on every measurement (2 dof for a unit vector, see
  :func:`ads.filters.equations.vector_residual`; 1-3 for the gyro rows; probability ``gate_prob``): a gated
  sample is counted in ``rejected[sensor]`` and not fused.
* A sun vector flagged valid but inconsistent with the magnetometer (the angle between the
  body vectors differs from the angle between their references by more than
  ``sun_mag_angle_tol_rad``; attitude-independent, so it works before initialisation too) is
  rejected (``rejected['sun']`` and ``sun_inconsistent``).
* Stuck gyro axis: an axis whose raw output is bit-identical for ``stuck_window_s`` while another
  axis changes is flagged (``stuck_events``; :attr:`stuck_axes`). Then: the hybrid runs the
  dynamics-aided mode whatever the sun does (the model replaces the dead axis) and every filter
  in the dynamics mode drops that axis from the eq.-(7)/(6) measurement; in the gyro-driven mode
  (the conventional filter cannot do without the gyro) the axis' rate is kept but its attitude
  process noise is raised by ``stuck_rate_sigma_rad_s`` so the vector measurements dominate.
  The flag clears when the axis changes again.
* Divergence: ``diverge_consecutive`` vector measurements gated out in a row, or a 1-sigma
  attitude above ``sigma_att_limit_rad``, declares divergence (``resets``): the attitude
  covariance is re-inflated to ``reinit_att_sigma_rad`` (cross-covariances cleared) so that the
  magnetometer is accepted again ("mag-only keep"), and the attitude is re-initialised by TRIAD
  from the next consistent sun + mag pair.
* Large corrections (start-up from a poor attitude, after a divergence reset): an iterated
  update (:meth:`AttitudeFilter._iterate_vector`) when a vector update's correction exceeds
  ``iekf_threshold_rad`` (``iterated_updates``).
* Long runs: every covariance update is Joseph form and symmetrised; the quaternion is
  renormalised after every propagation and reset.

Magnetometer bias, Schmidt "consider" treatment (``FilterTuning.consider_mag_bias``; the
equations and why: :mod:`ads.filters.equations`): the covariance is stored as a (12, 12) array
``_Pa`` with the error state in ``[:9, :9]`` (``P`` is that view; the first 6 rows/columns in the
gyro-driven mode) and the never-estimated magnetometer-bias block at ``[9:12, 9:12]``, its
cross-covariance ``C = _Pa[:n, 9:12]``. ``C`` follows every propagation and update, is carried
across the 6 <-> 9 switch (``C_domega = C_bias`` at 6 -> 9, dropped at 9 -> 6), is cleared on
initialisation and, for the attitude rows, on a divergence reset (as the attitude's other
cross-covariances). ``estimate().P`` stays the error-state covariance, without the consider block.
"""

from __future__ import annotations

import math

import numpy as np

from ads.config import SNUSAT1, SpacecraftSpec
from ads.filters import equations as eq
from ads.filters.equations import ATT, BIAS, DOMEGA
from ads.filters.tuning import FilterTuning, chi2_quantile
from ads.rotations import triad
from ads.samples import Estimate

__all__ = ["AttitudeFilter", "ConventionalMEKF", "BiasAidedMEKF", "DynamicsAidedFilter",
           "HybridFilter", "MODE_CODES"]

MODE_CODES = {"init": 0, "sun": 1, "eclipse": 2}
_I3 = np.eye(3)


class AttitudeFilter:
    """Shared engine. Use a subclass (or :func:`ads.filters.make_filter`)."""

    name = "base"
    #: filter uses the 9-state dynamics mode when the sun is valid / invalid
    _dyn_in_sun = False
    _dyn_in_eclipse = False
    #: bias-only aid of eq. (6) in eclipse (gyro-driven mode)
    _bias_aid = False

    def __init__(self, tuning: FilterTuning, spacecraft: SpacecraftSpec = SNUSAT1, fast: bool = True):
        self.tuning = tuning
        self.J_diag = np.asarray(spacecraft.J_kg_m2, dtype=float)
        # unit vectors: the projected innovation (equations.vector_residual) has 2 dof
        self.gate_vec = chi2_quantile(tuning.gate_prob, 2)
        self._gate_by_dof = {m: chi2_quantile(tuning.gate_prob, m) for m in (1, 2, 3)}
        self._arw2 = tuning.gyro_arw_rad_sqrt_s ** 2
        self._rrw2 = tuning.gyro_rrw_rad_s_sqrt_s ** 2
        self._r_gyro = tuning.gyro_dyn_sigma_rad_s ** 2
        self._r_gyro_diag = np.full(3, self._r_gyro)
        self._stuck_var = np.zeros(3)
        self._stuck_n = max(2, int(round(tuning.stuck_window_s * 20.0)))  # refined on first dt
        self._kernels = None
        if fast:
            from ads.filters import _kernels
            self._kernels = _kernels.load()
        # Nominal state
        self.t_s = math.nan
        # one contiguous nominal-state array (the kernels take it whole); the named attributes
        # are views into it: q_ib [0:4], bias_B [4:7], omega_dy_B [7:10], domega_sum_B [10:13]
        self._x = np.zeros(13)
        self._x[0] = 1.0
        self.q_ib = self._x[0:4]
        self.bias_B = self._x[4:7]
        self.omega_dy_B = self._x[7:10]
        self._omega = np.zeros(3)           # storage of the omega_B property
        self.domega_sum_B = self._x[10:13]  # running sum of omega_dy corrections (see module doc)
        # covariance storage: error state [:9, :9] (P is that view), consider block [9:12, 9:12]
        self._Pa = np.zeros((12, 12))
        self.P = self._Pa[:9, :9]
        self._nc = 3 if (tuning.consider_mag_bias and tuning.mag_bias_sigma_T > 0.0) else 0
        self._ia = {6: np.r_[0:6, 9:12], 9: np.arange(12)}   # augmented indices (numpy path)
        self.n = 6
        self._dx = np.zeros(9)
        self._P_prior = np.zeros((12, 12))
        self._qd_cache: dict = {}   # numpy path: (dt, Qd) of the last step of each mode
        self._iekf_threshold2 = tuning.iekf_threshold_rad ** 2
        self.initialized = False
        self.forced_mode: str | None = None
        # Sensor bookkeeping
        self._g_prev: np.ndarray | None = None
        self._g_last: np.ndarray | None = None
        self._same = [0, 0, 0]
        self.stuck_axes = [False, False, False]
        self._n_stuck = 0
        self._gates = np.array([0.0] + [chi2_quantile(tuning.gate_prob, m) for m in (1, 2, 3)])
        self._info = np.zeros(4)
        self._sigma_limit2 = tuning.sigma_att_limit_rad ** 2
        # constants of the fused kernels (_kernels.dyn_step / vec_step), packed to keep the
        # compiled call's argument unboxing cheap
        self._c9 = np.zeros(18)
        self._c9[2:5] = self.J_diag
        self._c9[5] = self._rrw2
        self._c9[6] = tuning.q_dy_rad2_s3
        self._c9[7:10] = self._r_gyro
        self._c9[10:13] = 1.0                # rows in use (0: stuck axis)
        self._c9[13:17] = self._gates
        self._c9[17] = self._nc
        self._c6 = np.array([self._arw2, self._rrw2, self._nc])
        self._cv = np.array([6.0, 0.0, self.gate_vec, tuning.iekf_threshold_rad ** 2, self._nc, 0.0])
        self._sun_flag = False
        self._t_sun_ok = -math.inf
        self._last_sun = None   # (t, sun_B unit, sun_I unit)
        self._last_mag = None   # (t, mag_B unit, mag_I unit, q_est at that time)
        self._omega_aid: np.ndarray | None = None
        self._consec_rej = 0
        self._pending_reinit = False
        self._dt_nominal = math.nan
        # Counters (cumulative) and per-step outputs
        self.counters = {
            "steps": 0, "fused": 0, "resets": 0, "stuck_events": 0, "sun_inconsistent": 0,
            "time_skipped": 0, "mode_switches": 0, "iterated_updates": 0,
            "rejected": {"sun": 0, "mag": 0, "gyro": 0},
            "nan_skipped": {"sun": 0, "mag": 0, "gyro": 0},
        }
        self._step_rejected = 0
        self._step_fused = 0
        self._step_nis = math.nan
        self._step_dof = 0

    # ------------------------------------------------------------------ public API

    @property
    def omega_B(self) -> np.ndarray:
        """Best body-rate estimate (rad/s): the last gyro sample minus the bias estimate in the
        gyro-driven mode, ``omega_dy`` in the dynamics mode (refreshed on every read)."""
        self._refresh_omega()
        return self._omega

    @property
    def mode(self) -> str:
        if not self.initialized:
            return "init"
        return "eclipse" if self.sun_invalid(self.t_s) else "sun"

    def sun_invalid(self, t_s: float) -> bool:
        """Sun judged unusable: forced, last sample flagged invalid, or none valid for > timeout."""
        if self.forced_mode == "eclipse":
            return True
        if self.forced_mode == "sun":
            return False
        return (not self._sun_flag) or (t_s - self._t_sun_ok > self.tuning.sun_timeout_s)

    def force_mode(self, mode: str | None) -> None:
        """Ground command: ``"sun"``, ``"eclipse"`` or ``None`` (automatic)."""
        if mode not in (None, "sun", "eclipse"):
            raise ValueError(f"forced mode must be 'sun', 'eclipse' or None, not {mode!r}")
        self.forced_mode = mode

    def initialize(self, t_s: float, q_ib, bias_B=None, omega_B=None) -> None:
        """Start the filter at ``t_s`` with attitude ``q_ib`` (body -> ECI).

        ``bias_B`` (rad/s) defaults to zero with the tuning's ``p0_bias``; ``omega_B`` (rad/s,
        dynamics mode) defaults to the last gyro sample minus the bias, else zero.
        """
        q = np.asarray(q_ib, dtype=float)
        self.q_ib[:] = q / np.linalg.norm(q)
        self.bias_B[:] = 0.0 if bias_B is None else bias_B
        tu = self.tuning
        self._Pa[:] = 0.0
        self.P[ATT, ATT] = tu.p0_att_rad ** 2 * _I3
        self.P[BIAS, BIAS] = tu.p0_bias_rad_s ** 2 * _I3
        if self._nc:
            self._Pa[9:, 9:] = tu.mag_bias_sigma_T ** 2 * _I3
        self.n = 6
        self.t_s = float(t_s)
        self._pending_reinit = False
        self._consec_rej = 0
        if self._wants_dynamics(self.t_s):
            self._enter_dynamics(omega_B)
            self.initialized = True
        else:
            self.initialized = True
            self._omega[:] = (self._g_last - self.bias_B) if (omega_B is None and self._g_last is not None) \
                else (0.0 if omega_B is None else omega_B)

    def propagate(self, t_s: float, gyro_B, tau_ctrl_B=None) -> None:
        """Advance to ``t_s`` with one gyro sample ``gyro_B`` (rad/s, body).

        Gyro-driven mode: attitude by the mean of the previous and this bias-corrected sample.
        Dynamics mode: ``omega_dy`` by RK4 of Euler's equation (8) with the known control torque
        ``tau_ctrl_B`` (N m, body; None = zero) held over the step, attitude by ``omega_dy``
        (eq. 11-2), then the eq.-(7) update with this sample.
        """
        self._step_rejected = 0
        self._step_fused = 0
        self._step_nis = math.nan
        self._step_dof = 0
        g = np.asarray(gyro_B, dtype=float)
        c = self.counters
        if not (math.isfinite(g[0]) and math.isfinite(g[1]) and math.isfinite(g[2])):
            c["nan_skipped"]["gyro"] += 1
            return
        if not self.initialized:
            self._g_prev = self._g_last = g.copy()
            return
        dt = t_s - self.t_s
        if not dt > 0.0:
            if dt < 0.0 or dt != dt:
                c["time_skipped"] += 1
            return
        if self._dt_nominal != self._dt_nominal:
            self._dt_nominal = dt
            self._stuck_n = max(2, int(round(self.tuning.stuck_window_s / dt)))
        self._check_stuck(g)
        c["steps"] += 1
        want_dyn = self._wants_dynamics(t_s)
        if want_dyn and self.n == 6:
            self._g_last = g  # the augmentation uses the newest sample
            self._enter_dynamics(None)
        elif not want_dyn and self.n == 9:
            self._leave_dynamics()
        tau = None if tau_ctrl_B is None else np.asarray(tau_ctrl_B, dtype=float)
        if tau is not None and not np.all(np.isfinite(tau)):
            tau = None
        if self.n == 6:
            g_prev = self._g_prev if self._g_prev is not None else g
            if self._kernels is not None and not self._n_stuck:
                self._kernels.conv_step(self._x, self._Pa, g, g_prev, self._omega, dt, self._c6)
            else:
                w_mid = 0.5 * (g_prev + g) - self.bias_B
                self._prop_conv(dt, w_mid)
                self._omega[:] = g - self.bias_B
            # the aid starts at an eclipse *entry*: only after the sun has been valid once
            if self._bias_aid and self._t_sun_ok > -math.inf and self.sun_invalid(t_s):
                if self._omega_aid is None:
                    self._omega_aid = self._omega.copy()   # rate estimate at eclipse entry
                else:
                    self._omega_aid = self._rk4_sub(self._omega_aid, dt, tau)
                    self._fuse_gyro(g - self.bias_B - self._omega_aid, with_domega=False)
            else:
                self._omega_aid = None
        elif self._kernels is not None:
            # fused kernel: propagation, eq.-(7) update and reset in one call
            nsub = max(1, int(math.ceil(dt / self.tuning.max_substep_s)))
            info = self._info
            c9 = self._c9
            c9[0] = dt / nsub
            c9[1] = nsub
            self._kernels.dyn_step(self._x, self._Pa, self._dx, g, _ZERO3 if tau is None else tau,
                                   c9, info)
            d2 = info[0]
            if d2 >= 0.0:
                if info[1] > 0.0:
                    self._count_fused(d2, 3 - self._n_stuck)
                else:
                    c["rejected"]["gyro"] += 1
                    self._step_rejected += 1
            self._omega[:] = self.omega_dy_B
        else:
            self._prop_dyn(dt, tau)
            self._fuse_gyro(g - self.bias_B - self.omega_dy_B, with_domega=True)
            self._omega[:] = self.omega_dy_B
        self._g_prev = self._g_last = g.copy()
        self.t_s = t_s
        P = self.P
        if max(P[0, 0], P[1, 1], P[2, 2]) > self._sigma_limit2:
            self._declare_divergence()

    def update_sun(self, t_s: float, sun_B, sun_I, valid: bool = True) -> bool:
        """Fuse a sun unit vector (body) with its ECI reference, eq. (4). Returns True if fused.

        ``valid=False`` (no sun in the field of view, eclipse) only informs the mode logic.
        """
        if not valid:
            self._sun_flag = False
            return False
        b, r, _ = self._unit_pair(sun_B, sun_I, "sun")
        if b is None:
            return False
        m = self._last_mag
        mb = None
        if m is not None:
            if abs(t_s - m[0]) <= self.tuning.pair_window_s:
                mb = m[1]
            elif self.initialized and m[3] is not None and t_s - m[0] <= self.tuning.consistency_window_s:
                # the field sample carried to now by the filter's own attitude change (the
                # absolute attitude error cancels: only the relative rotation, from the gyro or
                # the dynamics over <= a few seconds, enters)
                mb = _rotate_inv(self.q_ib, _rotate(m[3], m[1]))
        if mb is not None:
            ang_b = math.acos(max(-1.0, min(1.0, float(b @ mb))))
            ang_r = math.acos(max(-1.0, min(1.0, float(r @ m[2]))))
            if abs(ang_b - ang_r) > self.tuning.sun_mag_angle_tol_rad:
                self.counters["rejected"]["sun"] += 1
                self.counters["sun_inconsistent"] += 1
                self._step_rejected += 1
                return False
        self._last_sun = (t_s, b, r)
        if not self.initialized or self._pending_reinit:
            if self._try_pair_init(t_s):
                self._sun_ok(t_s)
                return True
            if not self.initialized:
                return False
        return self._fuse_vector(b, r, self.tuning.sun_sigma_rad, "sun", t_s)

    def update_mag(self, t_s: float, mag_B, mag_I) -> bool:
        """Fuse a magnetometer sample (T, body) with the field model (T, ECI), eq. (5)."""
        b, r, nb = self._unit_pair(mag_B, mag_I, "mag")
        if b is None:
            return False
        self._last_mag = (t_s, b, r, self.q_ib.copy() if self.initialized else None)
        if not self.initialized or self._pending_reinit:
            if self._try_pair_init(t_s):
                return True
            if not self.initialized:
                return False
        return self._fuse_vector(b, r, self.tuning.mag_sigma_T / nb, "mag", t_s, nb)

    def _unit_pair(self, body, ref, kind: str):
        """Unit body and reference vectors and the body norm; (None, None, 0) counted if unusable."""
        bx, by, bz = body.tolist() if isinstance(body, np.ndarray) else (float(v) for v in body)
        rx, ry, rz = ref.tolist() if isinstance(ref, np.ndarray) else (float(v) for v in ref)
        nb = math.sqrt(bx * bx + by * by + bz * bz)
        nr = math.sqrt(rx * rx + ry * ry + rz * rz)
        if not (math.isfinite(nb) and math.isfinite(nr)) or nb == 0.0 or nr == 0.0:
            self.counters["nan_skipped"][kind] += 1
            return None, None, 0.0
        return np.array((bx / nb, by / nb, bz / nb)), np.array((rx / nr, ry / nr, rz / nr)), nb

    def estimate(self) -> Estimate:
        """The current estimate (copies; allocation here is fine, it is not the hot path)."""
        n = self.n
        self._refresh_omega()
        return Estimate(
            t_s=self.t_s, q_ib=self.q_ib.copy(), omega_B=self._omega.copy(),
            bias_B=self.bias_B.copy(),
            domega_B=self.domega_sum_B.copy() if n == 9 else np.full(3, np.nan),
            P=self.P[:n, :n].copy(), mode=self.mode, nis=self._step_nis, nis_dof=self._step_dof,
            rejected=self._step_rejected, fused=self._step_fused)

    def write_row(self, out: np.ndarray) -> None:
        """Write the estimate into a preallocated float row (the estimate CSV's numeric columns).

        Layout: ``q_w..q_z (4), w (3), bias (3), dw (3, NaN if none), sigma_att (3), nis,
        rejected, mode code`` (:data:`MODE_CODES`): 19 values.
        """
        self._refresh_omega()
        out[0:4] = self.q_ib
        out[4:7] = self._omega
        out[7:10] = self.bias_B
        if self.n == 9:
            out[10:13] = self.domega_sum_B
        else:
            out[10:13] = math.nan
        P = self.P
        out[13] = math.sqrt(P[0, 0])
        out[14] = math.sqrt(P[1, 1])
        out[15] = math.sqrt(P[2, 2])
        out[16] = self._step_nis
        out[17] = self._step_rejected
        out[18] = MODE_CODES[self.mode]

    # ------------------------------------------------------------------ mode logic

    def _wants_dynamics(self, t_s: float) -> bool:
        return self._dyn_in_eclipse if self.sun_invalid(t_s) else self._dyn_in_sun

    def _enter_dynamics(self, omega_B) -> None:
        """6 -> 9: ``omega_dy`` from the bias-corrected gyro, covariance of eq.-(7) consistency."""
        if self.n == 9:
            return
        Pa = self._Pa
        if omega_B is not None:
            self.omega_dy_B[:] = omega_B
            Pa[:, DOMEGA] = 0.0
            Pa[DOMEGA, :] = 0.0
            Pa[DOMEGA, DOMEGA] = self.tuning.p0_domega_rad_s ** 2 * _I3
        elif self._g_last is not None:
            self.omega_dy_B[:] = self._g_last - self.bias_B
            self.P[:, :] = eq.augment_dynamics(self.P[:6, :6], self._r_gyro)
            if self._nc:   # consider cross-covariance carried: C_domega = C_bias
                C9 = eq.augment_cross_dynamics(Pa[:6, 9:])
                Pa[:9, 9:] = C9
                Pa[9:, :9] = C9.T
        else:
            self.omega_dy_B[:] = 0.0
            Pa[:, DOMEGA] = 0.0
            Pa[DOMEGA, :] = 0.0
            Pa[DOMEGA, DOMEGA] = self.tuning.p0_domega_rad_s ** 2 * _I3
        self._omega[:] = self.omega_dy_B
        self.domega_sum_B[:] = 0.0
        if self.initialized and self.n != 9:
            self.counters["mode_switches"] += 1
        self.n = 9

    def _leave_dynamics(self) -> None:
        """9 -> 6: marginalise (the attitude and bias and their covariance are untouched)."""
        self._Pa[:, DOMEGA] = 0.0
        self._Pa[DOMEGA, :] = 0.0
        self.n = 6
        self.counters["mode_switches"] += 1

    def _sun_ok(self, t_s: float) -> None:
        self._sun_flag = True
        self._t_sun_ok = t_s

    # ------------------------------------------------------------------ robustness

    def _check_stuck(self, g: np.ndarray) -> None:
        """Count bit-identical consecutive samples per axis; flag an axis stuck (module doc)."""
        p = self._g_prev
        if p is None:
            return
        same = self._same
        gx, gy, gz = g[0], g[1], g[2]
        same[0] = same[0] + 1 if gx == p[0] else 0
        same[1] = same[1] + 1 if gy == p[1] else 0
        same[2] = same[2] + 1 if gz == p[2] else 0
        n = self._stuck_n
        if same[0] < n and same[1] < n and same[2] < n:
            if self._n_stuck:
                self._set_stuck([False, False, False])
            return
        flags = [same[i] >= n and any(same[j] < n for j in range(3) if j != i) for i in range(3)]
        if flags != self.stuck_axes:
            self._set_stuck(flags)

    def _set_stuck(self, flags) -> None:
        for i in range(3):
            if flags[i] and not self.stuck_axes[i]:
                self.counters["stuck_events"] += 1
        self.stuck_axes = list(flags)
        self._n_stuck = sum(flags)
        for i in range(3):
            self._c9[10 + i] = 0.0 if flags[i] else 1.0

    def _declare_divergence(self) -> None:
        self.counters["resets"] += 1
        s2 = self.tuning.reinit_att_sigma_rad ** 2
        self._Pa[ATT, :] = 0.0      # with the consider cross-covariance of the attitude
        self._Pa[:, ATT] = 0.0
        self.P[ATT, ATT] = s2 * _I3
        self._pending_reinit = True
        self._consec_rej = 0

    def _try_pair_init(self, t_s: float) -> bool:
        s, m = self._last_sun, self._last_mag
        w = self.tuning.pair_window_s
        if s is None or m is None or abs(s[0] - m[0]) > w or abs(t_s - s[0]) > w or abs(t_s - m[0]) > w:
            return False
        try:
            q = triad(s[1], m[1], s[2], m[2])
        except ValueError:
            return False  # sun and field (anti)parallel: wait for a better pair
        self._sun_ok(s[0])
        if not self.initialized:
            self.initialize(t_s, q)
        else:
            self.q_ib[:] = q
            self._pending_reinit = False
            self._consec_rej = 0
        return True

    # ------------------------------------------------------------------ the hot operations

    def _rk4_sub(self, omega, dt, tau):
        nsub = max(1, int(math.ceil(dt / self.tuning.max_substep_s)))
        h = dt / nsub
        for _ in range(nsub):
            omega = eq.euler_rk4(omega, h, self.J_diag, tau)
        return omega

    def _prop_conv(self, dt: float, w_mid: np.ndarray) -> None:
        stuck_var = 0.0
        if self.stuck_axes[0] or self.stuck_axes[1] or self.stuck_axes[2]:
            stuck_var = self.tuning.stuck_rate_sigma_rad_s ** 2 * dt
        k = self._kernels
        if k is not None:
            sv = self._stuck_var
            for i in range(3):
                sv[i] = stuck_var if self.stuck_axes[i] else 0.0
            k.prop_conv(self.q_ib, self._Pa, w_mid, dt, self._arw2, self._rrw2, sv, self._nc)
            return
        self.q_ib[:] = eq.propagate_quat(self.q_ib, w_mid, dt)
        Phi = eq.transition_conventional(w_mid, dt)
        Q = self._qd("conv", dt)
        if stuck_var:
            Q = Q.copy()
            for i in range(3):
                if self.stuck_axes[i]:
                    Q[i, i] += stuck_var
        if self._nc:
            self._set_aug(6, eq.consider_propagate(self._aug(6), Phi, Q))
        else:
            self.P[:6, :6] = eq.symmetrize(Phi @ self.P[:6, :6] @ Phi.T + Q)

    def _qd(self, kind: str, dt: float) -> np.ndarray:
        """Qd of the step (read only), kept for the last ``dt`` of each kind: the gyro period is
        nearly always the same, and rebuilding Qd is a tenth of the numpy path's step."""
        hit = self._qd_cache.get(kind)
        if hit is not None and hit[0] == dt:
            return hit[1]
        if kind == "conv":
            Q = eq.process_noise_conventional(dt, self._arw2, self._rrw2)
        else:
            Q = eq.process_noise_dynamics(dt, self._rrw2, self.tuning.q_dy_rad2_s3)
        Q.setflags(write=False)
        self._qd_cache[kind] = (dt, Q)
        return Q

    def _prop_dyn(self, dt: float, tau) -> None:
        nsub = max(1, int(math.ceil(dt / self.tuning.max_substep_s)))
        h = dt / nsub
        k = self._kernels
        for _ in range(nsub):
            if k is not None:
                k.prop_dyn(self.q_ib, self.omega_dy_B, self._Pa, h, self.J_diag,
                           _ZERO3 if tau is None else tau, self._rrw2, self.tuning.q_dy_rad2_s3,
                           self._nc)
                continue
            w0 = self.omega_dy_B
            w1 = eq.euler_rk4(w0, h, self.J_diag, tau)
            w_mid = 0.5 * (w0 + w1)
            self.q_ib[:] = eq.propagate_quat(self.q_ib, w_mid, h)
            Phi = eq.transition_dynamics(w_mid, h, self.J_diag)
            Q = self._qd("dyn", h)
            if self._nc:
                self._Pa[:, :] = eq.consider_propagate(self._Pa, Phi, Q)
            else:
                self.P[:, :] = eq.symmetrize(Phi @ self.P @ Phi.T + Q)
            self.omega_dy_B[:] = w1

    def _fuse_gyro(self, y: np.ndarray, with_domega: bool) -> None:
        """Eq. (7) (``with_domega``) or eq. (6): ``y = omega_gy - b_est - omega_dy`` (rad/s)."""
        H = eq.H_GYRO_DYN if with_domega else eq.H_BIAS_ONLY
        if self.stuck_axes[0] or self.stuck_axes[1] or self.stuck_axes[2]:
            rows = [i for i in range(3) if not self.stuck_axes[i]]
            if not rows:
                return
            H = H[rows]
            y = y[rows]
        m = H.shape[0]
        n = self.n
        gate = self._gate_by_dof[m]
        k = self._kernels
        if k is not None:
            d2 = k.update(self._Pa, n, H, _ZERO33[:m], self._r_gyro_diag[:m], y, self._dx, gate,
                          self._nc)
        else:
            d2 = self._update_eq(H, None, self._r_gyro * np.eye(m), y, gate, n)
        if not d2 <= gate:
            self.counters["rejected"]["gyro"] += 1
            self._step_rejected += 1
            return
        self._apply(d2, m)

    def _fuse_vector(self, b: np.ndarray, r: np.ndarray, sigma: float, kind: str, t_s: float,
                     bnorm: float = 0.0) -> bool:
        """Unit-vector measurement (4)/(5) with H of (12)/(13) in body form; ``R = sigma^2 I3``.

        ``bnorm``: the measured field magnitude (T) of a magnetometer sample, for the consider
        block's ``H_b`` (0: the sun, ``H_b = 0``)."""
        n = self.n
        k = self._kernels
        if k is not None:
            info = self._info
            cv = self._cv
            cv[0] = n
            cv[1] = sigma
            cv[5] = bnorm
            k.vec_step(self._x, self._Pa, self._P_prior, self._dx, b, r, cv, info)
            d2 = info[0]
            if info[1] == 1.0:       # fused and reset inside the kernel
                self._consec_rej = 0
                self._after_reset(d2, 2)
                self._after_vector(kind, t_s)
                return True
        else:
            np.copyto(self._P_prior, self._Pa)
            pred = eq.vector_predict(self.q_ib, r)
            y = eq.vector_residual(b, pred)
            H = eq.vector_jacobian(pred, n)
            Hb = eq.mag_bias_jacobian(pred, bnorm) if bnorm > 0.0 else None
            d2 = self._update_eq(H, Hb, sigma * sigma * _I3, y, self.gate_vec, n)
        if not d2 <= self.gate_vec:
            self.counters["rejected"][kind] += 1
            self._step_rejected += 1
            self._consec_rej += 1
            if self._consec_rej >= self.tuning.diverge_consecutive:
                self._declare_divergence()
            return False
        self._consec_rej = 0
        dth = self._dx
        if dth[0] * dth[0] + dth[1] * dth[1] + dth[2] * dth[2] > self._iekf_threshold2:
            self._iterate_vector(b, r, sigma, n, bnorm)
        self._apply(d2, 2)
        self._after_vector(kind, t_s)
        return True

    def _after_vector(self, kind: str, t_s: float) -> None:
        if kind == "sun":
            self._sun_ok(t_s)
            if self.n == 9 and not self._wants_dynamics(t_s):
                # The first 6 rows of a 9-state update whose H has no DOMEGA column equal the
                # 6-state update on the marginal, so update-then-marginalise is exact.
                self._leave_dynamics()

    def _iterate_vector(self, b: np.ndarray, r: np.ndarray, sigma: float, n: int,
                        bnorm: float = 0.0) -> None:
        """Iterated EKF (Gauss-Newton) for a large vector correction, from the prior in ``_P_prior``.

        A single linearised update from a large error (tens of degrees, at start-up or after a
        divergence reset) leaves degrees of linearisation error and a covariance collapsed
        about the wrong attitude; the next vector is then gated out for ever. When the first
        correction exceeds ``iekf_threshold_rad`` the update is relinearised about the updated
        attitude, ``delta <- K_i (y_i + H_i delta)``, up to ``iekf_max_iter`` times (the rare
        path: numpy equations; the normal update is one iteration).
        """
        nc = self._nc
        ia = self._ia[n]
        P0 = self._P_prior[np.ix_(ia, ia)] if nc else self._P_prior[:n, :n]
        R = sigma * sigma * _I3
        delta = self._dx[:n].copy()
        for _ in range(self.tuning.iekf_max_iter):
            qi = eq.reset_attitude(self.q_ib, delta[ATT])
            pred = eq.vector_predict(qi, r)
            H = eq.vector_jacobian(pred, n)
            if nc:   # consider: the bias is never estimated, its error stays at the prior's 0
                H = eq.augment_jacobian(H, eq.mag_bias_jacobian(pred, bnorm) if bnorm > 0.0 else None)
                K, _S = eq.consider_gain(P0, H, R, n)
            else:
                K, _S = eq.kalman_gain(P0, H, R)
            new = K[:n] @ (eq.vector_residual(b, pred) + H[:, ATT] @ delta[ATT])
            step = float(np.max(np.abs(new - delta)))
            delta = new
            if step < 1e-7:
                break
        self._dx[:n] = delta
        if nc:
            self._set_aug(n, eq.joseph(P0, K, H, R))
        else:
            self.P[:n, :n] = eq.joseph(P0, K, H, R)
        self.counters["iterated_updates"] += 1

    def _aug(self, n: int) -> np.ndarray:
        """The augmented covariance ``[[P, C], [C^T, P_bb]]`` of the active state (read only: the
        storage itself with 9 states, a copy with 6)."""
        if n == 9:
            return self._Pa
        ia = self._ia[n]
        return self._Pa[np.ix_(ia, ia)]

    def _set_aug(self, n: int, Pa: np.ndarray) -> None:
        if n == 9:
            self._Pa[:, :] = Pa
            return
        ia = self._ia[n]
        self._Pa[np.ix_(ia, ia)] = Pa

    def _update_eq(self, H, Hb, R, y, gate: float, n: int) -> float:
        """Gate and fuse on the broadcasting equations (the path without compiled kernels).

        Consider block on: the Schmidt gain of the augmented problem (``H_b`` None: zero).
        Returns the NIS; on acceptance ``_dx[:n]`` holds the correction and the covariance is
        updated (Joseph form)."""
        if self._nc:
            Ha = eq.augment_jacobian(H, Hb)
            Pa = self._aug(n)
            K, S = eq.consider_gain(Pa, Ha, R, n)
            d2 = float(eq.nis(y, S))
            if d2 <= gate:
                self._dx[:n] = K[:n] @ y
                self._set_aug(n, eq.joseph(Pa, K, Ha, R))
            return d2
        K, S = eq.kalman_gain(self.P[:n, :n], H, R)
        d2 = float(eq.nis(y, S))
        if d2 <= gate:
            self._dx[:n] = K @ y
            self.P[:n, :n] = eq.joseph(self.P[:n, :n], K, H, R)
        return d2

    def _apply(self, d2: float, dof: int) -> None:
        """Error-state reset after a fused measurement (multiplicative attitude, additive rest)."""
        dx = self._dx
        k = self._kernels
        if k is not None:
            k.apply_reset(self.q_ib, self.bias_B, self.omega_dy_B, self.domega_sum_B, dx, self.n)
        else:
            self.q_ib[:] = eq.reset_attitude(self.q_ib, dx[ATT])
            self.bias_B += dx[BIAS]
            if self.n == 9:
                self.omega_dy_B -= dx[DOMEGA]
                self.domega_sum_B += dx[DOMEGA]
        self._after_reset(d2, dof)

    def _after_reset(self, d2: float, dof: int) -> None:
        # omega_B (gyro - bias, or omega_dy) is refreshed when read: estimate(), write_row()
        self._count_fused(d2, dof)

    def _refresh_omega(self) -> None:
        if self.n == 9:
            self._omega[:] = self.omega_dy_B
        elif self._g_last is not None and self.initialized:
            self._omega[:] = self._g_last - self.bias_B

    def _count_fused(self, d2: float, dof: int) -> None:
        self._step_fused += 1
        self.counters["fused"] += 1
        self._step_nis = d2
        self._step_dof = dof


_ZERO3 = np.zeros(3)
_ZERO33 = np.zeros((3, 3))   # H_b of the sun and gyro rows (consider block)


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``R(q) v`` for one vector with scalar arithmetic (cheaper than numpy calls at this size)."""
    w, x, y, z = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    a, b, c = float(v[0]), float(v[1]), float(v[2])
    return np.array([
        (1.0 - 2.0 * (y * y + z * z)) * a + 2.0 * (x * y - w * z) * b + 2.0 * (x * z + w * y) * c,
        2.0 * (x * y + w * z) * a + (1.0 - 2.0 * (x * x + z * z)) * b + 2.0 * (y * z - w * x) * c,
        2.0 * (x * z - w * y) * a + 2.0 * (y * z + w * x) * b + (1.0 - 2.0 * (x * x + y * y)) * c,
    ])


def _rotate_inv(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``R(q)^T v``: ``R(q*) v``."""
    return _rotate(np.array([q[0], -q[1], -q[2], -q[3]]), v)


class ConventionalMEKF(AttitudeFilter):
    """Paper 2.1: 6-state multiplicative EKF, gyro propagation, sun + mag; mag alone without sun."""

    name = "conventional"


class BiasAidedMEKF(AttitudeFilter):
    """The earlier-work baseline of eq. (6): conventional, plus in eclipse the gyro minus an
    uncorrected Euler-propagated rate (started from the rate estimate at eclipse entry) fused as a
    bias-only measurement ``H = [0, I]``. The disturbance's effect on the rate leaks into the
    bias: this is what the paper argues against."""

    name = "bias-aided"
    _bias_aid = True


class DynamicsAidedFilter(AttitudeFilter):
    """Paper 2.2: 9 states, attitude propagated with the Euler rate ``omega_dy`` (RK4, known
    control torque), the gyro fused through eq. (7); H of (12) with the sun, (13) without."""

    name = "dynamics"
    _dyn_in_sun = True
    _dyn_in_eclipse = True


class HybridFilter(AttitudeFilter):
    """Paper Fig. 1: conventional while the sun sensor is valid, dynamics-aided when it is not
    (or when a gyro axis is stuck), carrying state and covariance across each switch: 9 -> 6
    marginalises; 6 -> 9 starts ``omega_dy`` from the bias-corrected gyro with
    ``P_ww = P_bb + sigma_gyro^2 I`` and cross-covariance ``P_b``, see
    :func:`ads.filters.equations.augment_dynamics`. Modes ``"sun"`` (6 states) and
    ``"eclipse"`` (9 states)."""

    name = "hybrid"
    _dyn_in_eclipse = True

    @property
    def mode(self) -> str:
        if not self.initialized:
            return "init"
        return "eclipse" if self.n == 9 else "sun"

    def _wants_dynamics(self, t_s: float) -> bool:
        return self.sun_invalid(t_s) or any(self.stuck_axes)
