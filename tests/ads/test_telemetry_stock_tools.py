"""Stock MAVLink tools read our telemetry with the tree ``ads dialect export`` writes.

pymavlink's own scripts (mavlogdump.py, mavloss.py) and MAVProxy run as subprocesses, exactly as
docs/telemetry.md shows them, on the recorded demo pass ``tests/data/pass_small/pass.tlog``
(lossless: 1288 packets, every sequence number present). Each is checked against the project's
own decoding of the same file, and each also runs without the dialect, to show what the test would
see if the tree were not there (UNKNOWN_470xx, two thirds of the packets "lost").

The common dialect's status the flight loop sends (SYS_STATUS, ESTIMATOR_STATUS) needs no tree at
all: a short flight-loop run's telemetry, written as a ``.tlog``, is read by the stock tools as
they come (``flown_tlog``).

pymavlink generates a dialect's Python into its own package on first use and imports that copy
afterwards; the fixture ``fresh_pymavlink_cache`` moves any such copy aside for the test and puts
it back after, so every run generates from the exported tree again.
"""

from __future__ import annotations

import collections
import os
import re
import shutil
import socket
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from pymavlink import mavutil

from ads.telemetry import codec, regenerate

PASS = Path(__file__).resolve().parents[1] / "data" / "pass_small" / "pass.tlog"
BIN = Path(sys.executable).parent
CUSTOM = sorted(m.get("name") for m in ET.parse(regenerate.XML).getroot().iter("message"))


def _our_counts(path: Path) -> collections.Counter:
    """Message counts by name, decoded by the project's own dialect module."""
    conn = mavutil.mavlogfile(str(path))
    codec.attach(conn)
    counts: collections.Counter = collections.Counter()
    while (m := conn.recv_msg()) is not None:
        counts[m.get_type()] += 1
    conn.close()
    return counts


@pytest.fixture
def fresh_pymavlink_cache(tmp_path):
    cached = regenerate.pymavlink_definitions() / "cubesat_ads.py"
    saved = tmp_path / "saved_cubesat_ads.py"
    if cached.exists():
        shutil.move(cached, saved)
    yield cached
    cached.unlink(missing_ok=True)
    if saved.exists():
        shutil.move(saved, cached)


@pytest.fixture
def mdef(tmp_path, fresh_pymavlink_cache):
    root = tmp_path / "mdef"
    r = subprocess.run([str(BIN / "ads"), "dialect", "export", str(root)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in (root / "v1.0").iterdir())
    assert names == ["common.xml", "cubesat_ads.xml", "minimal.xml", "standard.xml"]
    return root


def _env(mdef: Path | None) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("MDEF", "MAVLINK20", "MAVLINK_DIALECT")}
    if mdef is not None:
        env.update(MDEF=str(mdef), MAVLINK20="1")
    return env


def _tool(name: str, args: list[str], mdef: Path | None, cwd: Path) -> str:
    r = subprocess.run([sys.executable, str(BIN / name), *args], capture_output=True, text=True,
                       env=_env(mdef), cwd=cwd, timeout=120)
    assert r.returncode == 0, f"{name} {args}: exit {r.returncode}\n{r.stderr[-2000:]}"
    return r.stdout


def _mavlogdump_counts(out: str) -> collections.Counter:
    # "2025-.. 12:00:00.123: ADS_ESTIMATE {time_usec : ...}"
    return collections.Counter(m.group(1) for m in re.finditer(r"^\S+ \S+: (\w+) \{", out, re.M))


def test_mavlogdump_decodes_every_custom_message_with_the_exported_tree(mdef, tmp_path):
    ours = _our_counts(PASS)
    assert set(CUSTOM) <= set(ours), "the recorded pass should carry every custom message"
    with_tree = _mavlogdump_counts(_tool("mavlogdump.py", ["--dialect", "cubesat_ads", str(PASS)],
                                         mdef, tmp_path))
    assert with_tree == ours
    assert not [n for n in with_tree if n.startswith("UNKNOWN")]
    # pymavlink generated its module from the tree (not from anything else on the machine)
    assert (regenerate.pymavlink_definitions() / "cubesat_ads.py").exists()

    stock = _mavlogdump_counts(_tool("mavlogdump.py", [str(PASS)], None, tmp_path))
    assert sorted(n for n in stock if n.startswith("UNKNOWN")) == [
        f"UNKNOWN_{i}" for i in sorted(int(m.get("id")) for m in
                                       ET.parse(regenerate.XML).getroot().iter("message"))]


