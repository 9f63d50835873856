"""Named layouts: every packed array of the filter core, defined once, read by name everywhere.

The filter core (:mod:`ads.filters.core`) keeps a run's whole state in a few flat arrays so that
one compiled call can advance it and so that a stack of runs is the same arrays with a leading
run axis. Nothing outside this module knows a position: the core uses the integer constants
below, Python readers (telemetry, replay, CSV, study) use the :class:`Layout` objects
(``STATE.slice("q_ib")``, ``ROW.names``).

Arrays of one run (a batch adds a leading run axis to each):

``X``  (:data:`STATE`) floats: the nominal state and the bookkeeping of the sample flow.
``XI`` (:data:`ISTATE`) integers: flags, counts, the active error-state set, per-call outcomes
       and the cumulative counters (:data:`COUNTERS`, a sub-layout of ``XI``).
``PV`` (:data:`PARAMS`) floats: the tuning record, packed from :class:`ads.filters.FilterTuning`
       (:func:`ads.filters.core_params`) and re-packed whenever the tuning changes.
``M``  (:data:`MATS`, ``(n_mats, NP, NP)``) floats: the error-state covariance and the work
       matrices of one step (transition, process noise, Jacobian, gain, scratch, backup).

Error state (:data:`ERR`): the blocks in their canonical order. Only the *active* blocks (bits
of ``XI[I_ACTIVE]``) are stored, packed in that order into the leading ``n x n`` of every
``NP x NP`` matrix (``n = XI[I_N]``): attitude at 0 and bias at 3 always, the rate error at 6
when active, then the magnetometer-bias block (``XI[I_POSMAGB]``, 6 or 9), then the dipole. A
block's position is a function of the active set alone (:func:`block_position`); switching a
block on or off re-packs P (:func:`ads.filters.core.set_active`). The magnetometer-bias block is
a Schmidt consider block (gain rows forced to zero: carried, never estimated) when
``PV[P_CONSIDER]`` is set.
"""

from __future__ import annotations

import enum

__all__ = [
    "Layout", "STATE", "ISTATE", "COUNTERS", "PARAMS", "MATS", "ERR", "ROW", "NP",
    "Mode", "Outcome", "MODE_NAMES", "MODE_CODES", "SENSORS",
]


class Layout:
    """An ordered record of named fields, each a run of ``size`` consecutive elements.

    ``offset(name)``, ``slice(name)`` and ``size`` for code; ``names`` expands vector fields
    into element names (``q_ib`` of size 4 with ``elements=("w", "x", "y", "z")`` gives
    ``q_ib_w .. q_ib_z``) for CSV headers and telemetry.
    """

    def __init__(self, name: str, fields):
        self.name = name
        self._fields: dict[str, tuple[int, int, tuple]] = {}
        off = 0
        for f in fields:
            fname, size = f[0], f[1]
            elements = f[2] if len(f) > 2 else ()
            if fname in self._fields:
                raise ValueError(f"{name}: field {fname!r} twice")
            if elements and len(elements) != size:
                raise ValueError(f"{name}.{fname}: {len(elements)} element names for size {size}")
            self._fields[fname] = (off, size, tuple(elements))
            off += size
        self.size = off

    def offset(self, field: str) -> int:
        return self._fields[field][0]

    def width(self, field: str) -> int:
        return self._fields[field][1]

    def slice(self, field: str) -> slice:
        o, s, _ = self._fields[field]
        return slice(o, o + s)

    @property
    def fields(self) -> tuple[str, ...]:
        return tuple(self._fields)

    @property
    def names(self) -> tuple[str, ...]:
        out = []
        for fname, (_, size, el) in self._fields.items():
            if size == 1:
                out.append(fname)
            elif el:
                out.extend(f"{fname}_{e}" for e in el)
            else:
                out.extend(f"{fname}_{i}" for i in range(size))
        return tuple(out)

    def __contains__(self, field: str) -> bool:
        return field in self._fields

    def __repr__(self) -> str:
        return f"Layout({self.name!r}, {self.size} elements, fields {', '.join(self._fields)})"


XYZ = ("x", "y", "z")
WXYZ = ("w", "x", "y", "z")
SENSOR3 = ("sun", "mag", "gyro")


# --- modes and per-call outcomes -------------------------------------------------------------
@enum.unique
class Mode(enum.IntEnum):
    """What the filter is doing. ``ECLIPSE`` is the hybrid's dynamics-aided (9-state) mode; for
    the other filters it means the sun is judged unusable (their measurement set)."""

    INIT = 0
    SUN = 1
    ECLIPSE = 2


