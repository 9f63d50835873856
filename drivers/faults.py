"""Fault injection for the simulated sensor heads: seeded, each fault with its own rate.

Two layers, as on real hardware:

* **sensor faults** change what a head measures or stamps, inside a well-formed frame, so the
  transport cannot see them: ``dropout`` (the sample is lost; the head's sequence counter still
  advances), ``noise_burst`` (extra white noise of ``burst_sigma`` x the sensor's 1-sigma noise
  for ``burst_s`` seconds), ``stuck_axis`` (one axis holds its value for ``stuck_s`` seconds),
  ``time_jump`` (the sample's timestamp is off by a random 0.2-20 s, either sign: less than half
  the CAN time wrap, so the jump is visible in the time field).
* **transport faults** damage the bytes: ``garbage`` (a burst of 1-32 random bytes before a
  serial packet), ``bit_flip`` (serial: per byte, one random bit; CAN: per frame, 1-3 random
  bits of the data), ``wrong_dlc`` (CAN: per frame, the frame is cut to 0-7 bytes),
  ``unknown_id`` (CAN: per frame, an extra frame under an ID no sensor uses).

Rates are probabilities per sample (sensor faults, episode starts for bursts and stuck axes),
per byte (serial bit flips) or per frame (CAN faults). One ``numpy.random.Generator`` from
``seed`` drives them all, so a run is repeatable.

The reader must detect every transport fault and every time jump (tests check that none
reaches the caller); noise bursts and stuck axes reach the caller by design: they are for the
estimator's fault detection.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from ads.samples import Sample, SensorKind

#: noise 1-sigma per kind used to scale bursts (ads.config default grade)
def _noise_sigma(kind: SensorKind) -> float:
    from ads.config import SUITE_DEFAULT as S

    return {SensorKind.GYRO: S.gyro.white_sigma_rad_s(), SensorKind.MAG: S.mag.noise_T,
            SensorKind.SUN: S.sun.noise_rad}[kind]


@dataclass(frozen=True)
class FaultConfig:
    """Fault rates (probabilities, 0 = off) and episode lengths (s). See the module docstring."""

    dropout: float = 0.0
    noise_burst: float = 0.0
    stuck_axis: float = 0.0
    time_jump: float = 0.0
    garbage: float = 0.0
    bit_flip: float = 0.0
    wrong_dlc: float = 0.0
    unknown_id: float = 0.0
    burst_s: float = 1.0
    burst_sigma: float = 20.0
    stuck_s: float = 5.0
    seed: int = 0

    RATES = ("dropout", "noise_burst", "stuck_axis", "time_jump", "garbage", "bit_flip",
             "wrong_dlc", "unknown_id")

    def __post_init__(self):
        for name in self.RATES:
            p = getattr(self, name)
            if not (0.0 <= p <= 1.0):
                raise ValueError(f"fault rate {name} must be in [0, 1], got {p!r}")
        for name in ("burst_s", "burst_sigma", "stuck_s"):
            if not (getattr(self, name) >= 0):
                raise ValueError(f"fault {name} must be >= 0")

    @property
    def any(self) -> bool:
        return any(getattr(self, n) > 0 for n in self.RATES)

    def describe(self) -> str:
        on = [f"{n}={getattr(self, n):g}" for n in self.RATES if getattr(self, n) > 0]
        return (" ".join(on) + f" seed={self.seed}") if on else "none"

    @classmethod
    def from_args(cls, args) -> "FaultConfig":
        kw = {f.name: getattr(args, f.name) for f in fields(cls)
              if getattr(args, f.name, None) is not None}
        return cls(**kw)


class FaultInjector:
    """Applies a :class:`FaultConfig`. Methods return what to send and which faults hit."""

    def __init__(self, config: FaultConfig | None = None, used_can_ids=()):
        self.config = config or FaultConfig()
        self.rng = np.random.default_rng(self.config.seed)
        self._burst_until: dict[tuple, float] = {}
        self._stuck: dict[tuple, tuple[float, int, float]] = {}   # key -> (until, axis, value)
        self._used_ids = set(used_can_ids)
        self.counts: dict[str, int] = {n: 0 for n in FaultConfig.RATES}

    def _hit(self, name: str) -> bool:
        p = getattr(self.config, name)
        if p > 0 and self.rng.random() < p:
            self.counts[name] += 1
            return True
        return False

    # --- sensor faults ---------------------------------------------------------------------
    def sample(self, s: Sample) -> tuple[Sample | None, list[str]]:
        """The sample as the head reports it (None: dropped) and the faults applied."""
        cfg, hits = self.config, []
        if self._hit("dropout"):
            return None, ["dropout"]
        key = (s.kind, s.sensor_id)
        value = s.value
        if s.valid:
            in_burst = s.t_s < self._burst_until.get(key, -math.inf)
            if not in_burst and self._hit("noise_burst"):     # episodes do not overlap
                self._burst_until[key] = s.t_s + cfg.burst_s
                in_burst = True
            if in_burst:
                value = value + self.rng.normal(0.0, cfg.burst_sigma * _noise_sigma(s.kind), 3)
                hits.append("noise_burst")
            st = self._stuck.get(key)
            if (st is None or s.t_s >= st[0]) and self._hit("stuck_axis"):
                axis = int(self.rng.integers(3))
                st = self._stuck[key] = (s.t_s + cfg.stuck_s, axis, float(value[axis]))
            if st is not None and s.t_s < st[0]:
                value = value.copy()
                value[st[1]] = st[2]
                hits.append("stuck_axis")
            if s.kind is SensorKind.SUN and hits:
                value = value / np.linalg.norm(value)
        t_s = s.t_s
        if self._hit("time_jump"):
            t_s = s.t_s + float(self.rng.choice((-1.0, 1.0)) * self.rng.uniform(0.2, 20.0))
            hits.append("time_jump")
        if value is s.value and t_s == s.t_s:
            return s, hits
        return Sample(s.kind, t_s, np.asarray(value, dtype=float), s.valid, s.sensor_id,
                      s.seq), hits

    # --- transport faults ------------------------------------------------------------------
    def serial_bytes(self, packet: bytes) -> tuple[bytes, bool]:
        """(bytes to write, damaged?): optional garbage in front, per-byte bit flips."""
        cfg, out, damaged = self.config, packet, False
        if cfg.bit_flip > 0:
            flips = np.flatnonzero(self.rng.random(len(packet)) < cfg.bit_flip)
            if flips.size:
                b = bytearray(packet)
                for i in flips:
                    b[i] ^= 1 << int(self.rng.integers(8))
                out, damaged = bytes(b), True
                self.counts["bit_flip"] += int(flips.size)
        if self._hit("garbage"):
            n = int(self.rng.integers(1, 33))
            out = self.rng.integers(0, 256, n, dtype=np.uint8).tobytes() + out
        return out, damaged

    def can_frame(self, frame_id: int, data: bytes) -> tuple[list[tuple[int, bytes]], bool]:
        """([(id, data), ...] to send, damaged?): the frame, maybe cut or flipped, and maybe an
        extra frame under an unused ID after it."""
        damaged = False
        if self._hit("bit_flip"):
            b = bytearray(data)
            for _ in range(int(self.rng.integers(1, 4))):
                i = int(self.rng.integers(len(b) * 8))
                b[i // 8] ^= 1 << (i % 8)
            data, damaged = bytes(b), damaged or bytes(b) != data
        if self._hit("wrong_dlc"):
            data, damaged = data[: int(self.rng.integers(0, 8))], True
        out = [(frame_id, data)]
        if self._hit("unknown_id"):
            while True:
                fid = int(self.rng.integers(0, 0x800))
                if fid not in self._used_ids:
                    break
            out.append((fid, self.rng.integers(0, 256, int(self.rng.integers(0, 9)),
                                               dtype=np.uint8).tobytes()))
        return out, damaged
