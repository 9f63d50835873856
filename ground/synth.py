"""Synthetic telemetry at the flight loop's nominal rates, for tests, the benchmark and the docs.

Not a simulator (that is :mod:`ads.sim`): a smooth, known stream encoded with the project's codec
exactly as the flight link sends it (docs/telemetry.md), so ground code can be tested without
the flight side. Per estimate step (10 Hz): ATTITUDE_QUATERNION, ATTITUDE_QUATERNION_COV,
ADS_ESTIMATE, ADS_COVARIANCE, ADS_VECTORS; per second: HEARTBEAT, ADS_FILTER_STATUS, one
ADS_SENSOR_STATUS per head (gyro, magnetometer, five sun heads), ADS_LOOP_STATUS, the common
SYS_STATUS and ESTIMATOR_STATUS (all healthy; the sun's test ratio 0 in eclipse) and a HIGHRES_IMU
with the measured magnetic field; STATUSTEXT at each mode change. That is 62 + 1 messages per
second. The vectors are exact (the sun and field of ``SUN_I``/``MAG_I_T`` turned into the body by
the pass's attitude), so the angle the ground computes between them and the estimate is ~0; the
sun vector is NaN in eclipse.

The pass: a slow tumble (0.5 deg/s about a fixed axis), the sun sensor lost from 1/3 to 2/3 of
the duration (eclipse mode, attitude 1-sigma growing from 0.3 deg to ``eclipse_sigma_deg``),
NIS drawn from its chi-square distribution (seeded).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from ads.config import DEG
from ads.rotations import quat_from_rotvec, rotate_inverse
from ads.samples import Estimate, SensorKind
from ads.telemetry import codec
from ads.telemetry.signing import signing_timestamp

ESTIMATE_HZ = 10.0
STATUS_HZ = 1.0
HEADS = [(SensorKind.GYRO, 0), (SensorKind.MAG, 0)] + [(SensorKind.SUN, i) for i in range(5)]
NOMINAL_MSG_PER_S = 5 * ESTIMATE_HZ + STATUS_HZ * (1 + 1 + len(HEADS) + 1 + 2 + 1)
_ALL_PARTS = sum(codec.SYS_SENSOR_BITS.values())
MAG_I_T = np.array([2.0e-5, -1.0e-5, 3.0e-5])   # a plausible LEO field, ECI, T
SUN_I = np.array([0.9, 0.4, 0.17]) / np.linalg.norm([0.9, 0.4, 0.17])   # unit, ECI


@dataclass(frozen=True)
class SynthPacket:
    """One encoded packet: mission time ``t_s`` and the bytes on the wire."""

    t_s: float
    name: str
    data: bytes


def synth_stream(duration_s: float, *, seed: int = 1, key: bytes | None = None, sysid: int = 1,
                 eclipse_sigma_deg: float = 4.0, imu: bool = True,
                 vectors: bool = True) -> Iterator[SynthPacket]:
    """Packets of a ``duration_s`` pass in send order (mission time from 0); ``imu``/``vectors``
    False leave out HIGHRES_IMU / ADS_VECTORS (a sender without them)."""
    rng = np.random.default_rng(seed)
    mav = codec.new_mav(None, sysid=sysid, compid=1)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 1
        mav.signing.timestamp = signing_timestamp(time.time())
    axis = np.array([0.3, 0.5, 0.81])
    axis /= np.linalg.norm(axis)
    rate = 0.5 * DEG
    e0, e1 = duration_s / 3.0, 2.0 * duration_s / 3.0
    n_steps = int(round(duration_s * ESTIMATE_HZ))
    status = codec.FilterStatus()
    mode = None
    for k in range(n_steps):
        t = k / ESTIMATE_HZ
        eclipse = e0 <= t < e1
        q = quat_from_rotvec(axis * rate * t)
        sig_att = 0.3 * DEG + (eclipse_sigma_deg - 0.3) * DEG * ((t - e0) / (e1 - e0) if eclipse else 0.0)
        P = np.diag([sig_att ** 2] * 3 + [(0.01 * DEG) ** 2] * 3 + [(0.002 * DEG) ** 2] * 3)
        dof = 6 if eclipse else 9
        new_mode = "eclipse" if eclipse else "sun"
        est = Estimate(t_s=t, q_ib=q, omega_B=axis * rate,
                       bias_B=np.array([0.05, -0.03, 0.02]) * DEG * (1 - math.exp(-t / 60.0)),
                       domega_B=rng.normal(0.0, 0.001 * DEG, 3), P=P, mode=new_mode,
                       nis=float(rng.chisquare(dof)), nis_dof=dof, fused=2 if eclipse else 3)
        out = codec.estimate_messages(mav, est, step=k)
        if vectors:
            sun_t = min(t, e0) if t < e1 else t          # the last valid sun sample
            out.append(codec.vectors_message(mav, codec.VectorsMsg(
                t_s=t, sun_B=np.full(3, np.nan) if eclipse else rotate_inverse(q, SUN_I),
                mag_B=rotate_inverse(q, MAG_I_T), sun_I=SUN_I, mag_I=MAG_I_T,
                sun_age_s=t - sun_t + 0.02, mag_age_s=0.0, eclipse=eclipse, sun_id=k % 5, step=k)))
        if new_mode != mode:
            if mode is not None:
                out.append(codec.statustext_message(mav, f"mode {mode} -> {new_mode}"))
            status.mode_changes += mode is not None
            mode = new_mode
        if k % int(ESTIMATE_HZ / STATUS_HZ) == 0:
            status.t_s, status.mode, status.nis, status.nis_dof = t, mode, est.nis, dof
            status.flags = 0 if eclipse else 1
            status.fused_total += 30
            out.append(codec.heartbeat_message(mav, mode))
            out.append(codec.filter_status_message(mav, status))
            for kind, sid in HEADS:
                sun_dead = kind is SensorKind.SUN and eclipse
                out.append(codec.sensor_status_message(mav, codec.SensorStatus(
                    kind=kind, sensor_id=sid, t_s=t, health="invalid" if sun_dead else "ok",
                    age_s=0.05 + 0.01 * sid, samples=int(t * 10))))
            out.append(codec.loop_status_message(mav, codec.LoopStatus(
                t_s=t, speed=1.0, cpu_load=0.05, latency_max_s=0.002, steps=k)))
            out.append(codec.sys_status_message(mav, codec.SysStatus(
                present=_ALL_PARTS, enabled=_ALL_PARTS, health=_ALL_PARTS, load=0.05)))
            out.append(codec.estimator_status_message(mav, codec.EstimatorStatus(
                t_s=t, flags=codec.mavlink.ESTIMATOR_ATTITUDE, mag_ratio=0.1 + 0.01 * (k % 7),
                sun_ratio=0.0 if eclipse else 0.2)))
            if imu:
                mag_B = rotate_inverse(q, MAG_I_T) / 1.0e-4   # gauss
                out.append(mav.highres_imu_encode(codec.time_usec(t), 0, 0, 0, *est.omega_B,
                                                  *mag_B, 0, 0, 0, 0, 0b111000111))
        for m in out:
            data = bytes(m.pack(mav))        # what mav.send() writes; it also counts seq
            mav.seq = (mav.seq + 1) % 256
            yield SynthPacket(t, m.get_type(), data)


def send_udp(addr: tuple[str, int], duration_s: float, *, speed: float = 1.0, seed: int = 1,
             key: bytes | None = None, skip_every: int = 0) -> int:
    """Send a synthetic pass over UDP to ``addr`` at ``speed`` times real time; returns packets sent.

    ``skip_every`` > 0 drops every n-th packet (to exercise the loss statistics).
    """
    import socket

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t0 = time.monotonic()
    n = 0
    try:
        for i, p in enumerate(synth_stream(duration_s, seed=seed, key=key)):
            if skip_every and i % skip_every == skip_every - 1:
                continue
            delay = t0 + p.t_s / speed - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            sock.sendto(p.data, addr)
            n += 1
    finally:
        sock.close()
    return n


def main(argv: list[str] | None = None) -> int:
    """``python -m ground.synth --to 127.0.0.1:14550 --duration 600 --speed 20``"""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m ground.synth", description=__doc__.split("\n\n")[0])
    ap.add_argument("--to", default="127.0.0.1:14550", help="UDP HOST:PORT (default %(default)s)")
    ap.add_argument("--duration", type=float, default=600.0, help="pass length, s of mission time")
    ap.add_argument("--speed", type=float, default=1.0, help="times real time")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    host, _, port = args.to.rpartition(":")
    n = send_udp((host or "127.0.0.1", int(port)), args.duration, speed=args.speed, seed=args.seed)
    print(f"sent {n} packets")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