MODE_NAMES = {m.value: m.name.lower() for m in Mode}     # 0 -> "init", ...
MODE_CODES = {v: k for k, v in MODE_NAMES.items()}       # "init" -> 0, ...


@enum.unique
class Outcome(enum.IntEnum):
    """What one sample did (returned by every update; ``StepReport`` carries one per sensor)."""

    NONE = 0          # no sample of this sensor in the call
    FUSED = 1         # used: a measurement update was applied
    PROPAGATED = 2    # gyro: drove the propagation (no gyro measurement update in this mode)
    GATED = 3         # refused by the chi-square innovation gate
    INVALID = 4       # not a usable number: NaN/inf, zero length, outside the sensor's range
    FLAGGED = 5       # the sensor flagged it invalid (a sun head that sees no sun)
    STALE = 6         # not after the filter's time (gyro) / filter time not known
    INCONSISTENT = 7  # sun vector inconsistent with the magnetometer (attitude-independent check)
    INITIALIZED = 8   # used to (re)initialise the attitude by TRIAD
    HELD = 9          # kept for the first TRIAD pair (filter not initialised yet)
    NUMERIC = 10      # refused: the update would have made the state non-finite
    FAULT = 11        # the sample comes from a sensor (axis) declared faulty
    GAP = 12          # gyro: a gap longer than max_gap_s; time taken, attitude re-initialised


# the same as plain integers, for the compiled core
(O_NONE, O_FUSED, O_PROPAGATED, O_GATED, O_INVALID, O_FLAGGED, O_STALE, O_INCONSISTENT,
 O_INITIALIZED, O_HELD, O_NUMERIC, O_FAULT, O_GAP) = (int(o) for o in Outcome)

SENSORS = ("gyro", "mag", "sun")


# --- error-state blocks ----------------------------------------------------------------------
ERR = Layout("error state", [
    ("att", 3, XYZ),      # dtheta, rad, body: q_true = q_est (x) dq(dtheta)
    ("bias", 3, XYZ),     # dbias = b_true - b_est, rad/s
    ("domega", 3, XYZ),   # domega = omega_dy_est - omega_true, rad/s (dynamics states)
    ("magb", 3, XYZ),     # magnetometer bias b_true - b_est, T, body (consider or estimated)
    ("dipole", 3, XYZ),   # residual magnetic dipole m_true - m_est, A m^2, body
])
NP = ERR.size
N_BLOCKS = len(ERR.fields)
# bits of XI[I_ACTIVE], one per block, in ERR order
B_ATT, B_BIAS, B_DOMEGA, B_MAGB, B_DIPOLE = 1, 2, 4, 8, 16
# packed positions that never move: attitude and bias are always active and first, the rate
# error (when active) follows them
E_ATT, E_BIAS, E_DOMEGA = 0, 3, 6


def block_position(mask: int, block: int) -> int:
    """Packed position of block number ``block`` (ERR order) under the active set ``mask``, or
    -1 when it is not active."""
    if not (mask >> block) & 1:
        return -1
    return 3 * bin(mask & ((1 << block) - 1)).count("1")