def _mavloss(out: str) -> tuple[int, int]:
    m = re.search(r"^Total: (\d+) packets, (\d+) lost", out, re.M)
    assert m, out
    return int(m.group(1)), int(m.group(2))


def test_mavloss_counts_no_loss_on_a_lossless_pass_with_the_exported_tree(mdef, tmp_path):
    n = sum(_our_counts(PASS).values())
    assert _mavloss(_tool("mavloss.py", ["--dialect", "cubesat_ads", str(PASS)], mdef,
                          tmp_path)) == (n, 0)
    # without the dialect, mavloss skips the messages it cannot decode and counts them lost
    received, lost = _mavloss(_tool("mavloss.py", [str(PASS)], None, tmp_path))
    assert received < n and lost > n // 2


def _mavproxy_status(mdef: Path | None, tmp_path: Path, want: dict,
                     tlog: Path = PASS) -> collections.Counter:
    """Replay the pass (or ``tlog``) over UDP loopback into ``mavproxy.py --master=udpin:...``
    and read its ``status`` (one line per message type it decoded: ``COUNT: NAME {fields}``),
    asked again each second, up to 20 times, until it shows the counts ``want`` (it may lag on
    a busy machine)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    args = [sys.executable, "-u", str(BIN / "mavproxy.py"), f"--master=udpin:127.0.0.1:{port}",
            f"--state-basedir={tmp_path / 'mavproxy'}", f"--logfile={tmp_path / 'mavproxy.tlog'}"]
    if mdef is not None:
        args.append("--dialect=cubesat_ads")
    out_path = tmp_path / "mavproxy.out"
    with open(out_path, "w") as out:
        proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=out, stderr=subprocess.STDOUT,
                                text=True, env=_env(mdef), cwd=tmp_path)
        try:
            deadline = time.monotonic() + 60
            while "Waiting for heartbeat" not in out_path.read_text():
                assert proc.poll() is None and time.monotonic() < deadline, out_path.read_text()
                time.sleep(0.1)
            conn = mavutil.mavlogfile(str(tlog))
            codec.attach(conn)
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
                while (m := conn.recv_msg()) is not None:
                    tx.sendto(m.get_msgbuf(), ("127.0.0.1", port))
                    time.sleep(0.002)       # 500 packets/s: well inside a loopback socket
            conn.close()
            for _ in range(20):
                proc.stdin.write("status\n")
                proc.stdin.flush()
                time.sleep(1.0)
                got = _status(out_path.read_text())
                if all(got.get(k) == n for k, n in want.items()):
                    break
            proc.stdin.close()              # MAVProxy quits at the end of its input
            proc.wait(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return _status(out_path.read_text())


def _status(text: str) -> collections.Counter:
    """The counts of MAVProxy's last ``status`` listing in ``text``."""
    return collections.Counter({m.group(2): int(m.group(1))
                                for m in re.finditer(r"^(?:\S+> )?(\d+): (\w+) \{", text, re.M)})


def test_mavproxy_decodes_every_custom_message_with_the_exported_tree(mdef, tmp_path):
    ours = _our_counts(PASS)
    seen = _mavproxy_status(mdef, tmp_path, {n: ours[n] for n in CUSTOM})
    assert {n: seen.get(n, 0) for n in CUSTOM} == {n: ours[n] for n in CUSTOM}
    (tmp_path / "stock").mkdir()
    standard = {n: ours[n] for n in ("ATTITUDE_QUATERNION", "ATTITUDE_QUATERNION_COV", "HEARTBEAT")}
    stock = _mavproxy_status(None, tmp_path / "stock", standard)
    assert not set(CUSTOM) & set(stock)
    assert {n: stock[n] for n in standard} == standard     # it did get the whole pass


