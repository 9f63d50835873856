"""Median cost of one predict+update step: the filter core (compiled and numpy) vs filterpy.

    python bench/bench_filter_step.py [--n 20000] [--baseline REV] [--generic] [--decompose]

What is timed, per step, through the filter's public API (:meth:`ads.filters.AttitudeFilter.
step`, the one entry the flight loop, ``ads estimate`` and replay use):

* 6-state (conventional): one call with a gyro and a sun sample: quaternion kinematics, Phi and
  Qd of the gyro-driven error state, P = Phi P Phi^T + Q, then the sun update (prediction, H,
  gate, Joseph update, reset), with every range check and the non-finite rollback.
* 9-state (dynamics-aided): one gyro sample (``propagate``, the same core entry as a one-sensor
  ``step``): RK4 of Euler's equation, kinematics, Phi and Qd of the 9-state, covariance, then the
  eq.-(7) gyro-minus-dynamics update (3 rows, gate, Joseph update, reset).
* ``+consider``: the same with the magnetometer-bias consider block (3 more covariance columns).
* filterpy ``ExtendedKalmanFilter(dim_x, 3)``: ``predict()`` + ``update(z, HJacobian, Hx)`` with
  F, Q, R, H precomputed constants (filterpy does *less*: no Jacobian evaluation, no nonlinear
  propagation, no gate).

Ours and filterpy run in the same process, interleaved in blocks; the script prints each median
and the ratio filterpy / ours, for the compiled core (Numba, the [fast] extra) and the numpy
path (what a board without Numba runs) when both are available. ``--baseline REV`` also runs
this benchmark as it was at revision REV (its own filters, its own script, same machine, same
session) and prints its ratios beside.
"""

from __future__ import annotations

import argparse
import re
import statistics
import time

import numpy as np

CASES = ("6-state", "9-state", "6+consider", "9+consider")


def time_calls(fn, n: int) -> list[float]:
    out = []
    clock = time.perf_counter_ns
    for _ in range(n):
        t0 = clock()
        fn()
        out.append((clock() - t0) * 1e-3)
    return out


def ours(case: str, backend: str):
    from ads.config import suite
    from ads.filters import FilterTuning, make_filter
    from ads.rotations import random_quat, rotate_inverse

    name = "conventional" if case.startswith("6") else "dynamics"
    consider = case.endswith("consider")
    rng = np.random.default_rng(0)
    f = make_filter(name, FilterTuning.from_suite(suite("default", gyro=10),
                                                  consider_mag_bias=consider), backend=backend)
    q0 = random_quat(rng)
    g0 = np.array([0.01, -0.02, 0.015])
    f.propagate(0.0, g0)
    f.initialize(0.0, q0)
    sun_I = np.array([1.0, 0.2, 0.1]) / np.linalg.norm([1.0, 0.2, 0.1])
    noise = rng.normal(size=(1 << 12, 3)) * 1e-4
    gyro = [g0 + n for n in noise]
    sun = [rotate_inverse(q0, sun_I) + n * 0.1 for n in noise]
    st = {"t": 0.0, "k": 0}
    step = f.step

    def step6():
        st["t"] += 0.1
        k = st["k"] = (st["k"] + 1) & 0xFFF
        step(st["t"], gyro_B=gyro[k], sun_B=sun[k], sun_I=sun_I)

    propagate = f.propagate

    def step9():
        st["t"] += 0.1
        k = st["k"] = (st["k"] + 1) & 0xFFF
        propagate(st["t"], gyro[k])

    fn = step6 if name == "conventional" else step9
    fn.filter = f
    return fn


def filterpy_step(dim_x: int):
    from filterpy.kalman import ExtendedKalmanFilter

    rng = np.random.default_rng(1)
    ekf = ExtendedKalmanFilter(dim_x, 3)
    A = rng.normal(size=(dim_x, dim_x))
    ekf.P = A @ A.T * 1e-4 + np.eye(dim_x) * 1e-6
    ekf.F = np.eye(dim_x) + 0.01 * rng.normal(size=(dim_x, dim_x))
    ekf.Q = np.eye(dim_x) * 1e-8
    ekf.R = np.eye(3) * 1e-6
    H = np.zeros((3, dim_x))
    H[:, :3] = np.eye(3)
    z = np.zeros(3)

    def HJ(x):
        return H

    def Hx(x):
        return H @ x

    def step():
        ekf.predict()
        ekf.update(z, HJ, Hx)

    return step


