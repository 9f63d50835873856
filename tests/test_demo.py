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


def test_first_demo_run_is_healthy_with_a_cold_cache_and_a_busy_cpu(tmp_path):
    """The first run a new user makes: the default pass (360 s at 12x), an empty compiled-kernel
    cache (``NUMBA_CACHE_DIR`` a fresh directory: the kernels compile in ``ads fly``, before its
    ports open) and one CPU-bound process beside it. The demo judges itself ``ok``."""
    out = tmp_path / "demo"
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba-cache"))
    (tmp_path / "numba-cache").mkdir()
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        res = subprocess.run([sys.executable, "-m", "ads", "demo", "--out", str(out), "--json"],
                             capture_output=True, text=True, timeout=1800, env=env)
    finally:
        hog.kill()
        hog.wait()
    s = json.loads(res.stdout) if res.stdout.strip() else {}
    assert res.returncode == 0 and s.get("ok") is True, (res.stderr[-3000:],
                                                         s.get("checks"))
    # the kernels really were compiled in this run, into the directory given
    assert any((tmp_path / "numba-cache").rglob("*.nbi"))
    assert "ready in" in Path(s["files"]["tlog"]).parent.joinpath("logs", "fly.log").read_text()
    assert s["duration_s"] >= 300 and s["speed"] == 12
    checks = {c["name"]: c for c in s["checks"]}
    assert {"eclipse_max_deg", "sun_max_deg", "estimate_times_in_pass", "estimate_step_max_s",
            "late_fraction", "missed_fraction", "loss_fraction", "heartbeat_gap_max_s",
            "rerun_matched", "raw_replay_matched", "tlog_replay_equal"} <= set(checks)
    for run in ("onboard", "replay"):
        for k in KEYS:
            assert isinstance(s[run][k], float), (run, k, s[run])
    assert s["onboard"]["eclipse_max_deg"] < 10.0 and s["onboard"]["sun_max_deg"] < 2.0
    assert s["replay"]["q_dy"] == pytest.approx(1e-10) and s["onboard"]["q_dy"] == pytest.approx(2.8e-8)
    # every onboard estimate re-made offline, from the processed samples and from the decoded
    # CAN/serial captures alike
    for key in ("replay_onboard_settings", "raw_replay"):
        r = s[key]
        assert r["matched"] == r["of"] == s["estimates_received"] > 0, (key, r)
        assert r["max_diff_rad"] < 1e-6
    assert s["raw_replay"]["selection"]["missing"] == 0
    # estimation work never left the HEARTBEAT silent for more than 2 s (ground receive times)
    assert s["flight"]["heartbeat_gap_max_s"] <= 2.0
    assert s["flight"]["heartbeats"] >= s["wall_s"]["flight"] - s["wall_s"]["first_heartbeat"] - 5
    assert s["received"] > 1000 and s["sent"] >= s["received"] and s["lost"] == 0
    assert s["tlog_replay"]["same_entities"], s["tlog_replay"]
    # Rerun's own check: the recording replayed from the tlog holds the live one's data, chunk
    # for chunk (no link gap or bad packet in a demo pass: those are not in the tlog)
    assert s["tlog_replay"]["rrd_compare_equal"], s["tlog_replay"]["rrd_compare"]
    for name in ("tlog", "rrd", "rawlog", "truth", "estimates_csv", "replay_rrd", "errors_png"):
        assert Path(s["files"][name]).exists(), name
    assert Path(s["files"]["tlog"]).stat().st_size > 10_000
    assert any(Path(s["files"]["rawlog"]).glob("can_*.asc"))


def test_a_broken_sun_sensor_is_judged_not_ok(tmp_path):
    """The sun heads' noise 100x what the flight loop is configured for: the demo says which
    checks failed and exits 1."""
    out = tmp_path / "demo"
    res = subprocess.run([sys.executable, "-m", "ads", "demo", "--duration", "150", "--speed",
                          "15", "--out", str(out), "--json", "--sun-noise-scale", "100"],
                         capture_output=True, text=True, timeout=1200)
    assert res.returncode == 1, res.stderr[-2000:]
    s = json.loads(res.stdout)
    assert s["ok"] is False and s["sun_noise_scale"] == 100
    failed = {c["name"] for c in s["checks"] if not c["ok"]}
    assert "sun_max_deg" in failed, s["checks"]
    assert "ads demo: check failed: sun_max_deg" in res.stderr
    assert "NOT healthy" in res.stderr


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
