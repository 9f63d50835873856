"""The parameter protocol across processes: ``ads sim`` and ``ads fly`` over pseudo-terminal CAN
and serial, a stock ground station on UDP loopback.

1. MAVProxy (the ``[interop]`` extra) as the ground: ``param show ADS*`` lists the flight side's
   parameters with their values; ``param set ADS_Q_DY 1e-9`` is acted on (the filter status it
   records then carries the new Q_dy, the value the running filter computes with).
2. ``ads fly`` stopped and started again in the same working directory: the overlay file kept the
   set, a pymavlink ground reads ADS_Q_DY back as 1e-9, and the filter status says so.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.ads.test_flight_link import _free_udp_port
from tests.test_integration_fly import Ground, _start_fly, _start_sim

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent
# one line of MAVProxy's "param show": NAME VALUE, the first after its prompt ("Mode(2)> ")
_SHOW = r"^(?:\S+> )?{name}\s+(\S+)\s*$"


def _stop(*procs):
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _mavproxy_session(tmp: Path, port: int, mdef: Path, steps: list[tuple[str, str]]) -> str:
    """Run MAVProxy as the ground on ``udpin:127.0.0.1:port``; for each (command, pattern), send
    the command once a second until the pattern appears in its output after it (60 s at most).
    Returns the whole output."""
    import os

    env = {k: v for k, v in os.environ.items() if k not in ("MDEF", "MAVLINK20", "MAVLINK_DIALECT")}
    env.update(MDEF=str(mdef), MAVLINK20="1")
    out_path = tmp / "mavproxy.out"
    args = [sys.executable, "-u", str(BIN / "mavproxy.py"), f"--master=udpin:127.0.0.1:{port}",
            "--dialect=cubesat_ads", f"--state-basedir={tmp / 'mavproxy'}",
            f"--logfile={tmp / 'mavproxy.tlog'}"]
    with open(out_path, "w") as out:
        proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=out, stderr=subprocess.STDOUT,
                                text=True, env=env, cwd=tmp)
        try:
            for command, pattern in steps:
                mark = len(out_path.read_text())
                deadline = time.monotonic() + 60
                while not re.search(pattern, out_path.read_text()[mark:], re.M):
                    assert proc.poll() is None, out_path.read_text()[-3000:]
                    assert time.monotonic() < deadline, \
                        f"{command!r}: no {pattern!r} in\n{out_path.read_text()[mark:][-3000:]}"
                    proc.stdin.write(command + "\n")
                    proc.stdin.flush()
                    time.sleep(1.0)
            proc.stdin.close()
            proc.wait(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return out_path.read_text()


def test_mavproxy_shows_and_sets_the_parameters_and_a_restart_keeps_them(tmp_path):
    pytest.importorskip("MAVProxy", reason="MAVProxy is in the [interop] extra (pip install "
                                           "-e '.[interop]'), which this environment lacks")
    from pymavlink import mavutil

    from ads.telemetry import codec

    mavlink = codec.mavlink
    mdef = tmp_path / "mdef"
    r = subprocess.run([str(BIN / "ads"), "dialect", "export", str(mdef)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    sim, specs = _start_sim(tmp_path, 900.0, 10.0)   # stopped when the test is done
    unsigned = ["--set", "link.allow_unsigned_commands=true"]
    port = _free_udp_port()
    fly = _start_fly(tmp_path, specs, port, extra=unsigned)
    try:
        text = _mavproxy_session(tmp_path, port, mdef, [
            ("param show ADS*", _SHOW.format(name="ADS_RATE_VEC")),
            # the flight side's STATUSTEXT on the set, which MAVProxy prints as "AP: ..."
            ("param set ADS_Q_DY 1e-9", r"AP: param ADS_Q_DY = 1e-09"),
            ("param show ADS_Q_DY", r"^(?:\S+> )?ADS_Q_DY\s+9\.99999\d*e-10\s*$"),
        ])
        first_show = text[:text.index("AP: param ADS_Q_DY")]
        shown = dict(re.findall(_SHOW.format(name=r"(ADS_\w+)"), first_show, re.M))
        from ads.flight.params import PARAMS

        assert set(shown) == {p.name for p in PARAMS}, shown
        assert float(shown["ADS_Q_DY"]) == pytest.approx(2.8e-8, rel=1e-6)
        assert float(shown["ADS_FILTER"]) == 0.0 and float(shown["ADS_CONSIDER"]) == 1.0
        # what MAVProxy recorded: the filter status after the set carries the new Q_dy
        conn = mavutil.mavlogfile(str(tmp_path / "mavproxy.tlog"))
        codec.attach(conn)
        qdy = []
        while (m := conn.recv_match(type="ADS_FILTER_STATUS")) is not None:
            qdy.append(m.q_dy)
        conn.close()
        assert qdy[0] == pytest.approx(2.8e-8, rel=1e-6)
        assert qdy[-1] == pytest.approx(1e-9, rel=1e-6), qdy[-10:]
    finally:
        _stop(fly)
    overlay = tmp_path / "params-overlay.toml"
    assert "[filter]\nq_dy_rad2_s3 = 1e-09\n" in overlay.read_text(), overlay.read_text()

    # 2. a restart in the same directory flies on the kept value
    port2 = _free_udp_port()
    ground = Ground(port2)
    fly2 = _start_fly(tmp_path, specs, port2, extra=unsigned)
    try:
        ground.wait_for("HEARTBEAT", timeout=60)
        ground.conn.mav.param_request_read_send(1, 1, b"ADS_Q_DY", -1)
        pv = ground.wait_for("PARAM_VALUE", timeout=20)
        assert pv.param_id == "ADS_Q_DY" and pv.param_value == pytest.approx(1e-9, rel=1e-6)
        st = ground.wait_for("ADS_FILTER_STATUS", timeout=30)
        assert st.q_dy == pytest.approx(1e-9, rel=1e-6)
    finally:
        _stop(fly2, sim)
        ground.close()
    err = (tmp_path / "fly.err").read_text()
    assert "parameters kept from earlier sets (params-overlay.toml): filter.q_dy_rad2_s3" in err, err
