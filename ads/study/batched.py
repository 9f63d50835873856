"""The paper's filters advanced over a run axis at once, for the Monte Carlo study.

:class:`BatchedFilter` is the batched form of :class:`ads.filters.mekf.AttitudeFilter` (all four
filters: conventional, bias-aided, dynamics-aided, hybrid): the same sample flow
(``propagate`` / ``update_mag`` / ``update_sun``), the same mode logic, gate, TRIAD
initialisation, divergence handling and resets, with every run's state in one array
(``q_ib (N, 4)``, ``bias_B (N, 3)``, ``P (N, 9, 9)``) and every equation a call of the
broadcasting functions of :mod:`ads.filters.equations` on those arrays. Where runs take different
branches (a gated measurement, a hybrid switching mode, a run not yet initialised) the branch is
applied to the subset of runs by index (``np.flatnonzero`` of a mask), and when every run takes
the same branch (the common case) to all of them without copying. ``tests/ads/test_study_batched.py``
runs seeds through both forms and compares the estimates to 1e-9.

Per-run parameters: ``q_dy`` may differ per run (``(N,)``), so one batch holds every Q_dy of a
sweep side by side; everything else of :class:`ads.filters.FilterTuning` is shared.

Not carried over from the single-run filter (documented, and checked where it could matter):

* stuck-gyro detection: the simulated gyros have white noise on every axis, so an axis never
  repeats bit-identically; :func:`evaluate` checks this on the data and raises if it would.
* ``force_mode`` (a ground command) and the known control torque (the study scenarios have none).

:func:`evaluate` is the study's workhorse: simulate a block of runs once
(:func:`ads.sim.truth.simulate_batch`), run every filter configuration over the same
measurements, and return per-run error metrics (and, optionally, time series).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np

from ads.config import SNUSAT1, SpacecraftSpec
from ads.filters import FILTERS, FilterTuning, chi2_quantile
from ads.filters import equations as eq
from ads.filters.equations import ATT, BIAS, DOMEGA
from ads.rotations import attitude_error_angle, rotate, rotate_inverse, triad

__all__ = ["BatchedFilter", "FILTER_NAMES", "uses_q_dy", "check_filter_name", "evaluate",
           "run_single", "scenario_params", "steps_of", "make_scenario", "tuning_for"]

_I3 = np.eye(3)
DEG = math.pi / 180.0

#: Filters the study knows; ``fused`` is this study's own variant (:mod:`ads.study.fused`).
FILTER_NAMES = ("conventional", "bias-aided", "dynamics", "hybrid", "fused")
_Q_DY_FILTERS = {"dynamics", "hybrid", "fused"}


def uses_q_dy(name: str) -> bool:
    """True for the filters whose result depends on ``q_dy`` (the ones with a dynamics state)."""
    return name in _Q_DY_FILTERS


def check_filter_name(name: str) -> None:
    if name not in FILTER_NAMES:
        raise ValueError(f"unknown filter {name!r}; known: {', '.join(FILTER_NAMES)}")


def _all_or_index(mask: np.ndarray):
    """The runs where ``mask`` is True as a slice when they are contiguous (views, no copies:
    the configurations of a batch are laid out in contiguous blocks), else as indices."""
    return _contiguous(np.flatnonzero(mask))


def _contiguous(idx: np.ndarray):
    """``idx`` (sorted run indices) as a slice if it is a contiguous range, else unchanged."""
    if idx.size and idx[-1] - idx[0] + 1 == idx.size:
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx


class BatchedFilter:
    """``N`` independent copies of a filter of :data:`ads.filters.FILTERS`, advanced together.

    Parameters
    ----------
    name : ``"conventional"``, ``"bias-aided"``, ``"dynamics"`` or ``"hybrid"``.
    tuning : FilterTuning shared by the runs (its ``q_dy`` is overridden by ``q_dy``).
    n_runs : N.
    q_dy : float or (N,) array, rad^2/s^3 (continuous PSD per axis; see
        :mod:`ads.filters.tuning`). None: the tuning's.

    The methods take per-run arrays with the run axis first; all runs share the time ``t_s``.
    """

    def __init__(self, name, tuning: FilterTuning, n_runs: int, q_dy=None,
                 spacecraft: SpacecraftSpec = SNUSAT1):
        N = int(n_runs)
        names = [name] * N if isinstance(name, str) else list(name)
        if len(names) != N:
            raise ValueError(f"{len(names)} filter names for {N} runs")
        for nm in set(names):
            if nm not in FILTERS and nm != "fused":
                raise ValueError(f"no batched form of filter {nm!r}; known: "
                                 f"{', '.join(FILTERS)}, fused")
        # The mode flags of each run's single-run class (so one batch may mix filters).
        self.names = np.asarray(names)
        self.name = names[0] if len(set(names)) == 1 else "mixed"
        # "fused" (ads.study.fused): always 9 states, gyro-propagated attitude (see _prop_fused).
        self._fused = self.names == "fused"
        flags = {nm: (True, True, False) if nm == "fused" else
                 (FILTERS[nm]._dyn_in_sun, FILTERS[nm]._dyn_in_eclipse, FILTERS[nm]._bias_aid)
                 for nm in set(names)}
        self._dyn_in_sun = np.array([bool(flags[nm][0]) for nm in names])
        self._dyn_in_eclipse = np.array([bool(flags[nm][1]) for nm in names])
        self._bias_aid_runs = np.array([bool(flags[nm][2]) for nm in names])
        self._bias_aid = bool(self._bias_aid_runs.any())
        self._hybrid = self.names == "hybrid"
        N = int(n_runs)
        self.N = N
        if getattr(tuning, "consider_mag_bias", False) and getattr(tuning, "mag_bias_sigma_T", 0.0) > 0:
            raise ValueError("the batched filter has no Schmidt consider block for the "
                             "magnetometer bias: use FilterTuning(consider_mag_bias=False)")
        self.tuning = tuning
        self.J_diag = np.asarray(spacecraft.J_kg_m2, dtype=float)
        qd = tuning.q_dy_rad2_s3 if q_dy is None else q_dy
        self.q_dy = np.broadcast_to(np.asarray(qd, dtype=float), (N,)).copy()
        if np.any(~np.isfinite(self.q_dy)) or np.any(self.q_dy < 0):
            raise ValueError("q_dy must be finite and >= 0")
        self.gate3 = chi2_quantile(tuning.gate_prob, 3)      # gyro rows (3 dof)
        self.gate_vec = chi2_quantile(tuning.gate_prob, 2)   # projected unit vector (2 dof)
        self._arw2 = tuning.gyro_arw_rad_sqrt_s ** 2
        self._rrw2 = tuning.gyro_rrw_rad_s_sqrt_s ** 2
        self._r_gyro = tuning.gyro_dyn_sigma_rad_s ** 2
        self._R_gyro = self._r_gyro * _I3
        self._q_cache: dict = {}
        # Nominal state
        self.t_s = np.full(N, np.nan)
        self.q_ib = np.tile([1.0, 0.0, 0.0, 0.0], (N, 1))
        self.bias_B = np.zeros((N, 3))
        self.omega_dy_B = np.zeros((N, 3))
        self.omega_B = np.zeros((N, 3))
        self.domega_sum_B = np.zeros((N, 3))
        self.P = np.zeros((N, 9, 9))
        self.n9 = np.zeros(N, dtype=bool)
        self.initialized = np.zeros(N, dtype=bool)
        # Sensor bookkeeping
        self.g_prev = np.zeros((N, 3))
        self.g_last = np.zeros((N, 3))
        self.has_g = np.zeros(N, dtype=bool)
        self.sun_flag = np.zeros(N, dtype=bool)
        self.t_sun_ok = np.full(N, -np.inf)
        self.last_sun_t = np.full(N, np.nan)
        self.last_sun_b = np.zeros((N, 3))
        self.last_sun_r = np.zeros((N, 3))
        self.last_mag_t = np.full(N, np.nan)
        self.last_mag_b = np.zeros((N, 3))
        self.last_mag_r = np.zeros((N, 3))
        self.last_mag_I = np.full((N, 3), np.nan)   # mag_B carried to ECI by q_est (NaN: none)
        self.omega_aid = np.zeros((N, 3))
        self.aid_active = np.zeros(N, dtype=bool)
        self.consec_rej = np.zeros(N, dtype=int)
        self.pending_reinit = np.zeros(N, dtype=bool)
        # Counters (per run)
        self.steps = np.zeros(N, dtype=int)
        self.fused = np.zeros(N, dtype=int)
        self.resets = np.zeros(N, dtype=int)
        self.iterated = np.zeros(N, dtype=int)
        # Runs whose numbers broke down (singular innovation covariance, non-finite state): the
        # single-run filter would raise or carry NaN; here the run is frozen, counted and scored
        # as lost (180 deg) so one bad run cannot stop a campaign.
        self.dead = np.zeros(N, dtype=bool)
        self.rejected = {"sun": np.zeros(N, dtype=int), "mag": np.zeros(N, dtype=int),
                         "gyro": np.zeros(N, dtype=int)}

    # ------------------------------------------------------------------ mode logic
    def sun_invalid(self, t_s, idx=slice(None)) -> np.ndarray:
        """Bool per run of ``idx``: last sun sample flagged invalid, or none fused for more than
        ``sun_timeout_s`` before ``t_s`` (scalar or per run of ``idx``)."""
        return (~self.sun_flag[idx]) | (t_s - self.t_sun_ok[idx] > self.tuning.sun_timeout_s)

    def _wants_dynamics(self, t_s, idx=slice(None)) -> np.ndarray:
        return np.where(self.sun_invalid(t_s, idx), self._dyn_in_eclipse[idx],
                        self._dyn_in_sun[idx])

    @property
    def mode_eclipse(self) -> np.ndarray:
        """(N,) bool: the hybrid's "eclipse" mode is its 9-state mode; otherwise sun invalid."""
        return np.where(self._hybrid, self.n9, self.sun_invalid(self.t_s))

    def _enter_dynamics(self, idx) -> None:
        """6 -> 9 for runs ``idx``: ``omega_dy`` from the bias-corrected gyro (eq.-7 consistency)."""
        has = self.has_g[idx]
        P = self.P[idx]
        om = np.where(has[:, None], self.g_last[idx] - self.bias_B[idx], 0.0)
        aug = eq.augment_dynamics(P[:, :6, :6], self._r_gyro)
        fresh = P.copy()
        fresh[:, :, DOMEGA] = 0.0
        fresh[:, DOMEGA, :] = 0.0
        fresh[:, DOMEGA, DOMEGA] = self.tuning.p0_domega_rad_s ** 2 * _I3
        self.P[idx] = np.where(has[:, None, None], aug, fresh)
        self.omega_dy_B[idx] = om
        self.omega_B[idx] = om
        self.domega_sum_B[idx] = 0.0
        self.n9[idx] = True

    def _leave_dynamics(self, idx) -> None:
        P = self.P[idx]
        P[:, :, DOMEGA] = 0.0
        P[:, DOMEGA, :] = 0.0
        self.P[idx] = P
        self.n9[idx] = False

    def _sun_ok(self, idx, t) -> None:
        self.sun_flag[idx] = True
        self.t_sun_ok[idx] = t

    # ------------------------------------------------------------------ initialisation
    def initialize(self, idx, t_s, q_ib) -> None:
        """Start runs ``idx`` at ``t_s`` (scalar or per run) with attitude ``q_ib`` (M, 4)."""
        q = np.asarray(q_ib, dtype=float)
        self.q_ib[idx] = q / np.linalg.norm(q, axis=-1, keepdims=True)
        self.bias_B[idx] = 0.0
        tu = self.tuning
        P = np.zeros((len(self.q_ib[idx]), 9, 9))
        P[:, ATT, ATT] = tu.p0_att_rad ** 2 * _I3
        P[:, BIAS, BIAS] = tu.p0_bias_rad_s ** 2 * _I3
        self.P[idx] = P
        self.n9[idx] = False
        self.t_s[idx] = t_s
        self.pending_reinit[idx] = False
        self.consec_rej[idx] = 0
        idx = np.arange(self.N)[idx]
        dyn = self._wants_dynamics(self.t_s[idx], idx)
        if dyn.any():
            self._enter_dynamics(idx[dyn])
        conv = idx[~dyn]
        self.omega_B[conv] = np.where(self.has_g[conv, None], self.g_last[conv] - self.bias_B[conv], 0.0)
        self.initialized[idx] = True

    def _try_pair_init(self, idx: np.ndarray, t_s: float) -> np.ndarray:
        """TRIAD from the last sun and mag samples for runs ``idx``; returns the mask of success."""
        w = self.tuning.pair_window_s
        st, mt = self.last_sun_t[idx], self.last_mag_t[idx]
        ok = (np.abs(st - mt) <= w) & (np.abs(t_s - st) <= w) & (np.abs(t_s - mt) <= w)
        # ads.rotations.triad raises for (anti)parallel pairs; the single-run filter then waits.
        b1, b2 = self.last_sun_b[idx], self.last_mag_b[idx]
        r1, r2 = self.last_sun_r[idx], self.last_mag_r[idx]
        for a, b in ((b1, b2), (r1, r2)):
            cn = np.linalg.norm(np.cross(a, b), axis=-1)
            ok &= ~(cn < 1e-9 * np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
        if not ok.any():
            return ok
        sel = idx[ok]
        q = triad(b1[ok], b2[ok], r1[ok], r2[ok])
        self._sun_ok(sel, self.last_sun_t[sel])
        new = ~self.initialized[sel]
        if new.any():
            self.initialize(sel[new], t_s, q[new])
        old = sel[~new]
        if old.size:
            self.q_ib[old] = q[~new]
            self.pending_reinit[old] = False
            self.consec_rej[old] = 0
        return ok

    # ------------------------------------------------------------------ robustness
    def _declare_divergence(self, idx) -> None:
        self.resets[idx] += 1
        s2 = self.tuning.reinit_att_sigma_rad ** 2
        P = self.P[idx]
        P[:, ATT, :] = 0.0
        P[:, :, ATT] = 0.0
        P[:, ATT, ATT] = s2 * _I3
        self.P[idx] = P
        self.pending_reinit[idx] = True
        self.consec_rej[idx] = 0

    # ------------------------------------------------------------------ propagation
    def propagate(self, t_s: float, gyro_B: np.ndarray) -> None:
        """Advance every run to ``t_s`` with its gyro sample ``gyro_B`` (N, 3) rad/s, body."""
        g = np.asarray(gyro_B, dtype=float)
        if not np.all(np.isfinite(g)):
            raise ValueError("batched filter: non-finite gyro sample (the study's simulated gyro "
                             "never gives one; the single-run filter would skip it)")
        init = self.initialized
        if not init.all():
            ni = ~init
            self.g_prev[ni] = g[ni]
            self.g_last[ni] = g[ni]
            self.has_g[ni] = True
            if not init.any():
                return
        dt = t_s - self.t_s
        act = init & (dt > 0.0) & ~self.dead
        if not act.any():
            return
        self.steps[act] += 1
        want = self._wants_dynamics(t_s)
        enter = act & want & ~self.n9
        if enter.any():
            self.g_last[enter] = g[enter]
            self._enter_dynamics(np.flatnonzero(enter))
        leave = act & ~want & self.n9
        if leave.any():
            self._leave_dynamics(np.flatnonzero(leave))
        conv = act & ~self.n9
        dyn = act & self.n9 & ~self._fused
        fus = act & self.n9 & self._fused
        if conv.any():
            c = _all_or_index(conv)
            w_mid = 0.5 * (self.g_prev[c] + g[c]) - self.bias_B[c]
            self._prop_conv(c, dt[c], w_mid)
            self.omega_B[c] = g[c] - self.bias_B[c]
            if self._bias_aid:
                aid = conv & self._bias_aid_runs & (self.t_sun_ok > -np.inf) & self.sun_invalid(t_s)
                start = aid & ~self.aid_active
                cont = aid & self.aid_active
                self.omega_aid[start] = self.omega_B[start]
                self.aid_active[start] = True
                self.aid_active[conv & ~aid] = False
                if cont.any():
                    k = _all_or_index(cont)
                    self.omega_aid[k] = self._rk4_sub(self.omega_aid[k], dt[k])
                    ci = np.arange(self.N)[k]
                    self._fuse_gyro(ci, g[k] - self.bias_B[k] - self.omega_aid[k], False)
        if dyn.any():
            d = _all_or_index(dyn)
            self._prop_dyn(d, dt[d])
            di = np.arange(self.N)[d]
            self._fuse_gyro(di, g[d] - self.bias_B[d] - self.omega_dy_B[d], True)
            self.omega_B[d] = self.omega_dy_B[d]
        if fus.any():
            u = _all_or_index(fus)
            w_mid = 0.5 * (self.g_prev[u] + g[u]) - self.bias_B[u]
            self._prop_fused(u, dt[u], w_mid)
            self.omega_B[u] = g[u] - self.bias_B[u]
            ui = np.arange(self.N)[u]
            self._fuse_gyro(ui, g[u] - self.bias_B[u] - self.omega_dy_B[u], True)
        self.g_prev[act] = g[act]
        self.g_last[act] = g[act]
        self.t_s[act] = t_s
        broken = act & ~(np.isfinite(self.q_ib).all(axis=1)
                         & np.isfinite(np.diagonal(self.P, axis1=-2, axis2=-1)).all(axis=1))
        if broken.any():
            self.dead |= broken
            act = act & ~broken
        sig = np.sqrt(np.max(np.diagonal(self.P[:, ATT, ATT], axis1=-2, axis2=-1), axis=-1))
        div = act & (sig > self.tuning.sigma_att_limit_rad)
        if div.any():
            self._declare_divergence(np.flatnonzero(div))

    def _nsub(self, dt: np.ndarray) -> np.ndarray:
        return np.maximum(1, np.ceil(dt / self.tuning.max_substep_s)).astype(int)

    def _rk4_sub(self, omega: np.ndarray, dt: np.ndarray) -> np.ndarray:
        nsub = self._nsub(dt)
        n_max = int(nsub.max())
        h = dt / nsub
        for s in range(n_max):
            live = nsub > s
            step = eq.euler_rk4(omega, h, self.J_diag, None)
            omega = np.where(live[:, None], step, omega)
        return omega

    def _process_noise(self, kind: str, dt: np.ndarray, rows) -> np.ndarray:
        """Qd over ``dt`` (M,), cached per distinct step (the grid has few distinct float dt)."""
        qd = None if kind == "conv" else self.q_dy[rows]
        if dt.size and np.all(dt == dt.flat[0]):
            key = (kind, float(dt.flat[0]), dt.size, None if qd is None else qd.tobytes())
            Q = self._q_cache.get(key)
            if Q is None:
                if len(self._q_cache) > 64:
                    self._q_cache.clear()
                Q = self._process_noise_eval(kind, np.full(dt.shape, dt.flat[0]), qd)
                self._q_cache[key] = Q
            return Q
        return self._process_noise_eval(kind, dt, qd)

    def _process_noise_eval(self, kind, dt, qd):
        if kind == "conv":
            return eq.process_noise_conventional(dt, self._arw2, self._rrw2)
        # q_dy per run: (M, 1, 1) broadcasts against the (M, 1, 1) step inside the function.
        return eq.process_noise_dynamics(dt, self._rrw2, qd[:, None, None])

    def _prop_conv(self, c, dt: np.ndarray, w_mid: np.ndarray) -> None:
        self.q_ib[c] = eq.propagate_quat(self.q_ib[c], w_mid, dt)
        Phi = eq.transition_conventional(w_mid, dt)
        Q = self._process_noise("conv", dt, c)
        P6 = self.P[c, :6, :6] if isinstance(c, slice) else self.P[c][:, :6, :6]
        new = eq.symmetrize(Phi @ P6 @ np.swapaxes(Phi, -1, -2) + Q)
        if isinstance(c, slice):
            self.P[c, :6, :6] = new
        else:
            P = self.P[c]
            P[:, :6, :6] = new
            self.P[c] = P

    def _prop_dyn(self, d, dt: np.ndarray) -> None:
        nsub = self._nsub(dt)
        h = dt / nsub
        q, w0, P = self.q_ib[d], self.omega_dy_B[d], self.P[d]
        for s in range(int(nsub.max())):
            live = nsub > s
            w1 = eq.euler_rk4(w0, h, self.J_diag, None)
            w_mid = 0.5 * (w0 + w1)
            q_new = eq.propagate_quat(q, w_mid, h)
            Phi = eq.transition_dynamics(w_mid, h, self.J_diag)
            Q = self._process_noise("dyn", h, d)
            P_new = eq.symmetrize(Phi @ P @ np.swapaxes(Phi, -1, -2) + Q)
            if live.all():
                q, w0, P = q_new, w1, P_new
            else:
                q = np.where(live[:, None], q_new, q)
                w0 = np.where(live[:, None], w1, w0)
                P = np.where(live[:, None, None], P_new, P)
        self.q_ib[d], self.omega_dy_B[d], self.P[d] = q, w0, P

    def _prop_fused(self, u, dt: np.ndarray, w_mid: np.ndarray) -> None:
        """The study's fused variant (:mod:`ads.study.fused`): attitude and bias propagated with
        the gyro exactly as the conventional filter (eq. 3), and beside them the Euler rate
        ``omega_dy`` (RK4 of eq. 8) with its error ``domega`` (F33 of eq. 11-6, PSD ``q_dy``),
        not coupled into the attitude. ``Phi = diag(Phi_conv, Phi_33)``,
        ``Qd = diag(Qd_conv, q_dy dt I)``; the gyro then enters a second time through eq. (7).
        """
        self.q_ib[u] = eq.propagate_quat(self.q_ib[u], w_mid, dt)
        w0 = self.omega_dy_B[u]
        w1 = self._rk4_sub(w0, dt)
        Phi = np.zeros(w_mid.shape[:-1] + (9, 9))
        Phi[:, :6, :6] = eq.transition_conventional(w_mid, dt)
        Phi[:, DOMEGA, DOMEGA] = eq.transition_dynamics(0.5 * (w0 + w1), dt, self.J_diag)[:, DOMEGA, DOMEGA]
        Q = np.zeros_like(Phi)
        Q[:, :6, :6] = self._process_noise("conv", dt, u)
        Q[:, DOMEGA, DOMEGA] = self._process_noise("dyn", dt, u)[:, DOMEGA, DOMEGA]
        self.P[u] = eq.symmetrize(Phi @ self.P[u] @ np.swapaxes(Phi, -1, -2) + Q)
        self.omega_dy_B[u] = w1

    # ------------------------------------------------------------------ updates
    def _update(self, idx: np.ndarray, n: int, H, R, y, gate: float, iterate=None):
        """Gain, NIS and Joseph update of runs ``idx`` (all with ``n`` states); applies the
        accepted ones and returns ``(accepted mask, nis)``.

        ``iterate = (b, r, sigma)`` (vector measurements): an accepted update whose attitude
        correction exceeds ``iekf_threshold_rad`` is relinearised (:meth:`_iterate_vector`).
        """
        sl = _contiguous(idx)
        P = self.P[sl, :n, :n] if isinstance(sl, slice) else self.P[sl][:, :n, :n]
        try:
            K, S = eq.kalman_gain(P, H, R)
        except np.linalg.LinAlgError:
            # Find the runs whose innovation covariance is singular, retire them, redo the rest.
            S = H @ P @ np.swapaxes(H, -1, -2) + R
            bad = ~np.isfinite(S).all(axis=(1, 2)) | (np.abs(np.linalg.det(S)) < 1e-300)
            self.dead[idx[bad]] = True
            keep = ~bad
            ok = np.zeros(idx.size, dtype=bool)
            d2 = np.full(idx.size, np.inf)
            if keep.any():
                sub = idx[keep]
                Hs = H if H.ndim == 2 else H[keep]
                Rs = R if R.ndim == 2 else R[keep]
                it = None if iterate is None else tuple(a[keep] for a in iterate)
                ok[keep], d2[keep] = self._update(sub, n, Hs, Rs, y[keep], gate, it)
            return ok, d2
        d2 = eq.nis(y, S)
        ok = d2 <= gate
        if ok.any():
            P_new = eq.joseph(P, K, H, R)
            dx = (K @ y[..., None])[..., 0]
            if iterate is not None:
                big = ok & (np.einsum("ij,ij->i", dx[:, ATT], dx[:, ATT])
                            > self.tuning.iekf_threshold_rad ** 2)
                for j in np.flatnonzero(big):
                    dx[j], P_new[j] = self._iterate_vector(
                        int(idx[j]), P[j].copy(), dx[j], iterate[0][j], iterate[1][j],
                        float(iterate[2][j]), n)
            if ok.all():
                acc, P_acc, dx_acc = idx, P_new, dx
            else:
                acc, P_acc, dx_acc = idx[ok], P_new[ok], dx[ok]
            if isinstance(sl, slice) and ok.all():
                self.P[sl, :n, :n] = P_acc
            else:
                Pf = self.P[acc]
                Pf[:, :n, :n] = P_acc
                self.P[acc] = Pf
            self._apply(acc, dx_acc, n)
        return ok, d2

    def _iterate_vector(self, run: int, P0, dx, b, r, sigma: float, n: int):
        """The single-run filter's iterated update (Gauss-Newton relinearisation about the
        updated attitude, up to ``iekf_max_iter`` times) for one run: the rare path (start-up,
        after a divergence reset), so it runs per run on the same equations."""
        R = sigma * sigma * _I3
        q_ib = self.q_ib[run]
        delta = dx.copy()
        for _ in range(self.tuning.iekf_max_iter):
            qi = eq.reset_attitude(q_ib, delta[ATT])
            pred = eq.vector_predict(qi, r)
            H = eq.vector_jacobian(pred, n)
            K, _S = eq.kalman_gain(P0, H, R)
            new = K @ (eq.vector_residual(b, pred) + H[:, ATT] @ delta[ATT])
            step = float(np.max(np.abs(new - delta)))
            delta = new
            if step < 1e-7:
                break
        self.iterated[run] += 1
        return delta, eq.joseph(P0, K, H, R)

    def _apply(self, idx: np.ndarray, dx: np.ndarray, n: int) -> None:
        """Error-state reset: multiplicative attitude, additive bias (and ``omega_dy``)."""
        sl = _contiguous(idx)
        self.q_ib[sl] = eq.reset_attitude(self.q_ib[sl], dx[:, ATT])
        self.bias_B[sl] += dx[:, BIAS]
        if n == 9:
            self.omega_dy_B[sl] -= dx[:, DOMEGA]
            self.domega_sum_B[sl] += dx[:, DOMEGA]
            self.omega_B[sl] = np.where(self._fused[sl, None], self.g_last[sl] - self.bias_B[sl],
                                        self.omega_dy_B[sl])
        else:
            self.omega_B[sl] = np.where(self.has_g[sl, None], self.g_last[sl] - self.bias_B[sl],
                                        self.omega_B[sl])
        self.fused[sl] += 1

    def _fuse_gyro(self, idx: np.ndarray, y: np.ndarray, with_domega: bool) -> None:
        """Eq. (7) (``with_domega``) or eq. (6) for runs ``idx`` (``y`` (M, 3), rad/s)."""
        if with_domega:
            ok, _ = self._update(idx, 9, eq.H_GYRO_DYN, self._R_gyro, y, self.gate3)
        else:
            ok, _ = self._update(idx, 6, eq.H_BIAS_ONLY, self._R_gyro, y, self.gate3)
        self.rejected["gyro"][idx[~ok]] += 1

    def _fuse_vector(self, idx: np.ndarray, b: np.ndarray, r: np.ndarray, sigma: np.ndarray,
                     kind: str, t_s: float) -> None:
        """Unit-vector measurement (4)/(5) for runs ``idx``; H of (12)/(13) in body form."""
        for nine in (False, True):
            m = self.n9[idx] == nine
            if not m.any():
                continue
            sub = idx[m]
            n = 9 if nine else 6
            pred = eq.vector_predict(self.q_ib[sub], r[m])
            H = eq.vector_jacobian(pred, n)
            R = (sigma[m] ** 2)[:, None, None] * _I3
            y = eq.vector_residual(b[m], pred)
            ok, _ = self._update(sub, n, H, R, y, self.gate_vec,
                                 iterate=(b[m], r[m], sigma[m]))
            good, bad = sub[ok], sub[~ok]
            self.consec_rej[good] = 0
            if bad.size:
                self.rejected[kind][bad] += 1
                self.consec_rej[bad] += 1
                div = bad[self.consec_rej[bad] >= self.tuning.diverge_consecutive]
                if div.size:
                    self._declare_divergence(div)
            if kind == "sun" and good.size:
                self._sun_ok(good, t_s)
                if nine:
                    leave = good[~self._wants_dynamics(t_s, good)]
                    if leave.size:
                        self._leave_dynamics(leave)

    @staticmethod
    def _unit_pair(body: np.ndarray, ref: np.ndarray):
        nb = np.linalg.norm(body, axis=-1)
        nr = np.linalg.norm(ref, axis=-1)
        ok = np.isfinite(nb) & np.isfinite(nr) & (nb > 0) & (nr > 0)
        with np.errstate(invalid="ignore", divide="ignore"):
            return body / nb[:, None], ref / nr[:, None], nb, ok

    def update_mag(self, t_s: float, mag_B: np.ndarray, mag_I: np.ndarray) -> None:
        """Fuse a magnetometer sample per run (T, body) with the field model (T, ECI), eq. (5)."""
        b, r, nb, ok = self._unit_pair(np.asarray(mag_B, float), np.asarray(mag_I, float))
        ok &= ~self.dead
        idx = np.flatnonzero(ok)
        if idx.size == 0:
            return
        self.last_mag_t[idx] = t_s
        self.last_mag_b[idx] = b[idx]
        self.last_mag_r[idx] = r[idx]
        ini = idx[self.initialized[idx]]
        self.last_mag_I[idx] = np.nan
        self.last_mag_I[ini] = rotate(self.q_ib[ini], b[ini])
        idx = self._pair_init_where_needed(idx, t_s)
        if idx.size:
            self._fuse_vector(idx, b[idx], r[idx], self.tuning.mag_sigma_T / nb[idx], "mag", t_s)

    def update_sun(self, t_s: float, sun_B: np.ndarray, sun_I: np.ndarray,
                   valid: np.ndarray) -> None:
        """Fuse a sun unit vector per run (body) with its ECI reference, eq. (4).

        ``valid`` (N,) False: no sun (eclipse, blind zone): only the mode logic hears of it.
        """
        valid = np.asarray(valid, dtype=bool)
        self.sun_flag[~valid] = False
        b, r, _, ok = self._unit_pair(np.asarray(sun_B, float), np.asarray(sun_I, float))
        ok &= valid & ~self.dead
        # Attitude-independent consistency with the last magnetometer sample: the sample itself
        # within the pair window, else (initialised runs) the sample carried to now by the
        # filter's own attitude change, if it is at most consistency_window_s old.
        tu = self.tuning
        near = ok & (np.abs(t_s - self.last_mag_t) <= tu.pair_window_s)
        carried = (ok & ~near & self.initialized & np.isfinite(self.last_mag_I[:, 0])
                   & (t_s - self.last_mag_t <= tu.consistency_window_s))
        check = near | carried
        if check.any():
            i = np.flatnonzero(check)
            mb = np.where(near[i, None], self.last_mag_b[i],
                          rotate_inverse(self.q_ib[i], np.nan_to_num(self.last_mag_I[i])))
            ang_b = np.arccos(np.clip(np.einsum("ij,ij->i", b[i], mb), -1.0, 1.0))
            ang_r = np.arccos(np.clip(np.einsum("ij,ij->i", r[i], self.last_mag_r[i]), -1.0, 1.0))
            bad = i[np.abs(ang_b - ang_r) > tu.sun_mag_angle_tol_rad]
            self.rejected["sun"][bad] += 1
            ok[bad] = False
        idx = np.flatnonzero(ok)
        if idx.size == 0:
            return
        self.last_sun_t[idx] = t_s
        self.last_sun_b[idx] = b[idx]
        self.last_sun_r[idx] = r[idx]
        idx = self._pair_init_where_needed(idx, t_s)
        if idx.size:
            self._fuse_vector(idx, b[idx], r[idx], np.full(idx.size, self.tuning.sun_sigma_rad),
                              "sun", t_s)

    def _pair_init_where_needed(self, idx: np.ndarray, t_s: float) -> np.ndarray:
        """Runs not initialised (or re-initialising) try TRIAD; returns the runs left to fuse."""
        need = ~self.initialized[idx] | self.pending_reinit[idx]
        if not need.any():
            return idx
        done = np.zeros(idx.size, dtype=bool)
        done[need] = self._try_pair_init(idx[need], t_s)
        keep = ~done & self.initialized[idx]
        return idx[keep]

    # ------------------------------------------------------------------ outputs
    def refresh_omega(self) -> None:
        """The rate estimate as the single-run filter reports it when read (``estimate()``):
        ``omega_dy`` in the 9-state dynamics mode, else the newest gyro sample minus the bias."""
        ini = self.initialized
        dyn = self.n9 & ~self._fused
        self.omega_B[:] = np.where(dyn[:, None], self.omega_dy_B,
                                   np.where((ini & self.has_g)[:, None], self.g_last - self.bias_B,
                                            self.omega_B))

    def sigma_att(self) -> np.ndarray:
        """(N, 3) 1-sigma attitude error per body axis, rad."""
        return np.sqrt(np.diagonal(self.P[:, ATT, ATT], axis1=-2, axis2=-1))


# --- scenario, tuning, the single-run reference ------------------------------------------------
def scenario_params(params: dict) -> dict:
    """Normalise a scenario description ``{"name": ..., overrides...}`` (plain, picklable)."""
    p = dict(params)
    p.setdefault("name", "paper-1000s")
    p.setdefault("grade", "default")
    make_scenario(p)  # validates now, in the parent, with a clear error
    return p


def make_scenario(params: dict):
    from ads.sim.scenarios import get_scenario

    kw = {k: v for k, v in params.items() if k not in ("name", "gyro_grade")}
    return get_scenario(params["name"], **kw)


def steps_of(params: dict) -> int:
    s = make_scenario(params)
    return int(round(s.duration_s * s.gyro_hz))


def tuning_for(params: dict, **overrides) -> FilterTuning:
    """The filters' tuning matched to the scenario's sensor grade (what ``ads estimate`` does)."""
    from ads.config import suite

    s = make_scenario(params)
    return FilterTuning.from_suite(suite(s.grade, gyro=s.gyro_hz, mag=s.mag_hz, sun=s.sun_hz),
                                   **overrides)


def _feed(f, sim, k: int, reps: int) -> None:
    """Feed time step ``k`` of a batch simulation to a batched filter whose runs are ``reps``
    copies of the simulated runs (configuration-major: run ``c * n + r`` sees sim run ``r``)."""
    t = float(sim.t[k])
    def tile(a):
        return a if reps == 1 else np.tile(a, (reps,) + (1,) * (a.ndim - 1))
    f.propagate(t, tile(sim.gyro_B[:, k]))
    if sim.mag_row[k]:
        f.update_mag(t, tile(sim.mag_B[:, k]), tile(sim.mag_I[:, k]))
    if sim.sun_row[k]:
        sun = tile(sim.sun_B[:, k])
        f.update_sun(t, sun, tile(sim.sun_I[:, k]), np.all(np.isfinite(sun), axis=-1))
    f.refresh_omega()


def run_single(name: str, tuning: FilterTuning, sim, run: int, fast: bool = True):
    """The single-run filter (:func:`ads.filters.make_filter`) over run ``run`` of ``sim``, fed in
    the order of :func:`_feed` (gyro, then mag, then sun of each time step).

    Returns ``(q_ib (K, 4), omega_B (K, 3), bias_B (K, 3), P_att_diag (K, 3), filter)``.
    """
    if name == "fused":
        from ads.study.fused import FusedFilter
        f = FusedFilter(tuning)
    else:
        from ads.filters import make_filter
        f = make_filter(name, tuning, fast=fast)
    K = sim.t.shape[0]
    q = np.full((K, 4), np.nan)
    w = np.full((K, 3), np.nan)
    b = np.full((K, 3), np.nan)
    s = np.full((K, 3), np.nan)
    for k in range(K):
        t = float(sim.t[k])
        f.propagate(t, sim.gyro_B[run, k])
        if sim.mag_row[k]:
            f.update_mag(t, sim.mag_B[run, k], sim.mag_I[run, k])
        if sim.sun_row[k]:
            sun = sim.sun_B[run, k]
            f.update_sun(t, sun, sim.sun_I[run, k], valid=bool(np.all(np.isfinite(sun))))
        if f.initialized:
            if hasattr(f, "estimate"):
                e = f.estimate()            # reads the state as the flight loop does
                q[k], w[k], b[k] = e.q_ib, e.omega_B, e.bias_B
            else:
                q[k], w[k], b[k] = f.q_ib, f.omega_B, f.bias_B
            s[k] = np.sqrt(np.diag(f.P)[:3])
    return q, w, b, s, f


def _check_no_stuck_axis(gyro_B: np.ndarray, window: int) -> None:
    """Raise if any simulated gyro axis repeats bit-identically ``window`` samples in a row
    (the batched filter does not carry the single-run stuck-axis logic)."""
    same = gyro_B[:, 1:] == gyro_B[:, :-1]
    if not same.any():
        return
    run = np.zeros(same.shape[0:1] + same.shape[2:], dtype=int)
    for k in range(same.shape[1]):
        run = np.where(same[:, k], run + 1, 0)
        if np.any(run >= window):
            raise RuntimeError("simulated gyro has a stuck axis; the batched filter does not "
                               "model stuck-axis handling: run these seeds single-run")


def _run_group(configs, base: FilterTuning, sim, windows: dict, progress, record) -> dict:
    """Run the configurations ``[(filter, q_dy or None), ...]`` over every run of ``sim`` in one
    batch (run ``c * n + r`` is configuration ``c`` on simulated run ``r``); metrics per config
    and per window (``windows``: name -> (n, K) bool mask of the rows the metric covers)."""
    n, K = sim.gyro_B.shape[:2]
    reps = len(configs)
    N = n * reps
    names = np.repeat([c[0] for c in configs], n)
    q_dy = np.repeat([base.q_dy_rad2_s3 if c[1] is None else float(c[1]) for c in configs], n)
    f = BatchedFilter(list(names), base, N, q_dy=q_dy)
    wins = {w: np.tile(np.asarray(m, dtype=bool), (reps, 1)) for w, m in windows.items()}
    mx = {w: np.zeros(N) for w in wins}
    ss = {w: np.zeros(N) for w in wins}
    if record:
        err_ts = np.full((N, K), np.nan)
        werr_ts = np.full((N, K), np.nan)
        q_ts = np.full((N, K, 4), np.nan)
        w_ts = np.full((N, K, 3), np.nan)
    every = 200
    for k in range(K):
        _feed(f, sim, k, reps)
        q_true = sim.q_ib[:, k] if reps == 1 else np.tile(sim.q_ib[:, k], (reps, 1))
        e = np.where(f.initialized & ~f.dead, attitude_error_angle(q_true, f.q_ib), math.pi) / DEG
        for w, win in wins.items():
            wk = win[:, k]
            if wk.any():
                mx[w] = np.where(wk, np.maximum(mx[w], e), mx[w])
                ss[w] = ss[w] + np.where(wk, e * e, 0.0)
        if record:
            err_ts[:, k] = e
            w_true = sim.omega_B[:, k] if reps == 1 else np.tile(sim.omega_B[:, k], (reps, 1))
            werr_ts[:, k] = np.linalg.norm(f.omega_B - w_true, axis=-1) / DEG
            q_ts[f.initialized, k] = f.q_ib[f.initialized]
            w_ts[f.initialized, k] = f.omega_B[f.initialized]
        if progress is not None and (k + 1) % every == 0:
            progress(N * every)
    if progress is not None:
        progress(N * (K % every))
    res = {"rejected": sum(f.rejected.values()).reshape(reps, n), "resets": f.resets.reshape(reps, n),
           "broken": f.dead.reshape(reps, n)}
    for w, win in wins.items():
        tag = "" if w == "eclipse" else f"@{w}"
        res["max_deg" + tag] = mx[w].reshape(reps, n)
        res["rms_deg" + tag] = np.sqrt(ss[w] / np.maximum(win.sum(axis=1), 1)).reshape(reps, n)
    if record:
        res["err_deg"] = err_ts.reshape(reps, n, K)
        res["werr_deg_s"] = werr_ts.reshape(reps, n, K)
        res["q_ib"] = q_ts.reshape(reps, n, K, 4)
        res["omega_B"] = w_ts.reshape(reps, n, K, 3)
    return res


def evaluate(scenario: dict, seed_root: int, run_indices: Sequence[int], specs: Sequence,
             progress: Callable[[int], None] | None = None, record: bool = False,
             tuning_overrides: dict | None = None, sim=None, windows: dict | None = None) -> dict:
    """Simulate runs ``run_indices`` of the campaign ``seed_root`` once and run every filter spec.

    Parameters
    ----------
    scenario : dict ``{"name": "paper-1000s", "tau_Nm": ..., "grade": ..., ...}`` (fields of
        :class:`ads.sim.scenarios.Scenario`).
    specs : sequence of ``(filter_name, q_dy_values)``; ``q_dy_values`` is ``(None,)`` for a
        filter without Q_dy. All values of one filter run side by side in one batch.
    record : also return the time series of the attitude error (deg) and the rate error (deg/s).
    tuning_overrides : fields of :class:`FilterTuning` to override (e.g. a gyro grade's noise).
    sim : an already simulated batch (``SimResult`` with the run axis first) to use instead.
    windows : extra metric windows, name -> ``(t_start_s, t_end_s)``: rows of the sun-lost mask
        inside ``[t_start, t_end)``; their metrics come as ``"max_deg@name"``/``"rms_deg@name"``.

    Returns
    -------
    ``{filter: {"max_deg": (n_q, n), "rms_deg": (n_q, n), "rejected": (n_q, n), "resets":
    (n_q, n)[, "err_deg": (n_q, n, K), "werr_deg_s": (n_q, n, K), "q_ib": (n_q, n, K, 4),
    "omega_B": (n_q, n, K, 3)]}}`` plus ``"_t"`` and
    ``"_eclipse"`` (K,)/(n, K) when ``record``. Errors are over the rows where the sun is lost
    (``SimResult.eclipse``: geometric eclipse or the scenario's sun loss).
    """
    from ads.sim.truth import simulate_batch
    from ads.study.campaign import RunSeed

    if sim is None:
        scn = make_scenario(scenario)
        sim = simulate_batch(scn, [RunSeed(seed_root, i).sequence() for i in run_indices])
    n = len(run_indices)
    K = sim.t.shape[0]
    base = tuning_for(scenario, **(tuning_overrides or {}))
    _check_no_stuck_axis(sim.gyro_B, max(2, int(round(base.stuck_window_s * sim.scenario.gyro_hz))))
    window = np.asarray(sim.eclipse, dtype=bool)            # (n, K)
    masks = {"eclipse": window}
    t = np.asarray(sim.t)
    for w, (a, b) in (windows or {}).items():
        masks[w] = window & ((t >= a) & (t < b))[None, :]
    out: dict = {}
    # Every configuration goes into one batch (per-run mode flags), so the per-step interpreter
    # overhead is paid once.
    configs = [(name, q) for name, q_values in specs for q in tuple(q_values)]
    res = _run_group(configs, base, sim, masks, progress, record)
    for name, q_values in specs:
        rows = [configs.index((name, q)) for q in tuple(q_values)]
        out[name] = {key: val[rows] for key, val in res.items()}
    if record:
        out["_t"] = np.asarray(sim.t)
        out["_eclipse"] = window
    return out


def with_gyro(tuning: FilterTuning, gyro) -> FilterTuning:
    """``tuning`` with the gyro noise of a :class:`ads.config.GyroSpec` (rate from the tuning)."""
    rate_hz = (tuning.gyro_dyn_sigma_rad_s / tuning.gyro_arw_rad_sqrt_s) ** 2
    return replace(tuning, gyro_arw_rad_sqrt_s=gyro.arw_rad_sqrt_s,
                   gyro_rrw_rad_s_sqrt_s=gyro.rrw_rad_s_sqrt_s,
                   gyro_dyn_sigma_rad_s=gyro.white_sigma_rad_s(rate_hz),
                   p0_bias_rad_s=max(gyro.bias_init_sigma_rad_s, 1e-6))
