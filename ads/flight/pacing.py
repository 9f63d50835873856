"""Telemetry pacing in wall time: never more than 1.5x the configured rates in any 1 s.

The estimate and status telemetry run on grids of *sensor* time (``link.rates_hz``), so that every
simulated second is covered equally at any speed-up. When sensor time runs faster than usual
through the loop (a backlog processed after the loop was starved of CPU or stopped; a start-up
with buffered frames), a pure sensor-time schedule sends a burst: the issue that asked for this
saw about 3x the nominal packet rate for seconds after a stall, and a stock MAVProxy with default
socket buffers lost part of it.

So each stream passes through a token bucket in wall time. Its nominal rate is the configured
rate times the expected speed of sensor time over wall time: 1 in flight, a simulation's
speed-up (``ads fly --speed``, which ``ads demo`` sets), or, with ``auto``, the speed measured
from the arrivals: the sensor time that *arrived* (newest sample time minus the first) over the
wall time since the first arrival (at least 1 s, so that a first batch cannot claim a huge
speed; so in the first second at a speed-up ``auto`` holds back some estimates). Arrival, not
processing: a backlog the loop works through quickly does not raise it. The bucket refills at 1.2x that rate and
holds 0.3 s of it (at least one message), so that in any 1 s window a stream sends at most
1.5x its nominal count; the nominal flow itself (with its jitter) passes untouched.

A message the bucket refuses is not sent and is counted (:attr:`Pacer.held`); the estimate and
status records are cumulative, so the next one that goes carries everything.
"""

from __future__ import annotations

import math

REFILL = 1.2      # bucket refill / nominal rate
BURST_S = 0.3     # bucket size, in seconds of the nominal rate
SPEED_MIN_WALL_S = 1.0


class SensorSpeed:
    """Sensor time per wall time of the arrivals since the first (module docstring)."""

    __slots__ = ("t0", "w0", "t_new")

    def __init__(self):
        self.t0 = math.nan
        self.w0 = math.nan
        self.t_new = -math.inf

    def arrived(self, t_s: float, wall_s: float) -> None:
        if self.t0 != self.t0:
            self.t0, self.w0 = t_s, wall_s
        if t_s > self.t_new:
            self.t_new = t_s

    def speed(self, wall_s: float) -> float:
        if self.t0 != self.t0:
            return 1.0
        span = self.t_new - self.t0
        return max(span / max(wall_s - self.w0, SPEED_MIN_WALL_S), 0.0)


class Pacer:
    """One stream's token bucket (module docstring); ``rate_hz`` is per second of sensor time."""

    __slots__ = ("rate_hz", "tokens", "wall", "held", "sent")

    def __init__(self, rate_hz: float):
        self.rate_hz = float(rate_hz)
        self.tokens = 1.0
        self.wall = math.nan
        self.held = 0
        self.sent = 0

    def admit(self, wall_s: float, speed: float) -> bool:
        """Take one token if there is one (True: send now); else count the message held back."""
        nominal = self.rate_hz * max(speed, 0.0)
        cap = max(BURST_S * nominal, 1.0)
        if self.wall == self.wall:
            self.tokens = min(cap, self.tokens + REFILL * nominal * max(wall_s - self.wall, 0.0))
        else:
            self.tokens = min(cap, self.tokens)
        self.wall = wall_s
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            self.sent += 1
            return True
        self.held += 1
        return False
