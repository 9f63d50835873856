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
processing: a backlog the loop works through quickly does not raise it. The bucket refills at
1.2x that rate and holds 0.05 s of it (at least one message; 0.2 s more while groups wait, as
the loop flushes only between reads), so that in any 1 s window a stream sends under 1.5x its
nominal count, a backlog drains at 1.2x, and the nominal flow
with its jitter passes untouched.

A message group (an estimate's four messages and its ADS_VECTORS; a status's) that finds no
token waits in the stream's queue and goes as tokens come, in order, with its own time stamps:
the ground gets every estimate, later. Counted: :attr:`Pacer.deferred`; a queue longer than
10 s of the nominal rate drops its oldest (:attr:`Pacer.dropped`).
"""

from __future__ import annotations

import math
from collections import deque

REFILL = 1.2      # bucket refill / nominal rate
BURST_S = 0.05    # bucket size, in seconds of the nominal rate
WAIT_S = 0.2      # while groups wait: tokens of at most this much wall time kept on top
#                   (1.2 + 0.05 + 1.2 * 0.2 < 1.5 nominal in any 1 s)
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
    """One stream's token bucket with a queue (module docstring); ``rate_hz`` is per second of
    sensor time. A message group is sent at once if a token is there, else queued and sent as
    tokens come (:meth:`flush`); the queue holds at most ``max_pending_s`` of the nominal rate,
    beyond which the oldest group is dropped and counted."""

    __slots__ = ("rate_hz", "tokens", "wall", "pending", "deferred", "dropped", "sent",
                 "max_pending_s", "_waited")

    def __init__(self, rate_hz: float, max_pending_s: float = 10.0):
        self.rate_hz = float(rate_hz)
        self.tokens = 1.0
        self.wall = math.nan
        self.pending: deque = deque()
        self.deferred = 0       # groups that waited for a token
        self.dropped = 0        # groups dropped from a full queue
        self.sent = 0
        self.max_pending_s = max_pending_s
        self._waited = False    # groups waited since the last refill

    def _refill(self, wall_s: float, nominal: float) -> float:
        """Add the tokens of the wall time since the last call; returns the bucket size. While
        groups waited since then, up to ``WAIT_S`` of tokens more are kept: they would have
        been spent on those groups as they came (the flushes are only as frequent as the loop's
        reads), but not those of a loop that was stopped."""
        cap = max(BURST_S * nominal, 1.0)
        if self.wall == self.wall:
            self.tokens += REFILL * nominal * max(wall_s - self.wall, 0.0)
        self.tokens = min(cap + (REFILL * nominal * WAIT_S if self._waited else 0.0),
                          self.tokens)
        self.wall = wall_s
        return cap

    def offer(self, group, wall_s: float, speed: float, send) -> None:
        """Send ``group`` (a list of messages, through ``send(msg)``) now or when a token comes."""
        self.pending.append(group)
        nominal = self.rate_hz * max(speed, 0.0)
        limit = max(int(self.max_pending_s * nominal), 1)
        while len(self.pending) > limit:
            self.pending.popleft()
            self.dropped += 1
        self.flush(wall_s, speed, send)
        if self.pending and self.pending[-1] is group:
            self.deferred += 1

    def flush(self, wall_s: float, speed: float, send) -> None:
        """Send the queued groups the bucket allows now."""
        if not self.pending:
            return
        cap = self._refill(wall_s, self.rate_hz * max(speed, 0.0))
        while self.pending and self.tokens >= 1.0:
            self.tokens -= 1.0
            for m in self.pending.popleft():
                send(m)
            self.sent += 1
        self._waited = bool(self.pending)
        if not self._waited:
            self.tokens = min(cap, self.tokens)