# --- nominal state and bookkeeping (floats) --------------------------------------------------
STATE = Layout("state", [
    ("q_ib", 4, WXYZ),          # attitude, body -> ECI, scalar first
    ("bias_B", 3, XYZ),         # gyro bias estimate, rad/s
    ("omega_dy_B", 3, XYZ),     # Euler-propagated rate (dynamics states), rad/s
    ("domega_sum_B", 3, XYZ),   # running sum of omega_dy corrections since the model started
    ("magb_B", 3, XYZ),         # magnetometer bias estimate, T (zero when only considered)
    ("dipole_B", 3, XYZ),       # residual dipole estimate, A m^2
    ("omega_B", 3, XYZ),        # the reported rate estimate, rad/s
    ("omega_aid_B", 3, XYZ),    # eq.-(6) baseline: uncorrected Euler rate since eclipse entry
    ("g_prev", 3, XYZ),         # previous accepted gyro sample, rad/s
    ("g_last", 3, XYZ),         # newest accepted gyro sample, rad/s
    ("t_s", 1),                 # filter time, s (NaN until the first propagation after init)
    ("t_sun_ok", 1),            # time of the last fused (or TRIAD-used) sun vector, s
    ("dt_nominal", 1),          # first gyro period seen, s (stuck window in samples)
    ("sun_t", 1), ("sun_b", 3, XYZ), ("sun_r", 3, XYZ),            # last usable sun sample
    ("mag_t", 1), ("mag_b", 3, XYZ), ("mag_r", 3, XYZ),            # last usable mag sample
    ("mag_q", 4, WXYZ),         # attitude estimate when that mag sample came (NaN: none)
    ("nis_gyro", 1), ("nis_mag", 1), ("nis_sun", 1),  # last NIS computed per sensor
    ("step_nis", 1),            # NIS of the last measurement fused since the last propagation
    ("field_I", 3, XYZ),        # the field model of the last magnetometer sample, T, ECI
    ("cusum_hi", 3, XYZ), ("cusum_lo", 3, XYZ),  # gyro FDIR: CUSUM of the normalised residual
    ("t_gyro", 1),              # time of the last gyro sample used, s
    # adaptive noise (FilterTuning.adaptive; ads.filters.core adapt_*): variance scales of the
    # configured noise per sensor (1: the specs) and of Q_dy, the running means they come from
    # and the number of samples in each (up to the window)
    ("noise_var", 3, SENSOR3), ("iae_c", 3, SENSOR3), ("iae_h", 3, SENSOR3), ("iae_n", 3, SENSOR3),
    ("qdy_var", 1), ("qdy_nis", 1), ("qdy_n", 1),
    ("g_prev2", 3, XYZ),        # the gyro sample before g_prev (NaN: none)
    ("sun_hist", 8), ("mag_hist", 8),  # the last two samples (t, x, y, z) of each, newest first
    # adaptive bias random walk (ads.filters.core adapt_rrw): variance scale of the configured
    # RRW, the running mean it comes from, the intervals in it (negative: settling intervals
    # still to leave out), and the start (time, bias estimate) of the interval under way
    ("rrw_var", 1), ("rrw_m", 1), ("rrw_n", 1), ("rrw_t", 1), ("rrw_b", 3, XYZ),
])
# X arrays hold the state twice: [0, STATE.size) live, [X_BAK, NX) the checkpoint that a refused
# sample rolls back to (:func:`ads.filters.core.step`; the numpy path keeps that checkpoint in its
# view cache instead, ads.filters.la_numpy.la_checkpoint)
X_BAK = STATE.size
NX = 2 * STATE.size
(X_Q, X_BIAS, X_WDY, X_DWSUM, X_MAGB, X_DIP, X_W, X_WAID, X_GPREV, X_GLAST, X_T, X_TSUN, X_DTNOM,
 X_SUNT, X_SUNB, X_SUNR, X_MAGT, X_MAGBV, X_MAGR, X_MAGQ, X_NIS_G, X_NIS_M, X_NIS_S,
 X_STEPNIS, X_FIELDI, X_CUSUMHI, X_CUSUMLO, X_TGYRO, X_NVAR, X_IAEC, X_IAEH, X_IAEN,
 X_QVAR, X_QNIS, X_QN, X_GPREV2, X_SHIST, X_MHIST, X_RRWVAR, X_RRWM, X_RRWN, X_RRWT,
 X_RRWB) = (STATE.offset(f) for f in STATE.fields)

# --- counters: cumulative, per run ----------------------------------------------------------
COUNTERS = Layout("counters", [
    ("steps", 1), ("fused", 1), ("resets", 1), ("stuck_events", 1), ("sun_inconsistent", 1),
    ("time_skipped", 1), ("mode_switches", 1), ("iterated_updates", 1),
    ("rejected_sun", 1), ("rejected_mag", 1), ("rejected_gyro", 1),
    ("invalid_sun", 1), ("invalid_mag", 1), ("invalid_gyro", 1),
    ("numeric", 1),             # updates or propagations refused because of non-finite numbers
    ("gaps", 1),                # propagation gaps longer than max_gap_s (state re-initialised)
    ("model_restarts", 1),      # dynamics rate state restarted from the gyro (eq. 7 refused
                                # diverge_consecutive times in a row)
    ("gyro_spikes", 1),         # gyro FDIR: single-sample outliers of an axis (sample replaced)
    ("gyro_bias_jumps", 1),     # gyro FDIR: persistent steps of an axis' residual (bias re-learnt)
    ("gyro_faults", 1),         # axes declared faulty (stuck or frozen), each event
    ("gyro_lost", 1),           # the whole gyro lost (no usable sample for gyro_timeout_s)
    ("dead_reckoned", 1),       # propagations by the dynamics model alone (no gyro)
])

