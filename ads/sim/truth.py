"""The truth simulator: rigid-body attitude, environment and sensors, vectorised over runs.

Dynamics
--------
Euler's equation with the diagonal J of paper eq. (9) and quaternion kinematics::

    J omega_dot = -omega x J omega + tau_d + tau_c          (eq. 8)
    q_ib_dot    = 1/2 q_ib (x) [0, omega_B]

integrated with classical fixed-step RK4. The base step is the gyro period (the output grid);
it is split into ``ceil(dt / max_step_s)`` equal RK4 steps (0.05 s for every built-in scenario:
at 2 deg/s the local error is ~(omega h)^5 ~ 1e-15 rad, far below everything measured). The
quaternion is renormalised after every RK4 step. The state is laid out ``(7, N)`` (components by
rows, runs by columns) so each operation is one numpy call over all runs: the single run is the
N = 1 case of the same code, and the per-run arithmetic is elementwise, hence identical.

Disturbance
-----------
* ``sinusoid`` (paper sec. 4.1, magnetic only): ``tau u_B sin(2 pi f t + phi)``, with ``u_B`` a
  unit direction fixed in the body and ``phi`` a phase, both drawn per run (uniform on the sphere
  and on [0, 2 pi)). The paper says neither; a fixed random direction and phase per run make the
  100-run ensemble average over them instead of favouring one axis (the inertia is not
  isotropic, so a fixed axis would change the result).
* ``physical``: gravity gradient, a residual dipole of strength D (Table 2) in a random body
  direction per run, drag and solar pressure (:mod:`ads.models.disturbance`), evaluated at the
  start of each base step from the state and the environment there, and held over the step
  (zero-order hold, <= 0.05 s). The recorded ``tau_B`` is exactly the torque that acted. The
  hold changes the torque history by ~|tau| omega dt / 2 ~ 1e-10 N m (0.1 % of it), far inside
  the physical models' own uncertainty (constant density, flat-plate areas); evaluating it at
  every RK4 stage cost 20x more time for nothing measurable.
* ``none``: torque-free (tests: angular momentum and energy are conserved).

Randomness
----------
Run ``i`` of ``seeds`` draws everything from the children of ``SeedSequence(seeds[i]).spawn(4)``
(init, gyro, mag, sun; an int seed or a ``SeedSequence`` is accepted, and a ``SeedSequence`` is
not mutated). The init generator draws, in this order: the initial attitude (uniform), the rate
direction, the gyro turn-on bias, the magnetometer hard-iron bias, the disturbance direction,
its phase, the residual dipole direction. The sensor generators draw one block per chunk, time
major, so any chunking (and the batched, single-run and streaming forms) gives the same numbers.

APIs
----
* :func:`simulate` ``(scenario, seed) -> SimResult`` and :func:`simulate_batch`
  ``(scenario, seeds) -> SimResult`` with a leading run axis.
* :func:`iter_chunks` ``(scenario, seeds, chunk_s)``: the same, chunk by chunk (constant memory;
  ``ads simulate`` writes its log this way).
* :func:`sample_stream` ``(scenario, seed)``: an iterator of time-ordered
  :class:`ads.samples.Sample` and :class:`ads.samples.TruthSample` (see its docstring).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterator, Sequence

import numpy as np

from ads.config import DEG, SNUSAT1, suite
from ads.models.disturbance import (TABLE2, drag_force, gravity_gradient_B, magnetic_B,
                                    srp_force, surface_torque_B)
from ads.models.environment import Environment
from ads.models.sensors import GyroModel, MagModel, SunHeads, combine_sun_heads
from ads.rotations import random_quat, rotate_inverse
from ads.samples import Sample, SensorKind, TruthSample
from ads.sim.scenarios import SUN_FACES_ALL, Scenario, get_scenario

__all__ = ["SimResult", "simulate", "simulate_batch", "iter_chunks", "sample_stream"]



@dataclass
class SimResult:
    """Simulator output on the base (gyro) time grid.

    Per-run arrays have shape ``(K, ...)`` from :func:`simulate` and ``(N, K, ...)`` from
    :func:`simulate_batch`; ``t`` is always ``(K,)``. Environment arrays shared by the runs
    (``sun_I``, ``mag_I``, ``eclipse``, ``r_I``, ``v_I``) are broadcast views in the batch.

    The grid is ``t_k = k / gyro_hz`` for ``k = 0 .. round(duration_s * gyro_hz) - 1``.
    Fields: ``t`` (s); ``gyro_B`` (rad/s); ``mag_B`` (T, NaN on rows without a magnetometer
    sample); ``sun_B`` (unit, :func:`combine_sun_heads`, NaN without a valid sun sample);
    ``sun_heads_B`` (per head, ``(..., K, H, 3)``, only when requested); ``sun_I`` (unit, ECI);
    ``mag_I`` (T, ECI); ``q_ib``; ``omega_B`` (rad/s); ``eclipse`` (bool: geometric eclipse or
    sun declared lost); ``bias_B`` (true gyro bias, rad/s); ``tau_B`` (disturbance torque,
    N m); ``r_I``/``v_I`` (m, m/s); ``mag_bias_B`` (hard-iron, T, ``(..., 3)``);
    ``mag_row``/``sun_row`` (``(K,)`` bool: rows with a sample of that sensor).
    """

    t: np.ndarray
    gyro_B: np.ndarray
    mag_B: np.ndarray
    sun_B: np.ndarray
    sun_I: np.ndarray
    mag_I: np.ndarray
    q_ib: np.ndarray
    omega_B: np.ndarray
    eclipse: np.ndarray
    bias_B: np.ndarray
    tau_B: np.ndarray
    r_I: np.ndarray
    v_I: np.ndarray
    mag_bias_B: np.ndarray
    mag_row: np.ndarray
    sun_row: np.ndarray
    scenario: Scenario
    seeds: list
    sun_heads_B: np.ndarray | None = None


def _children(seed) -> list[np.random.Generator]:
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    kids = [np.random.SeedSequence(ss.entropy, spawn_key=tuple(ss.spawn_key) + (i,),
                                   pool_size=ss.pool_size) for i in range(4)]
    return [np.random.default_rng(k) for k in kids]


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


class _Engine:
    """State and generators of N runs; :meth:`chunk` advances all of them by K base steps."""

    def __init__(self, scenario: Scenario, seeds: Sequence, keep_heads: bool = False):
        scn = scenario.resolve()
        self.scn = scn
        self.seeds = list(seeds)
        self.N = len(self.seeds)
        if self.N == 0:
            raise ValueError("no seeds given")
        s = suite(scn.grade, gyro=scn.gyro_hz, mag=scn.mag_hz, sun=scn.sun_hz)
        self.gyro = GyroModel(s.gyro, scn.gyro_hz)
        self.mag = MagModel(s.mag, scn.mag_hz)
        faces = SUN_FACES_ALL if scn.sun_faces == "all" else s.sun.faces_B
        self.sun = SunHeads(s.sun, scn.sun_hz, faces_B=faces)
        self.env = Environment(scn.epoch, scn.tle or scn.orbit, field=scn.field,
                               eclipse=scn.eclipse_model)
        self.J = np.asarray(SNUSAT1.J_kg_m2, dtype=float)
        Jx, Jy, Jz = self.J
        self._euler_c = np.array([(Jy - Jz) / Jx, (Jz - Jx) / Jy, (Jx - Jy) / Jz])[:, None]
        self._J_inv = (1.0 / self.J)[:, None]
        self.keep_heads = keep_heads
        self.K_total = int(round(scn.duration_s * scn.gyro_hz))
        self.dt = 1.0 / scn.gyro_hz
        self.n_sub = max(1, int(math.ceil(self.dt / scn.max_step_s - 1e-9)))
        self.h = self.dt / self.n_sub
        self.m_every = int(round(scn.gyro_hz / scn.mag_hz))
        self.s_every = int(round(scn.gyro_hz / scn.sun_hz))
        self.control = np.asarray(scn.control_Nm, dtype=float).reshape(3, 1)

        self.rngs = [_children(sd) for sd in self.seeds]
        y = np.empty((7, self.N))
        self.bias = np.empty((self.N, 3))
        self.mag_bias = np.empty((self.N, 3))
        self.u = np.empty((3, self.N))
        self.phase = np.empty(self.N)
        self.m_dip = np.empty((3, self.N))
        for i, (r_init, _, _, _) in enumerate(self.rngs):
            y[:4, i] = random_quat(r_init)
            y[4:, i] = scn.omega0_deg_s * DEG * _unit(r_init.standard_normal(3))
            self.bias[i] = self.gyro.turn_on_bias(r_init)
            self.mag_bias[i] = self.mag.hard_iron(r_init)
            self.u[:, i] = _unit(r_init.standard_normal(3))
            self.phase[i] = r_init.uniform(0.0, 2.0 * math.pi)
            self.m_dip[:, i] = scn.dipole_A_m2 * _unit(r_init.standard_normal(3))
        self.y = y
        self.k = 0

    # -- dynamics ---------------------------------------------------------------------------
    def _sinusoid(self, t: float) -> np.ndarray:
        scn = self.scn
        return (scn.tau_Nm * np.sin(2.0 * math.pi * scn.dist_freq_hz * t + self.phase)) * self.u

    def _physical_env(self, env) -> dict:
        """The attitude-independent part of the physical torques for a chunk, ``(K, ...)``."""
        R = np.linalg.norm(env.r_I, axis=-1)
        V = np.linalg.norm(env.v_I, axis=-1)
        # drag and solar pressure both act at the centre of pressure: one ECI force vector
        F_I = drag_force(env.v_I / V[:, None], TABLE2, V) + srp_force(env.sun_I, env.lit, TABLE2)
        # (K, 3 vectors, 3): position direction, field, surface force, rotated together below
        vecs = np.stack([env.r_I / R[:, None], env.mag_I, F_I], axis=1)
        return {"R": R, "vecs": vecs}

    def _physical(self, y: np.ndarray, pe: dict, j: int) -> np.ndarray:
        """The four physical torques (3, N) at the state ``y`` and environment row ``j``."""
        body = rotate_inverse(y[:4].T[:, None, :], pe["vecs"][j][None, :, :])   # (N, 3, 3)
        tau = (gravity_gradient_B(body[:, 0], pe["R"][j], self.J)
               + magnetic_B(self.m_dip.T, body[:, 1])
               + surface_torque_B(body[:, 2], TABLE2))
        return np.ascontiguousarray(tau.T)

    # q_dot = 1/2 Xi(q) omega, Xi(q) = [[-q1,-q2,-q3],[q0,-q3,q2],[q3,q0,-q1],[-q2,q1,q0]]
    # (the matrix form of 1/2 q (x) [0, omega]), built by one gather: fewer numpy calls per step.
    _XI_IDX = np.array([[1, 2, 3], [0, 3, 2], [3, 0, 1], [2, 1, 0]])
    _XI_SGN = 0.5 * np.array([[-1, -1, -1], [1, -1, 1], [1, 1, -1], [-1, 1, 1.0]])[:, :, None]

    def _deriv(self, y: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """d/dt of the (7, N) state under the (3, N) total torque (eq. 8 + kinematics)."""
        w = y[4:]
        d = np.empty_like(y)
        d[:4] = np.einsum("ijn,jn->in", self._XI_SGN * y[:4][self._XI_IDX], w)
        # Euler, J diagonal: w_dot_x = ((Jy - Jz) w_y w_z + tau_x) / Jx, and cyclic.
        d[4:] = self._euler_c * w[[1, 2, 0]] * w[[2, 0, 1]] + self._J_inv * tau
        return d

    def _rk4(self, t: float, y: np.ndarray, h: float, tau_hold) -> np.ndarray:
        if tau_hold is None:
            t0, t1, t2 = self._sinusoid(t), self._sinusoid(t + 0.5 * h), self._sinusoid(t + h)
            t0 += self.control
            t1 += self.control
            t2 += self.control
        else:
            t0 = t1 = t2 = tau_hold + self.control
        k1 = self._deriv(y, t0)
        k2 = self._deriv(y + (0.5 * h) * k1, t1)
        k3 = self._deriv(y + (0.5 * h) * k2, t1)
        k4 = self._deriv(y + h * k3, t2)
        y = y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        y[:4] /= np.sqrt(np.sum(y[:4] * y[:4], axis=0))
        return y

    # -- one chunk --------------------------------------------------------------------------
    def chunk(self, K: int) -> dict:
        K = min(K, self.K_total - self.k)
        if K <= 0:
            raise ValueError("the simulation is complete: no rows left")
        scn = self.scn
        idx = self.k + np.arange(K)
        t = idx / scn.gyro_hz
        env = self.env.at(t)
        lost = np.zeros(K, dtype=bool) if scn.sun_lost_after_s is None else t >= scn.sun_lost_after_s
        eclipse = env.eclipse | lost
        sensor_lit = ~eclipse

        states = np.empty((K, 7, self.N))
        taus = np.empty((K, 3, self.N))
        mode = scn.disturbance
        zero = np.zeros((3, self.N))
        pe = self._physical_env(env) if mode == "physical" else None
        y = self.y
        for j in range(K):
            tj = float(t[j])
            states[j] = y
            if mode == "physical":
                tau_hold = self._physical(y, pe, j)      # held over the base step (module doc)
                taus[j] = tau_hold
            elif mode == "none":
                tau_hold = taus[j] = zero
            else:
                tau_hold = None                          # the sinusoid at every RK4 stage
                taus[j] = self._sinusoid(tj)
            for m in range(self.n_sub):
                y = self._rk4(tj + m * self.h, y, self.h, tau_hold)
        self.y = y
        self.k += K

        q_ib = np.ascontiguousarray(states[:, :4, :].transpose(2, 0, 1))   # (N, K, 4)
        omega_B = np.ascontiguousarray(states[:, 4:, :].transpose(2, 0, 1))
        tau_B = np.ascontiguousarray(taus.transpose(2, 0, 1))

        zg = np.stack([self.gyro.draw(r[1], K) for r in self.rngs])          # (N, K, 2, 3)
        gyro_B, bias_B, self.bias = self.gyro.measure(omega_B, self.bias, zg)

        mag_row = idx % self.m_every == 0
        sun_row = idx % self.s_every == 0
        mi = np.flatnonzero(mag_row)
        si = np.flatnonzero(sun_row)
        mag_B = np.full((self.N, K, 3), np.nan)
        if mi.size:
            zm = np.stack([self.mag.draw(r[2], mi.size) for r in self.rngs])
            mag_B[:, mi] = self.mag.measure(env.mag_I[mi], q_ib[:, mi], self.mag_bias, zm)
        H = self.sun.n_heads
        sun_B = np.full((self.N, K, 3), np.nan)
        heads = valid = None
        if self.keep_heads:
            heads = np.full((self.N, K, H, 3), np.nan)
            valid = np.zeros((self.N, K, H), dtype=bool)
        if si.size:
            zs = np.stack([self.sun.draw(r[3], si.size) for r in self.rngs])
            h_rows, v_rows = self.sun.measure(env.sun_I[si], q_ib[:, si], sensor_lit[si], zs)
            sun_B[:, si] = combine_sun_heads(h_rows, v_rows)
            if self.keep_heads:
                heads[:, si], valid[:, si] = h_rows, v_rows
        return dict(t=t, gyro_B=gyro_B, mag_B=mag_B, sun_B=sun_B, sun_heads_B=heads,
                    sun_valid=valid, sun_I=env.sun_I, mag_I=env.mag_I, q_ib=q_ib,
                    omega_B=omega_B, eclipse=eclipse, bias_B=bias_B, tau_B=tau_B,
                    r_I=env.r_I, v_I=env.v_I, mag_row=mag_row, sun_row=sun_row)

    def chunks(self, rows: int) -> Iterator[dict]:
        """Chunks of ``rows`` base steps; the scenario's sensor faults (ads.sim.stress) written
        into their measurements."""
        faults = None
        if self.scn.faults != "none":
            from ads.sim.stress import SCHEDULES, apply_chunk

            faults, state = SCHEDULES[self.scn.faults], {}
        while self.k < self.K_total:
            c = self.chunk(rows)
            if faults:
                apply_chunk(c, faults, state)
            yield c


def _resolve(scenario) -> Scenario:
    if isinstance(scenario, str):
        return get_scenario(scenario)
    return scenario.resolve()


def iter_chunks(scenario, seeds: Sequence, chunk_s: float = 100.0,
                keep_heads: bool = False) -> Iterator[dict]:
    """Chunks of the simulation of runs ``seeds`` as dicts of arrays (run axis first).

    Keys as :class:`SimResult` fields plus ``sun_valid`` (``(N, K, H)``); ``sun_heads_B`` and
    ``sun_valid`` are None unless ``keep_heads``. Memory is bounded by one chunk of ``chunk_s``
    seconds.
    """
    eng = _Engine(_resolve(scenario), seeds, keep_heads)
    rows = max(1, int(round(chunk_s * eng.scn.gyro_hz)))
    for c in eng.chunks(rows):
        c["engine"] = eng
        yield c


_PER_RUN = ("gyro_B", "mag_B", "sun_B", "q_ib", "omega_B", "bias_B", "tau_B")
_SHARED = ("sun_I", "mag_I", "eclipse", "r_I", "v_I", "mag_row", "sun_row")


def simulate_batch(scenario, seeds: Sequence, keep_heads: bool = False,
                   chunk_s: float = 100.0) -> SimResult:
    """Simulate runs ``seeds`` together; arrays ``(N, K, ...)`` (see :class:`SimResult`)."""
    eng = _Engine(_resolve(scenario), seeds, keep_heads)
    rows = max(1, int(round(chunk_s * eng.scn.gyro_hz)))
    N, K = eng.N, eng.K_total
    cat: dict = {}
    shared: dict = {}
    heads = None
    t = np.empty(K)
    for c in eng.chunks(rows):          # fill preallocated arrays: no second copy of the run
        k0, k1 = eng.k - c["t"].shape[0], eng.k
        if not cat:
            cat = {f: np.empty((N, K) + c[f].shape[2:], c[f].dtype) for f in _PER_RUN}
            shared = {f: np.empty((K,) + c[f].shape[1:], c[f].dtype) for f in _SHARED}
            if keep_heads:
                heads = np.empty((N, K) + c["sun_heads_B"].shape[2:])
        for f in _PER_RUN:
            cat[f][:, k0:k1] = c[f]
        for f in _SHARED:
            shared[f][k0:k1] = c[f]
        if keep_heads:
            heads[:, k0:k1] = c["sun_heads_B"]
        t[k0:k1] = c["t"]
    res = SimResult(
        t=t,
        sun_I=np.broadcast_to(shared["sun_I"], (N,) + shared["sun_I"].shape),
        mag_I=np.broadcast_to(shared["mag_I"], (N,) + shared["mag_I"].shape),
        eclipse=np.broadcast_to(shared["eclipse"], (N,) + shared["eclipse"].shape),
        r_I=np.broadcast_to(shared["r_I"], (N,) + shared["r_I"].shape),
        v_I=np.broadcast_to(shared["v_I"], (N,) + shared["v_I"].shape),
        mag_row=shared["mag_row"], sun_row=shared["sun_row"],
        mag_bias_B=eng.mag_bias.copy(), scenario=eng.scn, seeds=list(seeds),
        sun_heads_B=heads, **cat)
    return res


def simulate(scenario, seed=0, keep_heads: bool = True) -> SimResult:
    """Simulate one run: the N = 1 case of :func:`simulate_batch`, arrays ``(K, ...)``."""
    b = simulate_batch(scenario, [seed], keep_heads=keep_heads)
    out = {}
    for f in ("gyro_B", "mag_B", "sun_B", "q_ib", "omega_B", "bias_B", "tau_B", "sun_I",
              "mag_I", "eclipse", "r_I", "v_I", "mag_bias_B"):
        out[f] = np.ascontiguousarray(getattr(b, f)[0])
    heads = None if b.sun_heads_B is None else b.sun_heads_B[0]
    return SimResult(t=b.t, mag_row=b.mag_row, sun_row=b.sun_row, scenario=b.scenario,
                     seeds=b.seeds, sun_heads_B=heads, **out)


def sample_stream(scenario, seed=0, chunk_s: float = 10.0,
                  truth: bool = True) -> Iterator[Sample | TruthSample]:
    """The simulated sensors as a time-ordered stream of samples, generated incrementally.

    For each base (gyro) time step, in this order: a :class:`TruthSample` (if ``truth``), the
    gyro :class:`Sample`, the magnetometer sample on its rows, then one sun sample per head
    (``sensor_id`` = head index into the scenario's faces) on sun rows. A sun head that does not
    see the sun (outside its field of view, eclipse, or sun declared lost) still reports, with
    ``valid=False`` and a NaN value, as a real head sends a "no sun" frame. ``seq`` counts each
    sensor's (each head's) samples from 0. Values are exactly those of :func:`simulate` for the
    same scenario and seed.

    Nothing is precomputed: ``chunk_s`` seconds (default 10) are simulated at a time, so a day
    long stream holds one chunk in memory. The stream carries no wall-clock pacing: the consumer
    (a simulated sensor head) sleeps until each ``t_s`` if it wants real time.
    """
    seq_g = seq_m = 0
    seq_s: list[int] | None = None
    for c in iter_chunks(scenario, [seed], chunk_s=chunk_s, keep_heads=True):
        K = c["t"].shape[0]
        if seq_s is None:
            seq_s = [0] * c["sun_heads_B"].shape[2]
        for j in range(K):
            t = float(c["t"][j])
            if truth:
                yield TruthSample(t_s=t, q_ib=c["q_ib"][0, j].copy(), omega_B=c["omega_B"][0, j].copy(),
                                  eclipse=bool(c["eclipse"][j]), sun_I=c["sun_I"][j].copy(),
                                  mag_I=c["mag_I"][j].copy(), bias_B=c["bias_B"][0, j].copy(),
                                  tau_B=c["tau_B"][0, j].copy())
            yield Sample(SensorKind.GYRO, t, c["gyro_B"][0, j].copy(), True, 0, seq_g)
            seq_g += 1
            if c["mag_row"][j]:
                yield Sample(SensorKind.MAG, t, c["mag_B"][0, j].copy(), True, 0, seq_m)
                seq_m += 1
            if c["sun_row"][j]:
                for h in range(len(seq_s)):
                    ok = bool(c["sun_valid"][0, j, h])
                    yield Sample(SensorKind.SUN, t, c["sun_heads_B"][0, j, h].copy(), ok, h,
                                 seq_s[h])
                    seq_s[h] += 1
