"""The single-run face of the filter core: what the flight loop, ``ads estimate`` and replay use.

:class:`AttitudeFilter` owns one run's arrays (:mod:`ads.filters.layout`) and calls the core
(:mod:`ads.filters.core`) through the chosen backend. It adds nothing to the equations: every
decision is the core's. Its API::

    f = make_filter("hybrid", tuning)          # or AttitudeFilter(tuning, kind="hybrid")
    r = f.step(t, gyro_B=g)                     # the one feeding function; any subset of:
    r = f.step(t, gyro_B=g, mag_B=m, mag_I=mi, sun_B=s, sun_I=si, sun_valid=True, tau_B=tau)
    r.gyro, r.mag, r.sun                        # Outcome of each sample (FUSED, GATED, ...)
    f.propagate(t, g) / f.update_mag(t, m, mi) / f.update_sun(t, s, si, valid)   # one sensor
    f.estimate() -> ads.samples.Estimate        # copies
    f.write_row(out)                            # ROW layout, into a preallocated row
    f.run_log(...)                              # a whole log in one compiled call (ads estimate)
    f.retune(tuning)                            # takes effect at the next sample
    f.force_mode("sun" | "eclipse" | None), f.reset(), f.initialize(t, q_ib)
    f.counters (dict), f.mode, f.n, f.t_s, f.q_ib, f.bias_B, f.omega_B, f.P ...
    f.last_nis("mag"), f.gate("mag"), f.test_ratio("mag")   # the last innovation test per sensor
    f.reinit_pending                            # diverged: waiting for a TRIAD re-initialisation

Samples the filter refuses are counted, never raised; a bad tuning or spacecraft raises
``ValueError`` at construction or in :meth:`retune`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ads.config import SNUSAT1, SpacecraftSpec
from ads.filters import backend as _backend
from ads.filters import core
from ads.filters.layout import (
    COUNTERS, ERR, ISTATE, MATS, MODE_NAMES, NX, NXI, PARAMS, ROW, STATE, B_DOMEGA,
    B_MAGB, I_ACTIVE, I_CNT, I_FORCED, I_INIT, I_MODE, I_N, I_OUT_G, I_OUT_M, I_OUT_S, I_PENDING,
    I_STEPDOF, I_STEPFUSED, I_STEPREJ, M_P, Outcome, X_STEPNIS,
)
from ads.filters.params import check_kind, pack_params
from ads.filters.la_numpy import core_mats
from ads.filters.state import canonical_covariance, new_state, prepare_inputs
from ads.filters.tuning import FilterTuning
from ads.samples import Estimate

__all__ = ["AttitudeFilter", "StepReport", "OUTCOMES"]

OUTCOMES = tuple(Outcome)
# (writable: a read-only array is another Numba type, hence another compilation of the core)
_NAN3 = np.full(3, np.nan)
_FORCED = {None: 0, "sun": 1, "eclipse": 2}
_FORCED_NAMES = {v: k for k, v in _FORCED.items()}
_COUNTER_OFFSETS = {name: I_CNT + COUNTERS.offset(name) for name in COUNTERS.fields}
#: The gyro fault counters, in the order :meth:`AttitudeFilter.gyro_faults` gives them
_STUCK, _GYROLOST = ISTATE.offset("stuck"), ISTATE.offset("gyro_lost")
GYRO_FAULT_COUNTERS = ("gyro_faults", "gyro_spikes", "gyro_bias_jumps", "gyro_lost")
_FAULT_OFFSETS = tuple(_COUNTER_OFFSETS[n] for n in GYRO_FAULT_COUNTERS)
#: The vector sensors' innovation test: both are unit-vector residuals projected on the plane
#: normal to the prediction (2 dof), gated at ``gate2`` (core.fuse_vector)
VECTOR_SENSORS = ("mag", "sun")
_GATE2 = PARAMS.offset("gate2")


class StepReport(NamedTuple):
    """What each sample of one :meth:`AttitudeFilter.step` did."""

    gyro: Outcome
    mag: Outcome
    sun: Outcome


_F64 = np.dtype(np.float64)
#: StepReport from a tuple without NamedTuple's Python-level __new__ (per step on the hot path)
_report = tuple.__new__


def _vec_compiled(v):
    """A 3-vector for the compiled core: a writable, contiguous float64 (3,) array (another
    array type would be another compilation of the core)."""
    if type(v) is np.ndarray and v.dtype is _F64 and v.shape == (3,) and v.flags.c_contiguous \
            and v.flags.writeable:
        return v
    a = np.array(v, dtype=np.float64)
    if a.shape != (3,):
        raise ValueError(f"expected a 3-vector, got shape {a.shape}")
    return a


def _vec_numpy(v):
    """A 3-vector for the numpy path: Python floats (its scalar code is faster on them)."""
    if type(v) is np.ndarray and v.shape == (3,):
        return v.tolist()
    if isinstance(v, np.ndarray):
        if v.shape != (3,):
            raise ValueError(f"expected a 3-vector, got shape {v.shape}")
        return v.tolist()
    x, y, z = v
    return (float(x), float(y), float(z))


class AttitudeFilter:
    """One run of one filter kind (:data:`ads.filters.params.FILTER_KINDS`).

    Parameters
    ----------
    tuning : FilterTuning
    spacecraft : SpacecraftSpec (its inertia tensor drives Euler's equation)
    kind : ``"conventional"``, ``"bias-aided"``, ``"dynamics"``, ``"hybrid"`` or ``"fused"``
    backend : ``"compiled"``, ``"numpy"`` or None (compiled when Numba is installed)
    """

    def __init__(self, tuning: FilterTuning, spacecraft: SpacecraftSpec = SNUSAT1,
                 kind: str = "hybrid", backend: str | None = None):
        check_kind(kind)
        self.kind = self.name = kind
        self._be = _backend.get(backend)
        self.spacecraft = spacecraft
        self.tuning = tuning
        pv = pack_params(tuning, kind, spacecraft)
        self._PV = np.asarray(pv, dtype=np.float64) if self._be.compiled else pv
        self._X, self._XI, self._M = new_state(self._be)
        # what the core is called with (the numpy path: la_numpy.core_mats, the same buffers)
        self._Mc = self._M if self._be.compiled else core_mats(self._M)
        self._be.reset_state(self._X, self._XI, self._Mc, self._PV)
        self._step = self._be.step
        self._step1 = self._be.step1
        if self._be.compiled:
            self._vec, self._none = _vec_compiled, _NAN3
        else:
            self._vec, self._none = _vec_numpy, (math.nan, math.nan, math.nan)

    # ------------------------------------------------------------------ feeding
    def step(self, t_s: float, gyro_B=None, mag_B=None, mag_I=None, sun_B=None, sun_I=None,
             sun_valid: bool = True, tau_B=None) -> StepReport:
        """One time step: the gyro sample, then the magnetometer, then the sun (each optional;
        a vector sample needs its reference), fused at ``t_s``. Returns the outcomes."""
        be = self._be
        has = 0
        if gyro_B is not None:
            has |= core.HAS_GYRO
        if mag_B is not None:
            if mag_I is None:
                raise ValueError("a magnetometer sample needs its reference field mag_I")
            has |= core.HAS_MAG
        if sun_B is not None or not sun_valid:
            if sun_valid and sun_I is None:
                raise ValueError("a sun sample needs its reference sun_I")
            has |= core.HAS_SUN
        t = float(t_s)
        XI = self._XI
        n = self._none
        if has == core.HAS_GYRO or has == core.HAS_MAG or has == core.HAS_SUN:
            # one sensor (the flight loop's case): the lean entry
            if has == core.HAS_GYRO:
                self._step1(self._X, XI, self._Mc, self._PV, t, 0, self._vec(gyro_B),
                            n if tau_B is None else self._vec(tau_B), tau_B is not None)
            elif has == core.HAS_MAG:
                self._step1(self._X, XI, self._Mc, self._PV, t, 1, self._vec(mag_B),
                            self._vec(mag_I), True)
            else:
                self._step1(self._X, XI, self._Mc, self._PV, t, 2,
                            self._vec(sun_B) if sun_valid else n,
                            self._vec(sun_I) if sun_valid else n, bool(sun_valid))
        else:
            if tau_B is not None:
                has |= core.HAS_TAU
            v = self._vec
            self._step(self._X, XI, self._Mc, self._PV, t, has,
                       n if gyro_B is None else v(gyro_B), n if tau_B is None else v(tau_B),
                       n if mag_B is None else v(mag_B), n if mag_I is None else v(mag_I),
                       n if sun_B is None else v(sun_B), n if sun_I is None else v(sun_I),
                       bool(sun_valid))
        return _report(StepReport, (OUTCOMES[XI[I_OUT_G]], OUTCOMES[XI[I_OUT_M]],
                                    OUTCOMES[XI[I_OUT_S]]))

    def propagate(self, t_s: float, gyro_B, tau_ctrl_B=None) -> Outcome:
        """A gyro sample (rad/s, body), with the known control torque (N m, body) if any."""
        return OUTCOMES[self._step1(self._X, self._XI, self._Mc, self._PV, float(t_s), 0,
                                    self._vec(gyro_B),
                                    self._none if tau_ctrl_B is None else self._vec(tau_ctrl_B),
                                    tau_ctrl_B is not None)]

    def update_mag(self, t_s: float, mag_B, mag_I) -> Outcome:
        """A magnetometer sample (T, body) with the field model (T, ECI), eq. (5)."""
        return OUTCOMES[self._step1(self._X, self._XI, self._Mc, self._PV, float(t_s), 1,
                                    self._vec(mag_B), self._vec(mag_I), True)]

    def update_sun(self, t_s: float, sun_B, sun_I, valid: bool = True) -> Outcome:
        """A sun unit vector (body) with its ECI reference, eq. (4); ``valid=False``: the head
        sees no sun (counted, nothing else: the sun-timeout decides the mode)."""
        n = self._none
        return OUTCOMES[self._step1(self._X, self._XI, self._Mc, self._PV, float(t_s), 2,
                                    self._vec(sun_B) if valid else n,
                                    self._vec(sun_I) if valid else n, bool(valid))]

    def run_log(self, t, has, gyro, tau, mag_B, mag_I, sun_B, sun_I, sun_valid) -> np.ndarray:
        """A whole log through :func:`ads.filters.core.run_rows` (one compiled call): ``t`` (K,),
        ``has`` (K,) has-bits (``core.HAS_*``), vectors (K, 3), ``sun_valid`` (K,). Returns the
        (K, ROW.size) estimate rows after each time step."""
        T, HAS, G, TAU, MB, MI, SB, SI, SV = prepare_inputs(
            self._be, t, has, gyro[None], tau[None], mag_B[None], mag_I[None], sun_B[None],
            sun_I[None], np.asarray(sun_valid, dtype=float)[None])
        K = len(t)
        out = np.empty((1, K, ROW.size))
        be = self._be
        if be.compiled:
            be.run_rows(self._X[None], self._XI[None], self._Mc[None], self._PV[None],
                        np.zeros(1, np.int64), np.zeros(1, np.int64), T, HAS, G, TAU, MB, MI,
                        SB, SI, SV, out, 0)
        else:
            be.run_rows([self._X], [self._XI], [self._Mc], [self._PV], [0], [0], T, HAS, G, TAU,
                        MB, MI, SB, SI, SV, out, 0)
        return out[0]

    # ------------------------------------------------------------------ control
    def initialize(self, t_s: float, q_ib, bias_B=None, omega_B=None) -> None:
        """Start at ``t_s`` with attitude ``q_ib`` (else automatic from the first consistent
        sun + magnetometer pair, TRIAD). ``bias_B`` defaults to zero, ``omega_B`` (dynamics
        modes) to the last gyro sample minus the bias."""
        q = np.asarray(q_ib, dtype=float)
        if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) == 0.0:
            raise ValueError(f"initial attitude must be a finite non-zero quaternion, got {q}")
        b = np.zeros(3) if bias_B is None else np.asarray(bias_B, dtype=float)
        w = np.zeros(3) if omega_B is None else np.asarray(omega_B, dtype=float)
        self._be.initialize(self._X, self._XI, self._Mc, self._PV, float(t_s), *map(float, q),
                            bias_B is not None, *map(float, b), omega_B is not None,
                            *map(float, w))

    def retune(self, tuning: FilterTuning, spacecraft: SpacecraftSpec | None = None) -> None:
        """Run on a new tuning from the next sample on (ground commands, the parameter
        protocol). The state and covariance are kept; a consider block switched on or off is
        added with its prior or dropped."""
        sc = self.spacecraft if spacecraft is None else spacecraft
        pv = pack_params(tuning, self.kind, sc)         # raises before anything changes
        for i, v in enumerate(pv):
            self._PV[i] = v
        self.tuning, self.spacecraft = tuning, sc
        self._be.retune_fixup(self._X, self._XI, self._Mc, self._PV)

    def reset(self) -> None:
        """Forget the state (a ground 'reset'): uninitialised, counters kept."""
        cnt = [int(self._XI[I_CNT + i]) for i in range(COUNTERS.size)]
        forced = int(self._XI[I_FORCED])
        self._be.reset_state(self._X, self._XI, self._Mc, self._PV)
        for i, v in enumerate(cnt):
            self._XI[I_CNT + i] = v
        self._XI[I_FORCED] = forced

    def force_mode(self, mode: str | None) -> None:
        """Ground command: ``"sun"``, ``"eclipse"`` or ``None`` (automatic)."""
        if mode not in _FORCED:
            raise ValueError(f"forced mode must be 'sun', 'eclipse' or None, not {mode!r}")
        self._XI[I_FORCED] = _FORCED[mode]

    # ------------------------------------------------------------------ reading
    def _xs(self, field: str) -> np.ndarray:
        return np.array(self._X[STATE.slice(field)], dtype=float)

    @property
    def backend(self) -> str:
        return self._be.kind

    @property
    def forced_mode(self) -> str | None:
        return _FORCED_NAMES[int(self._XI[I_FORCED])]

    @property
    def initialized(self) -> bool:
        return bool(self._XI[I_INIT])

    @property
    def mode(self) -> str:
        return MODE_NAMES[int(self._XI[I_MODE])]

    @property
    def n(self) -> int:
        """Number of estimated error states (6: gyro-driven, 9: with the rate-error states)."""
        return 9 if int(self._XI[I_ACTIVE]) & B_DOMEGA else 6

    @property
    def dynamics_active(self) -> bool:
        return bool(int(self._XI[I_ACTIVE]) & B_DOMEGA)

    @property
    def t_s(self) -> float:
        return float(self._X[STATE.offset("t_s")])

    @property
    def q_ib(self) -> np.ndarray:
        return self._xs("q_ib")

    @property
    def bias_B(self) -> np.ndarray:
        return self._xs("bias_B")

    @property
    def omega_B(self) -> np.ndarray:
        return self._xs("omega_B")

    @property
    def omega_dy_B(self) -> np.ndarray:
        return self._xs("omega_dy_B")

    @property
    def domega_sum_B(self) -> np.ndarray:
        return self._xs("domega_sum_B")

    @property
    def stuck_axes(self) -> list[bool]:
        o = ISTATE.offset("stuck")
        return [bool(self._XI[o + i]) for i in range(3)]

    @property
    def P(self) -> np.ndarray:
        """Covariance of the estimated error state, (n, n), blocks att, bias[, domega] (a copy;
        the consider block stays internal: :meth:`covariance`)."""
        n = self.n
        return np.array(self._M[M_P][:n, :n])

    def covariance(self) -> np.ndarray:
        """The whole covariance in the canonical block layout :data:`ERR` (NP, NP): every block
        at its ERR offset, inactive blocks zero, the consider block and its cross-covariance
        included (a copy)."""
        return canonical_covariance(self._M[M_P], int(self._XI[I_ACTIVE]))

    @property
    def active_blocks(self) -> tuple[str, ...]:
        """Names (ERR fields) of the error-state blocks carried now, consider included."""
        mask = int(self._XI[I_ACTIVE])
        return tuple(f for b, f in enumerate(ERR.fields) if (mask >> b) & 1)

    @property
    def consider_active(self) -> bool:
        return bool(int(self._XI[I_ACTIVE]) & B_MAGB) and self._PV[PARAMS.offset("consider_magb")] != 0.0

    @property
    def counters(self) -> dict:
        """Cumulative counts, by name (:data:`ads.filters.layout.COUNTERS`), with the per-sensor
        ones also grouped: ``rejected`` and ``invalid`` by sensor."""
        XI = self._XI
        c = {name: int(XI[o]) for name, o in _COUNTER_OFFSETS.items()}
        c["rejected"] = {s: c[f"rejected_{s}"] for s in ("sun", "mag", "gyro")}
        c["invalid"] = {s: c[f"invalid_{s}"] for s in ("sun", "mag", "gyro")}
        return c

    @property
    def noise_scale(self) -> np.ndarray:
        """Noise sigma in use over the configured one, ``[sun, mag, gyro]`` (1 unless
        ``tuning.adaptive``)."""
        return np.sqrt(self._xs("noise_var"))

    @property
    def rrw_scale(self) -> float:
        """Gyro rate random walk (its sigma) in use over the configured one (1 unless
        ``tuning.adaptive`` with the magnetometer bias estimated)."""
        return float(np.sqrt(self._X[STATE.offset("rrw_var")]))

    @property
    def qdy_scale(self) -> float:
        """Q_dy in use over the configured one (1 unless ``tuning.adaptive``)."""
        return float(self._X[STATE.offset("qdy_var")])

    def gyro_faults(self) -> tuple:
        """``(gyro_faults, gyro_spikes, gyro_bias_jumps, gyro_lost)`` counts, and the axes
        isolated now and whether the whole gyro is lost now: cheap enough for every step (the
        flight loop's FDIR reporting)."""
        XI = self._XI
        return (tuple(int(XI[o]) for o in _FAULT_OFFSETS),
                tuple(bool(XI[_STUCK + i]) for i in range(3)), bool(XI[_GYROLOST]))

    def last_nis(self, sensor: str) -> float:
        """The last NIS computed for ``sensor`` (``gyro``, ``mag``, ``sun``), fused or gated."""
        return float(self._X[STATE.offset(f"nis_{sensor}")])

    def gate(self, sensor: str) -> float:
        """The chi-square threshold the core gates a ``mag`` or ``sun`` sample's NIS against
        (2 dof at ``tuning.gate_prob``; a NIS above it is GATED). The gyro's test has as many
        dof as axes in use that step, so it has no single gate and is not offered here."""
        if sensor not in VECTOR_SENSORS:
            raise ValueError(f"gate of a vector sensor {VECTOR_SENSORS}, not {sensor!r}")
        return float(self._PV[_GATE2])

    def test_ratio(self, sensor: str) -> float:
        """The innovation test ratio of the last ``mag`` or ``sun`` sample tested (fused or
        gated): :meth:`last_nis` over :meth:`gate`, so above 1 means it was refused (the ratio
        MAVLink ``ESTIMATOR_STATUS`` carries, as PX4's ekf2 defines it). NaN before the first
        test and after :meth:`reset`."""
        return self.last_nis(sensor) / self.gate(sensor)

    @property
    def reinit_pending(self) -> bool:
        """The filter declared divergence (vector samples gated out ``diverge_consecutive``
        times in a row) and waits for the next consistent pair to re-initialise by TRIAD."""
        return bool(self._XI[I_PENDING])

    def estimate(self) -> Estimate:
        """The current estimate (copies; not the hot path)."""
        n = self.n
        XI = self._XI
        return Estimate(
            t_s=self.t_s, q_ib=self.q_ib, omega_B=self.omega_B, bias_B=self.bias_B,
            domega_B=self.domega_sum_B if n == 9 else np.full(3, np.nan),
            P=self.P, mode=self.mode, nis=float(self._X[X_STEPNIS]), nis_dof=int(XI[I_STEPDOF]),
            rejected=int(XI[I_STEPREJ]), fused=int(XI[I_STEPFUSED]))

    def write_row(self, out: np.ndarray) -> None:
        """The estimate row (:data:`ads.filters.layout.ROW`) into ``out`` (ROW.size floats).
        The size is checked here: the compiled core writes without bounds checks."""
        if out.ndim != 1 or out.shape[0] < ROW.size:
            raise ValueError(f"write_row needs a 1-D array of at least {ROW.size} floats, "
                             f"got shape {out.shape}")
        self._be.write_row(self._X, self._XI, self._Mc, out, 0)

    def __repr__(self) -> str:
        return (f"<AttitudeFilter {self.kind} ({self.backend}) mode={self.mode} n={self.n} "
                f"t={self.t_s:.3f}>")

