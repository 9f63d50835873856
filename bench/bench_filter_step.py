"""Median cost of one predict+update step: our 6- and 9-state filters vs filterpy's EKF.

    python bench/bench_filter_step.py [--n 20000]

What is timed, per step, through the filters' public API:

* 6-state (conventional): ``propagate(t, gyro)`` (quaternion kinematics, Phi and Qd of the
  gyro-driven error state, P = Phi P Phi^T + Q) + ``update_sun(t, sun_B, sun_I)`` (prediction,
  H, gate, Joseph update, reset).
* 9-state (dynamics-aided): ``propagate(t, gyro)`` (RK4 of Euler's equation, kinematics, Phi and
  Qd of the 9-state, covariance) including its eq.-(7) gyro-minus-dynamics update (3 rows,
  gate, Joseph, reset).
* ``+consider``: the same steps with the magnetometer-bias consider block on
  (``FilterTuning.consider_mag_bias``: 3 more columns of covariance propagated and updated).
* filterpy ``ExtendedKalmanFilter(dim_x, 3)``: ``predict()`` + ``update(z, HJacobian, Hx)`` with
  F, Q, R, H precomputed constants (so filterpy does *less* work: no Jacobian evaluation, no
  nonlinear propagation, no gate).

Both run in the same process, interleaved in blocks, and the script prints each median and the
ratio filterpy / ours. The filters use the compiled kernels (Numba, the [fast] extra) when
installed; ``--generic`` times the pure-numpy equations path instead.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np


def time_calls(fn, n: int) -> list[float]:
    out = []
    clock = time.perf_counter_ns
    for _ in range(n):
        t0 = clock()
        fn()
        out.append((clock() - t0) * 1e-3)
    return out


def ours(name: str, fast: bool, consider: bool = False):
    from ads.config import suite
    from ads.filters import FilterTuning, make_filter
    from ads.rotations import random_quat, rotate_inverse

    rng = np.random.default_rng(0)
    f = make_filter(name, FilterTuning.from_suite(suite("default", gyro=10), consider_mag_bias=consider),
                    fast=fast)
    q0 = random_quat(rng)
    f.propagate(0.0, np.array([0.01, -0.02, 0.015]))
    f.initialize(0.0, q0)
    sun_I = np.array([1.0, 0.2, 0.1]) / np.linalg.norm([1.0, 0.2, 0.1])
    state = {"t": 0.0}
    gyro = np.array([0.01, -0.02, 0.015])
    noise = rng.normal(size=(1 << 16, 3)) * 1e-4
    i = {"k": 0}

    def step6():
        state["t"] += 0.1
        k = i["k"] = (i["k"] + 1) & 0xFFFF
        f.propagate(state["t"], gyro + noise[k])
        f.update_sun(state["t"], rotate_inverse(f.q_ib, sun_I) + noise[k] * 0.1, sun_I)

    def step9():
        state["t"] += 0.1
        k = i["k"] = (i["k"] + 1) & 0xFFFF
        f.propagate(state["t"], f.omega_dy_B + f.bias_B + noise[k])

    return step6 if name == "conventional" else step9


def sun_vector_cost(fast: bool):
    """Not timed in the step: the sun update's rotate_inverse helper above (subtracted)."""
    from ads.rotations import rotate_inverse

    q = np.array([1.0, 0.0, 0.0, 0.0])
    v = np.array([1.0, 0.0, 0.0])
    noise = np.zeros(3)
    return lambda: rotate_inverse(q, v) + noise * 0.1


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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000, help="steps per measurement (default 20000)")
    ap.add_argument("--generic", action="store_true", help="time the numpy equations path")
    args = ap.parse_args(argv)
    fast = not args.generic
    from ads.filters import _kernels

    if fast and _kernels.load() is None:
        print("numba not installed: timing the numpy equations path (pip install -e '.[fast]')")
        fast = False
    cases = {
        "6-state": (ours("conventional", fast), filterpy_step(6)),
        "9-state": (ours("dynamics", fast), filterpy_step(9)),
        "6+consider": (ours("conventional", fast, True), filterpy_step(6)),
        "9+consider": (ours("dynamics", fast, True), filterpy_step(9)),
    }
    helper = sun_vector_cost(fast)
    blocks = 5
    res = {k: ([], []) for k in cases}
    for name, (a, b) in cases.items():       # warm-up (JIT, caches)
        for _ in range(200):
            a()
            b()
    helper_t = []
    for _ in range(blocks):
        for name, (a, b) in cases.items():
            res[name][0].extend(time_calls(a, args.n // blocks))
            res[name][1].extend(time_calls(b, args.n // blocks))
        helper_t.extend(time_calls(helper, args.n // blocks))
    h = statistics.median(helper_t)
    print(f"path: {'compiled kernels (numba)' if fast else 'numpy equations'}; "
          f"{args.n} steps each, median microseconds per predict+update step")
    print(f"{'':12s}{'ours':>10s}{'filterpy EKF':>15s}{'ratio':>9s}")
    for name, (a, b) in res.items():
        ma = statistics.median(a) - (h if name.startswith("6") else 0.0)
        mb = statistics.median(b)
        print(f"{name:12s}{ma:10.2f}{mb:15.2f}{mb / ma:8.1f}x")
    print(f"(6-state: the benchmark's own sun-vector synthesis, {h:.2f} us, is subtracted)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