def measure(backend: str, n: int) -> dict:
    cases = {c: (ours(c, backend), filterpy_step(6 if c.startswith("6") else 9)) for c in CASES}
    for a, b in cases.values():      # warm-up (caches, branch predictors)
        for _ in range(200):
            a()
            b()
    blocks = 5
    res = {c: ([], []) for c in cases}
    for _ in range(blocks):
        for c, (a, b) in cases.items():
            res[c][0].extend(time_calls(a, n // blocks))
            res[c][1].extend(time_calls(b, n // blocks))
    return {c: (statistics.median(a), statistics.median(b)) for c, (a, b) in res.items()}


#: the core's primitives replaced by no-ops for --decompose: the gain says "fused, NIS 1", the
#: correction is zero (the flow through the core is that of a fused sample, as on this data)
_NOOPS = {"la_sandwich": lambda M, XI: None, "la_gain": lambda M, XI, k: 1.0,
          "la_solve_dx": lambda M, XI, k, D: [0.0] * 15, "la_dx": lambda M, D: [0.0] * 15,
          "la_joseph": lambda M, XI, k: None, "la_checkpoint": lambda X, XI, M: None,
          "la_state_finite": lambda X, XI, M: True, "la_zero_rows": lambda M, w, k, XI: None}


def decompose(n: int) -> dict:
    """``{case: (whole_us, interpreted_us, filterpy_us)}`` of the numpy path: the whole step,
    and the step with every numpy primitive replaced by a no-op (what the interpreted scalar
    code costs alone: the core's functions look the primitives up at each call), interleaved
    with filterpy in one run."""
    from ads.filters import core

    real = {k: getattr(core, k) for k in _NOOPS}

    def primitives(table):
        for k, v in table.items():
            setattr(core, k, v)

    whole = {c: ours(c, "numpy") for c in CASES}
    alone = {c: ours(c, "numpy") for c in CASES}
    fp = {c: filterpy_step(6 if c.startswith("6") else 9) for c in CASES}
    res = {c: ([], [], []) for c in CASES}
    try:
        for rnd in range(6):          # round 0: warm-up, not kept
            for c in CASES:
                for i, fns in enumerate((whole, alone, fp)):
                    primitives(_NOOPS if fns is alone else real)
                    t = time_calls(fns[c], 200 if rnd == 0 else n // 5)
                    if rnd:
                        res[c][i].extend(t)
    finally:
        primitives(real)
    for c in CASES:
        # the no-op gain fuses every sample; the real one gates a few at the start (the data's
        # gyro says 0.02 rad/s, its sun a fixed attitude, until the bias is learnt): medians
        # compare the same (fused) step while the gated share stays small
        cw = whole[c].filter.counters
        gated = sum(cw["rejected"].values()) / max(1, cw["fused"] + sum(cw["rejected"].values()))
        if cw["numeric"] or gated > 0.2:
            raise SystemExit(f"--decompose: {c}: {100 * gated:.0f} % of the real step's updates "
                             "gated out: the median would not be the no-op core's (fused) path")
    return {c: tuple(statistics.median(x) for x in res[c]) for c in CASES}


def parse_baseline(text: str) -> dict:
    """``{case: (ours_us, filterpy_us)}`` from the table this script (any revision) prints."""
    out = {}
    for line in text.splitlines():
        m = re.match(r"\s*(6-state|9-state|6\+consider|9\+consider)\s+([\d.]+)\s+([\d.]+)", line)
        if m:
            out[m.group(1)] = (float(m.group(2)), float(m.group(3)))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000, help="steps per measurement (default 20000)")
    ap.add_argument("--baseline", metavar="REV", default=None,
                    help="also run this benchmark at git revision REV and print it beside")
    ap.add_argument("--generic", action="store_true", help="the numpy path only")
    ap.add_argument("--decompose", action="store_true",
                    help="also split the numpy path's step into its interpreted code alone "
                         "(every numpy primitive a no-op) and the primitives")
    args = ap.parse_args(argv)
    from ads.filters import backend as fb

    backends = ["numpy"] if args.generic else list(fb.available())
    if "compiled" in backends:
        from ads.filters import warm_up

        warm_up()
    results = {be: measure(be, args.n if be == "compiled" else max(2000, args.n // 5))
               for be in backends}
    base = {}
    if args.baseline:
        import baseline as bl      # bench/baseline.py (the script's own directory is on sys.path)

        base["compiled"] = parse_baseline(bl.run(args.baseline, "bench_filter_step.py",
                                                 ["--n", str(args.n)]))
        base["numpy"] = parse_baseline(bl.run(args.baseline, "bench_filter_step.py",
                                              ["--n", str(max(2000, args.n // 5)), "--generic"]))
    for be, res in results.items():
        label = {"compiled": "compiled core (Numba)", "numpy": "numpy path (no Numba)"}[be]
        print(f"{label}: median microseconds per predict+update step")
        head = f"{'':12s}{'ours':>10s}{'filterpy':>10s}{'ratio':>8s}"
        if base.get(be):
            head += f"   | {args.baseline}: {'ours':>8s}{'filterpy':>10s}{'ratio':>8s}"
        print(head)
        for c, (a, b) in res.items():
            line = f"{c:12s}{a:10.2f}{b:10.2f}{b / a:7.2f}x"
            if base.get(be) and c in base[be]:
                oa, ob = base[be][c]
                line += f"   | {'':>{len(args.baseline) + 1}s} {oa:8.2f}{ob:10.2f}{ob / oa:7.2f}x"
            print(line)
        print()
    if args.decompose:
        print("numpy path, where the time goes: median microseconds per step")
        print(f"{'':12s}{'whole':>10s}{'interp.':>10s}{'numpy':>10s}{'filterpy':>10s}"
              f"{'interp./filterpy':>18s}")
        for c, (w, a, f) in decompose(max(2000, args.n // 5)).items():
            print(f"{c:12s}{w:10.2f}{a:10.2f}{w - a:10.2f}{f:10.2f}{a / f:17.2f}x")
        print("(interp.: the step with every numpy primitive a no-op, the same path through the "
              "core; numpy: whole - interp.)")
        print()
    import os

    print(f"(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores: absolute figures "
          f"move with the machine, the ratios are measured in one run)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