# --- integer state -----------------------------------------------------------------------------
ISTATE = Layout("istate", [
    ("initialized", 1), ("active", 1), ("mode", 1), ("forced", 1),
    ("sun_flag", 1),            # not used for the mode (the timeout decides); last sun sample valid
    ("pending_reinit", 1), ("consec_rej", 1), ("consec_rej_gyro", 1), ("has_g", 1),
    ("aid_active", 1),
    ("stuck", 3), ("same", 3), ("stuck_n", 1), ("n_stuck", 1),
    ("gyro_lost", 1),           # no usable gyro sample for gyro_timeout_s: dynamics alone
    ("spike", 3),               # the axis' current sample was a spike (replaced this step)
    ("relearn", 3),             # gyro samples left in which the axis re-learns its bias after a
                                # detected jump (not screened for spikes meanwhile)
    ("n", 1),                   # dimension of the active error state (estimated + consider)
    ("phi_struct", 1),          # which transition/noise structure M_PHI and M_Q hold (0: none)
    ("pos_magb", 1),            # position of the magnetometer-bias block (-1: inactive)
    ("out_gyro", 1), ("out_mag", 1), ("out_sun", 1),   # Outcome of the last sample per sensor
    ("step_rejected", 1), ("step_fused", 1), ("step_dof", 1),
    ("counters", COUNTERS.size, COUNTERS.names),
])
# XI arrays, like X, hold a checkpoint half: [XI_BAK, NXI)
XI_BAK = ISTATE.size
NXI = 2 * ISTATE.size
(I_INIT, I_ACTIVE, I_MODE, I_FORCED, I_SUNFLAG, I_PENDING, I_CONSEC, I_CONSECG, I_HASG, I_AID,
 I_STUCK,
 I_SAME, I_STUCKN, I_NSTUCK, I_GYROLOST, I_SPIKE, I_RELEARN, I_N, I_PHISTRUCT, I_POSMAGB, I_OUT_G, I_OUT_M, I_OUT_S, I_STEPREJ, I_STEPFUSED,
 I_STEPDOF, I_CNT) = (ISTATE.offset(f) for f in ISTATE.fields)
(C_STEPS, C_FUSED, C_RESETS, C_STUCK, C_SUNINC, C_TIMESKIP, C_SWITCH, C_ITER, C_REJ_S, C_REJ_M,
 C_REJ_G, C_INV_S, C_INV_M, C_INV_G, C_NUMERIC, C_GAPS, C_MODELRESTART, C_SPIKES, C_BIASJUMPS,
 C_GYROFAULTS, C_GYROLOST, C_DEADRECK) = (I_CNT + COUNTERS.offset(f)
                                                          for f in COUNTERS.fields)

