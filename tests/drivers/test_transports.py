"""Real transports between processes: ``ads sim`` (the simulated heads) in one process, the
reader in this one, over a pseudo-terminal pair: python-can ``slcan`` on both ends of the link,
and COBS packets on a serial pty. The heads' sent-sample log is the truth the reader is checked
against."""

from __future__ import annotations

import csv
import subprocess
import sys
import time

import numpy as np
import pytest

from ads.samples import SensorKind
from drivers.base import SensorLayout
from drivers.codecs import lsb_si
from drivers.registry import open_sensors

SCENARIO = "orbit"


def run_sim_and_read(tmp_path, transports: list[str], seconds: float, *extra: str,
                     speed: str = "max", max_skew_s: float = 1.0):
    """Start ``ads sim`` with pty transports, read everything it sends; return
    (received samples, sent rows, reader health)."""
    sent_path = tmp_path / "sent.csv"
    cmd = [sys.executable, "-m", "ads", "sim", "--scenario", SCENARIO, "--seed", "2",
           "--duration", str(seconds), "--speed", speed, "--start-delay", "1.0",
           "--sent-log", str(sent_path), "--quiet", *transports, *extra]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        n_links = sum(1 for a in transports if a.endswith("pty"))
        specs = []
        for _ in range(n_links):
            line = proc.stdout.readline()
            assert line.startswith("reader: "), (line, proc.stderr.read())
            specs.append(line.split()[1])
        layout = SensorLayout.from_scenario(SCENARIO)
        reader = open_sensors(*specs, layout=layout, max_skew_s=max_skew_s)
        got = []
        deadline = time.monotonic() + 120
        while proc.poll() is None and time.monotonic() < deadline:
            got += reader.poll(0.05)
        got += reader.poll(0.2)
        health = reader.health()
        reader.close()
        assert proc.wait(10) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    with open(sent_path, newline="") as f:
        rows = list(csv.DictReader(f))
    return got, rows, health


def _key(kind: str, sid, t_s: float):
    return (kind, int(sid), round(float(t_s) * 1e4))


def check_against_sent(got, rows):
    """(clean sent, clean recovered, bad returned): every returned sample must equal, within
    quantisation, a sample the heads sent with its true time."""
    sent = {_key(r["kind"], r["sensor_id"], r["t_s"]): r for r in rows if r["sent"] == "1"}
    clean = {k for k, r in sent.items() if r["faults"] == ""}
    bad, recovered = [], set()
    for g in got:
        k = _key(g.kind.value, g.sensor_id, g.t_s)
        r = sent.get(k)
        ok = r is not None and "time_jump" not in r["faults"] \
            and int(r["valid"]) == int(g.valid)
        if ok and g.valid:
            v = np.array([float(r[a]) for a in "xyz"])
            tol = 2 * lsb_si(g.kind) + (2e-6 if g.kind is SensorKind.SUN else 0.0)
            ok = bool(np.all(np.abs(g.value - v) <= tol))
        if ok:
            recovered.add(k)
        else:
            bad.append((g, r))
    return len(clean), len(clean & recovered), bad


@pytest.mark.parametrize("transports", [
    ["--serial", "pty"],
    ["--can", "slcan:pty"],
    ["--can", "slcan:pty", "--serial", "pty"],      # gyro + mag on CAN, sun heads on serial
], ids=["serial-pty", "slcan-pty", "slcan+serial"])
def test_every_sample_crosses_the_process_boundary(tmp_path, transports):
    got, rows, health = run_sim_and_read(tmp_path, transports, 20.0)
    n_clean, n_rec, bad = check_against_sent(got, rows)
    assert n_clean == len(rows) == 20 * (20 + 10 + 5 * 10)
    assert bad == [] and n_rec == n_clean
    # arrival order: each sensor's samples come in time order
    for kind in SensorKind:
        for sid in range(5):
            t = [g.t_s for g in got if g.kind is kind and g.sensor_id == sid]
            assert t == sorted(t)


