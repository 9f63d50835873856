"""Sensor faults at stated times, applied to a simulated run (the ``stress`` scenario).

The ``stress`` scenario is the ``pass`` scenario (900 s: 120 s of sun, then eclipse; 20 Hz gyro,
10 Hz magnetometer and sun) with the faults of :data:`STRESS` written into its measurements
(the truth is untouched). The faults are written per simulation chunk, so
:func:`ads.sim.truth.simulate`, ``simulate_batch`` and ``ads simulate`` (the sensor-log CSV) all
carry them; the per-head sun samples of ``ads sim`` do not (its heads have their own fault
injection, ``drivers/faults.py``). Each fault is ``(name, t_start_s, t_end_s)``; a one-sample fault acts
on the first sample at or after ``t_start_s``. What each does to the measurements:

========================  =====================================================================
``sun-dropout``           no sun sample (NaN: the heads see nothing)
``sun-wrong-valid``       the sun vector rotated by 40 deg about a body axis, flagged valid
``mag-dropout``           no magnetometer sample (NaN)
``mag-nan``               one magnetometer sample NaN
``mag-spike``             one magnetometer sample with +50 uT on x
``gyro-nan``              one gyro sample NaN
``gyro-stuck``            the gyro's y axis frozen at its value at the start
``gyro-spike``            one gyro sample with +0.5 rad/s on x
``gyro-bias-jump``        +0.5 deg/s on the gyro's z axis from then on
``gyro-lost``             the whole gyro NaN (lost)
========================  =====================================================================
"""

from __future__ import annotations

import math

import numpy as np

#: The schedule of the ``stress`` scenario: (fault, start s, end s).
STRESS: tuple = (
    ("sun-dropout", 20.0, 30.0),
    ("sun-wrong-valid", 45.0, 46.0),
    ("mag-dropout", 150.0, 170.0),
    ("mag-nan", 200.0, 200.0),
    ("mag-spike", 210.0, 210.0),
    ("gyro-nan", 250.0, 250.0),
    ("gyro-stuck", 300.0, 360.0),
    ("gyro-spike", 400.0, 400.0),
    ("gyro-bias-jump", 450.0, math.inf),
    ("gyro-lost", 600.0, 660.0),
)
SCHEDULES = {"none": (), "stress": STRESS}
KINDS = {"sun-dropout", "sun-wrong-valid", "mag-dropout", "mag-nan", "mag-spike", "gyro-nan",
         "gyro-stuck", "gyro-spike", "gyro-bias-jump", "gyro-lost"}


def _rows(t: np.ndarray, on: np.ndarray, a: float, b: float) -> np.ndarray:
    """Rows of ``t`` in ``[a, b)`` among ``on`` (``a == b``: the first such row at or after a)."""
    idx = np.flatnonzero(on & (t >= a) & ((t < b) if b > a else np.ones_like(on)))
    return idx[:1] if b <= a else idx


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def apply_chunk(c: dict, schedule, state: dict) -> None:
    """Write the faults of ``schedule`` into the measurements of one simulation chunk ``c``
    (arrays with the run axis first, keys as :class:`ads.sim.truth.SimResult` fields), in place.
    ``state`` carries what spans chunks (a stuck axis' held value): one dict per simulation."""
    t = np.asarray(c["t"])
    every = np.ones(t.size, dtype=bool)
    gyro, mag, sun = c["gyro_B"], c["mag_B"], c["sun_B"]
    for name, a, b in schedule:
        if name not in KINDS:
            raise ValueError(f"unknown sensor fault {name!r}; known: {sorted(KINDS)}")
        if b <= a:                       # one sample: the first at or after a, in one chunk only
            key = (name, a)
            on = {"mag-nan": c["mag_row"], "mag-spike": c["mag_row"]}.get(name, every)
            if key in state or not np.any(on & (t >= a)):
                continue
            state[key] = True
        if name == "sun-dropout":
            sun[:, _rows(t, c["sun_row"], a, b)] = np.nan
        elif name == "sun-wrong-valid":
            k = _rows(t, c["sun_row"], a, b)
            sun[:, k] = sun[:, k] @ _rot([0.0, 0.0, 1.0], math.radians(40.0)).T
        elif name in ("mag-dropout", "mag-nan"):
            mag[:, _rows(t, c["mag_row"], a, b)] = np.nan
        elif name == "mag-spike":
            mag[:, _rows(t, c["mag_row"], a, b), 0] += 50e-6
        elif name in ("gyro-nan", "gyro-lost"):
            gyro[:, _rows(t, every, a, b)] = np.nan
        elif name == "gyro-stuck":
            k = _rows(t, every, a, b)
            if k.size:
                held = state.setdefault(name, gyro[:, k[0], 1].copy())
                gyro[:, k, 1] = held[:, None]
        elif name == "gyro-spike":
            gyro[:, _rows(t, every, a, b), 0] += 0.5
        elif name == "gyro-bias-jump":
            gyro[:, _rows(t, every, a, b), 2] += math.radians(0.5)