# --- the tuning record (floats) ----------------------------------------------------------------
PARAMS = Layout("params", [
    ("J", 9), ("Jinv", 9),           # inertia tensor (kg m^2, body, row-major) and its inverse
    ("arw2", 1), ("rrw2", 1),        # gyro ARW PSD rad^2/s, bias random-walk PSD rad^2/s^3
    ("r_gyro", 1),                   # variance of one gyro sample (eq. 7/6 R), rad^2/s^2
    ("sun_sigma", 1), ("mag_sigma_T", 1), ("magb_sigma_T", 1),
    ("q_dy", 1),                     # PSD of J^-1 d_tau, rad^2/s^3
    ("p0_att", 1), ("p0_bias", 1), ("p0_domega", 1),
    ("gate1", 1), ("gate2", 1), ("gate3", 1),   # chi-square gates by dof
    ("sun_timeout", 1), ("pair_window", 1), ("sun_mag_tol", 1), ("consistency_window", 1),
    ("stuck_window", 1), ("stuck_rate_sigma", 1), ("diverge_consecutive", 1),
    ("sigma_att_limit", 1), ("reinit_att_sigma", 1), ("max_substep", 1),
    ("iekf_threshold", 1), ("iekf_max_iter", 1),
    ("gyro_range", 1),               # |gyro| per axis above this is out of range, rad/s
    ("mag_range_T", 1),              # |B| above this is out of range, T
    ("max_gap", 1),                  # longer propagation gaps re-initialise, s
    ("max_time", 1),                 # |t| above this is refused, s
    ("magb_estimate", 1),            # 1: magnetometer bias estimated while the sun is usable
    ("magb_rw2", 1),                 # its random-walk PSD, T^2/s
    ("dipole_estimate", 1),          # 1: residual dipole states in the dynamics model
    ("dipole_sigma", 1),             # their prior, A m^2 per axis
    ("dipole_rw2", 1),               # their random-walk PSD, (A m^2)^2/s
    ("fdir", 1),                     # 1: gyro fault detection, isolation and recovery
    ("fdir_spike", 1),               # |normalised residual| above this: a spike
    ("fdir_cusum_h", 1), ("fdir_cusum_k", 1),  # CUSUM threshold and drift (normalised units)
    ("fdir_relearn", 1),             # s: an axis re-learns its bias this long after a jump
    ("gyro_timeout", 1),             # no usable gyro for this long: the gyro is lost, s
    # filter kind (0/1): which mode runs when; see ads.filters.FILTER_KINDS
    ("dyn_in_sun", 1), ("dyn_in_eclipse", 1), ("bias_aid", 1),
    ("gyro_att_sun", 1), ("gyro_att_eclipse", 1),   # rate states active: attitude by the gyro
    ("stuck_to_dynamics", 1), ("mode_by_dynamics", 1),
    ("consider_magb", 1),            # 1: MAGB block carried as consider states
    ("adaptive", 1),                 # 1: noise levels estimated online (adapt_*)
    ("adapt_window", 1),             # samples per sensor in the running means
    ("adapt_bound", 1),              # the variance scales stay in [1/bound, bound]
    ("adapt_qdy", 1),                # 1: Q_dy too, from the eq.-(7) innovations
])
(P_J, P_JINV, P_ARW2, P_RRW2, P_RGYRO, P_SUNSIG, P_MAGSIG, P_MAGBSIG, P_QDY, P_P0ATT, P_P0BIAS,
 P_P0DW, P_GATE1, P_GATE2, P_GATE3, P_SUNTO, P_PAIRW, P_SUNMAGTOL, P_CONSW, P_STUCKW, P_STUCKSIG,
 P_DIVCONS, P_SIGLIM, P_REINIT, P_MAXSUB, P_IEKFTHR, P_IEKFMAX, P_GRANGE, P_MRANGE, P_MAXGAP,
 P_MAXTIME, P_MAGBEST, P_MAGBRW2, P_DIPEST, P_DIPSIG, P_DIPRW2, P_FDIR, P_FDIRSPIKE, P_FDIRH,
 P_FDIRK, P_FDIRLEARN, P_GYROTO,
 P_DYNSUN, P_DYNECL, P_BIASAID, P_GYROATTSUN, P_GYROATTECL, P_STUCKDYN, P_MODEDYN,
 P_CONSIDER, P_ADAPT, P_ADAPTW, P_ADAPTB, P_ADAPTQ) = (PARAMS.offset(f) for f in PARAMS.fields)

# --- matrices ----------------------------------------------------------------------------------
MATS = Layout("mats", [
    ("P", 1), ("W", 1), ("Pbak", 1), ("Phi", 1), ("Q", 1), ("T", 1), ("H", 1), ("K", 1),
    ("S", 1), ("vec", 1),
])
(M_P, M_W, M_PBAK, M_PHI, M_Q, M_T, M_H, M_K, M_S, M_VEC) = (MATS.offset(f)
                                                                   for f in MATS.fields)
# rows of M[M_VEC]
V_Y, V_R, V_DX, V_KMASK, V_DELTA, V_XBAK = 0, 1, 2, 3, 4, 5

# --- the estimate row: what one step reports (CSV, replay, telemetry readers) -----------------
ROW = Layout("estimate row", [
    ("q_ib", 4, WXYZ), ("omega_B", 3, XYZ), ("bias_B", 3, XYZ),
    ("domega_B", 3, XYZ),        # running sum of omega_dy corrections; NaN without dynamics
    ("sigma_att", 3, XYZ),       # 1-sigma attitude error per body axis, rad
    ("nis", 1),                  # NIS of the last measurement fused since the last step; NaN
    ("rejected", 1),             # measurements gated out since the last step
    ("mode", 1),                 # Mode code
    ("noise_scale", 3, SENSOR3),  # noise sigma in use / configured, per sensor (1 unless adaptive)
    ("qdy_scale", 1),            # Q_dy in use / configured (1 unless adaptive)
    ("rrw_scale", 1),            # gyro rate random walk in use / configured (1 unless adapted)
])
