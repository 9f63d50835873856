"""A restarted sensor head, between real processes: ``ads sim`` stopped with SIGKILL and started
again 3 s later on the same pty links (slcan for the gyro and magnetometer, a serial pty for the
five sun heads), the reader in this process open all along. Every head comes back: its new clock
(which starts again from the scenario's start) is re-anchored at the time it came back, counted
and said; nothing of the new boot is placed at its raw clock or where the old one would be."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np

from ads.samples import SensorKind
from drivers.base import SensorLayout
from drivers.ptylink import PtyLink
from drivers.registry import open_sensors

SCENARIO = "orbit"
SPEED = 2.0


def _sim(can_path, ser_path, boot):
    return subprocess.Popen(
        [sys.executable, "-m", "ads", "sim", "--scenario", SCENARIO, "--seed", "1",
         "--duration", "60", "--speed", f"{SPEED:g}", "--quiet", "--boot", str(boot),
         "--can", f"slcan:{can_path}?sleep_after_open=0", "--serial", ser_path, "--linger", "0"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _read(reader, seconds, into):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        into += reader.poll(0.05)


def test_a_restarted_ads_sim_comes_back_on_every_head():
    layout = SensorLayout.from_scenario(SCENARIO)
    with PtyLink() as can_link, PtyLink() as ser_link:
        reader = open_sensors(f"can:slcan:{can_link.paths[1]}?sleep_after_open=0",
                              f"serial:{ser_link.paths[1]}", layout=layout)
        first, second = [], []
        sim = _sim(can_link.paths[0], ser_link.paths[0], boot=1)
        try:
            deadline = time.monotonic() + 60
            while not any(s.t_s > 8.0 for s in first):      # 8 s of head time, then killed
                assert time.monotonic() < deadline, sim.stderr.read()
                _read(reader, 0.2, first)
            sim.send_signal(signal.SIGKILL)
            sim.wait(10)
            _read(reader, 3.0, first)                       # 3 s off
            t_off = time.monotonic()
            sim = _sim(can_link.paths[0], ser_link.paths[0], boot=2)
            _read(reader, 10.0, second)
        finally:
            sim.kill()
            sim.wait(10)
        health = reader.health()
        events = reader.events()
        reader.close()
    heads = [(c.kind, c.sensor_id) for c in layout.sensors]
    last_first = max(s.t_s for s in first)
    print(f"\nfirst run to t = {last_first:.2f} s; events: {events}")
    for kind, sid in heads:
        name = f"{kind.value}{sid}"
        new = [s for s in second if (s.kind, s.sensor_id) == (kind, sid)]
        assert len(new) > 10, f"{name} did not come back ({len(new)} samples)"
        t = np.array([s.t_s for s in new])
        period = 1.0 / layout.get(kind, sid).rate_hz
        # after everything of the first run; at most the 3 s off plus start-up (x speed) later
        assert t.min() > last_first, (name, t.min(), last_first)
        assert t.min() < last_first + SPEED * (3.0 + 10.0), (name, t.min())
        steps = np.round(np.diff(t) / period)
        assert np.all(steps >= 1) and np.allclose(np.diff(t), steps * period, atol=1e-6), name
        h = health[name]
        assert h["restarts"] == 1, (name, h)
        print(f"{name}: back at t = {t.min():.2f} s, {len(new)} samples, "
              f"undecided {h['undecided']}, restarts {h['restarts']}")
    assert sum("restart b1->2 re-anchored" in e for e in events) == len(heads)
    # one unit, one boot: every head re-anchored by the same offset (they stay in step)
    offsets = {e.rsplit(" ", 2)[-2] for e in events}
    assert len(offsets) == 1, events
    del t_off
