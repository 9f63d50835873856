"""``ads demo`` end to end: three processes over slcan/serial ptys and UDP loopback, then replay.

Marked slow (each runs the real chain, 20-60 s on a 2-core machine); still run in CI.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

KEYS = ("sun_max_deg", "sun_rms_deg", "eclipse_max_deg", "eclipse_rms_deg")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is gone for our purposes (its parent, the demo, has not reaped it yet)
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def test_demo_json_through_an_eclipse(tmp_path):
    out = tmp_path / "demo"
    t0 = time.monotonic()
    res = subprocess.run([sys.executable, "-m", "ads", "demo", "--duration", "150", "--speed", "15",
                          "--out", str(out), "--json"], capture_output=True, text=True, timeout=240)
    wall = time.monotonic() - t0
    assert res.returncode == 0, res.stderr[-2000:]
    s = json.loads(res.stdout)
    assert wall < 180
    for run in ("onboard", "replay"):
        for k in KEYS:
            assert isinstance(s[run][k], float), (run, k, s[run])
    # the flight filter holds the paper's 10-deg requirement with margin; the re-run's Q_dy is
    # deliberately off (its numbers only need to exist)
    assert s["onboard"]["sun_max_deg"] < 5.0 and s["onboard"]["eclipse_max_deg"] < 5.0
    assert s["replay"]["q_dy"] == pytest.approx(1e-10) and s["onboard"]["q_dy"] == pytest.approx(2.8e-8)
    r = s["replay_onboard_settings"]
    assert r["matched"] == r["of"] == s["estimates_received"] > 0
    assert r["max_diff_rad"] < 1e-6
    assert s["received"] > 1000 and s["sent"] >= s["received"] and s["lost"] >= 0
    assert s["tlog_replay"]["same_entities"], s["tlog_replay"]
    # Rerun's own check: the recording replayed from the tlog holds the live one's data, chunk
    # for chunk (no link gap or bad packet in a demo pass: those are not in the tlog)
    assert s["tlog_replay"]["rrd_compare_equal"], s["tlog_replay"]["rrd_compare"]
    for name in ("tlog", "rrd", "rawlog", "truth", "estimates_csv", "replay_rrd", "errors_png"):
        assert Path(s["files"][name]).exists(), name
    assert Path(s["files"]["tlog"]).stat().st_size > 10_000
    assert any(Path(s["files"]["rawlog"]).glob("can_*.asc"))


def test_demo_ctrl_c_stops_every_child_and_keeps_the_files(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.Popen([sys.executable, "-m", "ads", "demo", "--duration", "3000",
                             "--speed", "5", "--out", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        line = proc.stdout.readline()            # "ads demo: sim (pid A) -> fly (pid B) -> ..."
        pids = [int(p) for p in re.findall(r"pid (\d+)", line)]
        assert len(pids) == 3, line
        tlog = out / "pass.tlog"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (tlog.exists() and tlog.stat().st_size > 5000):
            time.sleep(0.2)
        assert tlog.stat().st_size > 5000
        assert all(_alive(p) for p in pids)
        proc.send_signal(signal.SIGINT)          # what Ctrl-C at the terminal does
        rc = proc.wait(timeout=40)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    rest = proc.stdout.read()
    assert rc == 130, rest
    assert not any(_alive(p) for p in pids)
    assert tlog.stat().st_size > 5000            # kept, and still a readable tlog
    from replay.readers import tlog_estimates

    assert len(tlog_estimates(tlog)) > 10
    sessions = list((out / "rawlog").glob("*"))
    assert sessions and any(sessions[0].glob("samples_*.csv"))
