"""Simulated heads, their side channels and the fault injector (in one process)."""

from __future__ import annotations

import csv
import itertools

import can
import numpy as np
import pytest

from ads.samples import Sample, SensorKind, TruthSample
from ads.sensorlog import read_log
from ads.sim.scenarios import get_scenario
from ads.sim.truth import sample_stream
from drivers.base import SensorLayout
from drivers.faults import FaultConfig, FaultInjector
from drivers.registry import open_sensors
from drivers.simheads import CanHeadWriter, SentLog, TruthWriter, run_heads

_chan = itertools.count()


def test_run_heads_writes_truth_in_the_log_contract_and_paces(tmp_path):
    scn = get_scenario("paper-1000s", duration_s=3.0)
    layout = SensorLayout.from_scenario(scn)
    stream = list(sample_stream(scn, 4))
    name = f"test-simheads-{next(_chan)}"
    rx = open_sensors(f"can:virtual:{name}", layout=layout)
    tx = can.Bus(interface="virtual", channel=name)
    truth = TruthWriter(tmp_path / "truth.csv", n_sun=6, meta={"scenario": scn.name})
    sent = SentLog(tmp_path / "sent.csv")
    fake = {"t": 0.0}
    slept = []

    def sleep(dt):
        slept.append(dt)
        fake["t"] += dt

    stats = run_heads(stream, layout, {k: CanHeadWriter(tx) for k in SensorKind}, speed=2.0,
                      truth=truth, sent_log=sent, clock=lambda: fake["t"], sleep=sleep)
    truth.close()
    sent.close()
    # paced at 2x: 2.9 s of sensor time in 1.45 s of (fake) wall time
    assert sum(slept) == pytest.approx(2.9 / 2.0)
    samples = [s for s in stream if isinstance(s, Sample)]
    assert stats.sent == len(samples)
    got = rx.poll(0.1)
    assert len(got) == len(samples)
    log = read_log(tmp_path / "truth.csv")
    truths = [s for s in stream if isinstance(s, TruthSample)]
    assert log.t.shape == (len(truths),)
    assert np.allclose(log.q_ib, [t.q_ib for t in truths], atol=1e-11)
    gyro = np.array([s.value for s in samples if s.kind is SensorKind.GYRO])
    assert np.allclose(log.gyro_B, gyro, atol=1e-12)
    assert "sun3_x" in log.extra and log.meta["scenario"] == "paper-1000s"
    with open(tmp_path / "sent.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(samples) and all(r["sent"] == "1" for r in rows)
    rx.close()
    tx.shutdown()


def _gyro_samples(n, rate=20.0):
    return [Sample(SensorKind.GYRO, i / rate, np.array([0.01, 0.02, 0.03]), True, 0, i)
            for i in range(n)]


def test_faults_are_seeded_and_repeatable():
    cfg = FaultConfig(dropout=0.1, noise_burst=0.02, stuck_axis=0.02, time_jump=0.05, seed=9)
    runs = []
    for _ in range(2):
        f = FaultInjector(cfg)
        runs.append([(None if s is None else (s.t_s, tuple(s.value)), tuple(h))
                     for s, h in map(f.sample, _gyro_samples(400))])
    assert runs[0] == runs[1]
    assert any(h for _, h in runs[0])


def test_stuck_axis_holds_and_noise_burst_adds_noise():
    f = FaultInjector(FaultConfig(stuck_axis=1.0, stuck_s=10.0, seed=1))
    base = _gyro_samples(50)
    for i, s in enumerate(base):
        s.value = s.value + 0.001 * i
    out = [f.sample(s)[0] for s in base]
    axes = [np.flatnonzero(np.isclose(o.value, out[0].value)) for o in out[1:]]
    assert all(len(a) == 1 and a[0] == axes[0][0] for a in axes)   # one axis frozen
    f = FaultInjector(FaultConfig(noise_burst=1.0, burst_sigma=100.0, seed=2))
    dev = np.array([f.sample(s)[0].value - s.value for s in _gyro_samples(200)])
    from ads.config import SUITE_DEFAULT

    assert dev.std() == pytest.approx(100 * SUITE_DEFAULT.gyro.white_sigma_rad_s(), rel=0.2)


def test_transport_faults():
    f = FaultInjector(FaultConfig(bit_flip=1.0, seed=3))
    out, damaged = f.serial_bytes(bytes(100))
    assert damaged and sum(bin(b).count("1") for b in out) == 100
    f = FaultInjector(FaultConfig(wrong_dlc=1.0, unknown_id=1.0, seed=4), used_can_ids={0x100})
    frames, damaged = f.can_frame(0x100, bytes(8))
    assert damaged and len(frames[0][1]) < 8 and frames[1][0] != 0x100


def test_fault_rates_are_checked():
    with pytest.raises(ValueError, match="dropout"):
        FaultConfig(dropout=1.5)


def test_ads_sim_refuses_a_route_to_a_missing_transport():
    from ads.cli import main

    with pytest.raises(SystemExit, match="no --serial"):
        main(["sim", "--scenario", "paper-1000s", "--can", "virtual:x",
              "--route", "sun=serial"])