def test_export_refuses_when_pymavlink_holds_another_version_of_the_dialect(
        fresh_pymavlink_cache, tmp_path):
    from ads.telemetry.generated import cubesat_ads as ours

    src = Path(ours.__file__).read_text()
    cls = ours.MAVLink_ads_estimate_message
    old = f"    crc_extra = {cls.crc_extra}\n"
    start = src.index("class MAVLink_ads_estimate_message")
    stale = src[:start] + src[start:].replace(old, f"    crc_extra = {(cls.crc_extra + 1) % 256}\n", 1)
    assert stale != src
    fresh_pymavlink_cache.write_text(stale)
    r = subprocess.run([str(BIN / "ads"), "dialect", "export", str(tmp_path / "mdef")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    assert str(fresh_pymavlink_cache) in r.stderr and "message 47000" in r.stderr
    # the same module as the project's is fine
    fresh_pymavlink_cache.write_text(src)
    r = subprocess.run([str(BIN / "ads"), "dialect", "export", str(tmp_path / "mdef")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr


# ----------------------------------------------------------------- the common dialect's status
STANDARD_STATUS = ("SYS_STATUS", "ESTIMATOR_STATUS")


@pytest.fixture(scope="module")
def flown_tlog(tmp_path_factory):
    """15 s of the flight loop on the simulator's samples (the stand-in reader and link of
    tests/ads/test_flight_loop.py), its telemetry packed by pymavlink in send order, as the
    link sends it, into a ``.tlog`` (8-byte big-endian UNIX microseconds, then the packet).
    Returns the path and the loop's own count of each message it sent."""
    import struct

    from ads.sim.scenarios import get_scenario
    from ads.sim.truth import sample_stream
    from tests.ads.test_flight_loop import Capture, StreamReader, make_loop

    scn = get_scenario("orbit", duration_s=20.0)
    link = Capture()
    loop = make_loop(StreamReader(list(sample_stream(scn, seed=3))), scn, link=link)
    loop.run(idle_exit_s=None, duration_s=15.0)
    path = tmp_path_factory.mktemp("flown") / "flown.tlog"
    mav = codec.new_mav(None, sysid=1, compid=1)
    t0_us = int(time.time() * 1e6)
    with open(path, "wb") as f:
        for i, m in enumerate(link.sent):
            f.write(struct.pack(">Q", t0_us + 1000 * i) + bytes(m.pack(mav)))
            mav.seq = (mav.seq + 1) % 256
    return path, collections.Counter(m.get_type() for m in link.sent)


def test_stock_mavlogdump_decodes_the_standard_status_without_the_tree(flown_tlog, tmp_path):
    path, sent = flown_tlog
    assert all(sent[n] >= 14 for n in STANDARD_STATUS), sent
    out = _tool("mavlogdump.py", [str(path)], None, tmp_path)
    counts = _mavlogdump_counts(out)
    assert {n: counts[n] for n in STANDARD_STATUS} == {n: sent[n] for n in STANDARD_STATUS}
    est = [m.group(1) for m in re.finditer(r"ESTIMATOR_STATUS \{(.*)\}", out)]
    assert all("mag_ratio" in e and "vel_ratio" in e for e in est)
    assert re.search(r"ESTIMATOR_STATUS \{[^}]*flags : 1,", out), "attitude good once running"
    sysst = re.findall(r"SYS_STATUS \{[^}]*onboard_control_sensors_present : (\d+)", out)
    bits = codec.SYS_SENSOR_BITS
    assert set(map(int, sysst)) == {bits["gyro"] | bits["mag"] | bits["sun"] | bits["ahrs"]}


@pytest.mark.skipif(not (BIN / "mavproxy.py").exists(),
                    reason="MAVProxy not installed (pip install -e '.[interop]')")
def test_stock_mavproxy_status_shows_the_standard_status(flown_tlog, tmp_path):
    path, sent = flown_tlog
    want = {n: sent[n] for n in STANDARD_STATUS}
    seen = _mavproxy_status(None, tmp_path, want, tlog=path)
    assert {n: seen.get(n, 0) for n in STANDARD_STATUS} == want