@pytest.mark.slow
def test_serial_with_one_percent_of_bytes_corrupted(tmp_path):
    got, rows, health = run_sim_and_read(tmp_path, ["--serial", "pty"], 150.0,
                                         "--bit-flip", "0.01", "--garbage", "0.005",
                                         "--fault-seed", "7")
    n_clean, n_rec, bad = check_against_sent(got, rows)
    damaged = sum(1 for r in rows if "damaged" in r["faults"])
    print(f"\nserial: {len(rows)} packets, {damaged} damaged, clean recovered "
          f"{n_rec}/{n_clean} = {n_rec / n_clean:.4%}, bad returned {len(bad)}; {health['bus']}")
    assert damaged > 0.15 * len(rows)         # 1 % of ~25 bytes: ~22 % of packets hit
    assert bad == []
    assert n_rec >= 0.99 * n_clean
    b = health["bus"]
    # every byte is accounted: framed, discarded, or (at most one packet) still pending
    assert 0 <= b["bytes_in"] - b["bytes_framed"] - b["bytes_discarded"] <= 25


@pytest.mark.slow
def test_can_with_one_percent_of_frames_malformed(tmp_path):
    got, rows, health = run_sim_and_read(tmp_path, ["--can", "slcan:pty"], 100.0,
                                         "--bit-flip", "0.004", "--wrong-dlc", "0.003",
                                         "--unknown-id", "0.003", "--time-jump", "0.002",
                                         "--fault-seed", "11")
    n_clean, n_rec, bad = check_against_sent(got, rows)
    damaged = sum(1 for r in rows if r["faults"])
    print(f"\ncan: {len(rows)} samples ({2 * len(rows)} frames), {damaged} damaged or "
          f"time-jumped, clean recovered {n_rec}/{n_clean} = {n_rec / n_clean:.4%}, "
          f"bad returned {len(bad)}; bus {health['bus']}")
    assert damaged > 0.01 * len(rows)
    assert bad == []
    assert n_rec >= 0.99 * n_clean
    per = [d for k, d in health.items() if not k.startswith("bus")]
    print("sensors:", {c: sum(d[c] for d in per) for c in (
        "frames", "samples", "crc_errors", "decode_errors", "unpaired", "dropouts", "time_jumps",
        "undecided", "stale", "out_of_range", "time_frames", "bad_time_frames")})
    assert sum(d["crc_errors"] + d["decode_errors"] for d in per) > 0
    assert health["bus"]["unknown_id"] > 0
    # a jumped timestamp does not chain: held for the next time frame, then counted undecided
    assert sum(d["time_jumps"] + d["undecided"] for d in per) > 0


def _vcan_available(channel="vcan0") -> str | None:
    import can

    try:
        can.Bus(interface="socketcan", channel=channel).shutdown()
        return None
    except (OSError, can.CanError) as exc:
        return f"socketcan {channel} unavailable here ({exc}); on a board: ip link add dev " \
               f"vcan0 type vcan && ip link set vcan0 up"


@pytest.mark.skipif(_vcan_available() is not None, reason=str(_vcan_available()))
def test_socketcan_vcan_between_processes(tmp_path):
    """What the board runs: socketcan. Needs a vcan0 interface (absent in this container)."""
    sent_path = tmp_path / "sent.csv"
    layout = SensorLayout.from_scenario(SCENARIO)
    reader = open_sensors("can:socketcan:vcan0", layout=layout)
    proc = subprocess.Popen([sys.executable, "-m", "ads", "sim", "--scenario", SCENARIO,
                             "--duration", "10", "--speed", "5", "--can", "socketcan:vcan0",
                             "--sent-log", str(sent_path), "--quiet"])
    got = []
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline:
        got += reader.poll(0.05)          # read while it sends: the socket buffer is small
    got += reader.poll(0.2)
    reader.close()
    assert proc.wait(10) == 0
    with open(sent_path, newline="") as f:
        rows = list(csv.DictReader(f))
    n_clean, n_rec, bad = check_against_sent(got, rows)
    assert bad == [] and n_rec == n_clean == len(rows)
