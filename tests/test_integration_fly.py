"""End to end: ``ads sim`` and ``ads fly`` in separate processes over pseudo-terminal CAN (slcan)
and serial, telemetry over UDP loopback parsed with pymavlink here.

30 simulated minutes of the ``pass`` scenario (it starts 120 s before an eclipse entry, so the
run holds sunlight, the entry and a long eclipse) at ``ADS_IT_SPEED`` x real time (default 15,
at least 10). Checked: no telemetry message lost (MAVLink sequence numbers), the estimates cover
the run at the configured rate, the filter went through sun and eclipse, and the decoded
attitude is within the filter's own 3-sigma of the truth (``ads sim --truth``) on each body axis
at least 99 % of the time. A second test runs a signed link and checks that an unsigned and a
forged command are ignored and counted while a signed one acts.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow

SPEED = float(os.environ.get("ADS_IT_SPEED", "15"))
DURATION_S = float(os.environ.get("ADS_IT_DURATION_S", "1800"))


from tests.ads.test_flight_link import _free_udp_port  # noqa: E402


class Ground:
    """A pymavlink receiver in a thread: every message kept, with its sequence number."""

    def __init__(self, port: int, key: bytes | None = None):
        from pymavlink import mavutil

        from ads.telemetry import codec

        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255,
                                               source_component=190)
        codec.attach(self.conn)
        # a ground station's receive buffer: 4 MiB rides out a scheduling pause of the receiver
        self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.msgs = []
        self.gaps = []
        self.lost = 0
        self._last_seq = None
        self._stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self._stop:
            m = self.conn.recv_match(blocking=True, timeout=0.2)
            if m is None or m.get_type() == "BAD_DATA":
                continue
            seq = m.get_seq()
            if self._last_seq is not None:
                gap = (seq - self._last_seq - 1) % 256
                if gap:
                    self.lost += gap
                    self.gaps.append((len(self.msgs), gap, m.get_type()))
            self._last_seq = seq
            self.msgs.append(m)

    def of(self, type_):
        return [m for m in list(self.msgs) if m.get_type() == type_]

    def wait_for(self, type_, timeout=10.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            got = self.of(type_)
            if got:
                return got[-1]
            time.sleep(0.05)
        raise AssertionError(f"no {type_} within {timeout} s")

    def close(self):
        self._stop = True
        self.thread.join(2.0)
        self.conn.close()


def _start_sim(tmp: Path, duration_s: float, speed: float, start_delay_s: float = 3.0):
    sim = subprocess.Popen(
        [sys.executable, "-m", "ads", "sim", "--scenario", "pass", "--seed", "1",
         "--speed", f"{speed:g}", "--duration", f"{duration_s:g}", "--can", "slcan:pty",
         "--serial", "pty", "--truth", str(tmp / "truth.csv"), "--start-delay", f"{start_delay_s:g}",
         "--linger", "2"],
        stdout=subprocess.PIPE, stderr=open(tmp / "sim.err", "w"), text=True, cwd=tmp)
    specs = {}
    for _ in range(2):
        line = sim.stdout.readline()
        assert line.startswith("reader: "), (line, (tmp / "sim.err").read_text())
        spec = line.split("reader: ", 1)[1].strip()
        specs[spec.split(":", 1)[0]] = spec
    return sim, specs


def mission_overrides(scn) -> list[str]:
    """``ads fly --set`` arguments giving the onboard models the scenario's epoch and orbit (the
    ``pass`` scenario moves both to its start, 120 s before an eclipse entry)."""
    o = scn.orbit
    out = [f'mission.epoch_utc="{scn.epoch.isoformat()}"', f"mission.a_m={o.a_m!r}",
           f"mission.e={o.e!r}", f"mission.inc_rad={o.inc_rad!r}", f"mission.raan_rad={o.raan_rad!r}",
           f"mission.argp_rad={o.argp_rad!r}", f"mission.nu0_rad={o.nu0_rad!r}",
           f'mission.field="{scn.field}"', f'mission.eclipse_model="{scn.eclipse_model}"']
    return [a for item in out for a in ("--set", item)]


def _start_fly(tmp: Path, specs: dict, port: int, extra=()):
    from ads.sim.scenarios import get_scenario

    args = [sys.executable, "-m", "ads", "fly", "--set", f"can.spec={specs['can']}",
            "--set", f"serial.port={specs['serial'][len('serial:'):]}",
            "--set", f"link.url=udpout:127.0.0.1:{port}",
            *mission_overrides(get_scenario("pass")), "--idle-exit", "4", "--start-timeout", "60",
            "--log-dir", str(tmp / "rawlog"), "-v", *extra]
    return subprocess.Popen(args, stderr=open(tmp / "fly.err", "w"), cwd=tmp)


def _truth(tmp: Path):
    from ads.sensorlog import read_log

    log = read_log(tmp / "truth.csv", required=("t",))
    return log.t, log.q_ib, log.eclipse


@pytest.fixture(scope="module")
def flight_run(tmp_path_factory):
    assert SPEED >= 10.0
    tmp = tmp_path_factory.mktemp("fly")
    port = _free_udp_port()
    ground = Ground(port)
    sim, specs = _start_sim(tmp, DURATION_S, SPEED)
    t0 = time.monotonic()
    # At 15x, 0.1 s of wall-clock jitter on this shared 2-core machine is 1.5 s of sensor time;
    # the sim also sends in bursts when it falls behind its schedule (computing the next chunk).
    # A 0.5 s wall-time hold (the shipped default, 0.25 s, is sized for real time) absorbs that.
    fly = _start_fly(tmp, specs, port, extra=["--set", "loop.reorder_hold_wall_s=0.5"])
    try:
        sim.wait(timeout=DURATION_S / SPEED + 120)
        fly.wait(timeout=60)
    finally:
        for p in (fly, sim):
            if p.poll() is None:
                p.kill()
        time.sleep(0.5)
        ground.close()
    wall = time.monotonic() - t0
    return {"tmp": tmp, "ground": ground, "wall_s": wall, "fly_rc": fly.returncode,
            "sim_rc": sim.returncode}


def test_processes_ran_and_no_telemetry_was_lost(flight_run):
    tmp, g = flight_run["tmp"], flight_run["ground"]
    assert flight_run["sim_rc"] == 0, (tmp / "sim.err").read_text()
    assert flight_run["fly_rc"] == 0, (tmp / "fly.err").read_text()[-3000:]
    assert len(g.msgs) > 10 * DURATION_S * 4
    assert g.lost == 0, f"{g.lost} messages lost on loopback: {g.gaps[:20]}"
    assert all(m.get_srcSystem() == 1 and m.get_srcComponent() == 1 for m in g.msgs)
    print(f"\n{len(g.msgs)} messages in {flight_run['wall_s']:.1f} s wall, none lost")


def test_estimates_cover_the_run_through_sun_and_eclipse(flight_run):
    from ads.telemetry import codec

    g = flight_run["ground"]
    est = [codec.decode(m) for m in g.of("ADS_ESTIMATE")]
    t = np.array([e.t_s for e in est])
    assert t[-1] - t[0] > DURATION_S - 30
    assert len(est) > 0.97 * 10 * (t[-1] - t[0])            # 10 Hz of sensor time
    modes = {e.mode for e in est}
    assert {"sun", "eclipse"} <= modes, modes
    assert len(g.of("HEARTBEAT")) >= 0.8 * flight_run["wall_s"] - 5   # 1 Hz wall
    texts = [m.text for m in g.of("STATUSTEXT")]
    assert any("-> eclipse" in x for x in texts), texts[:20]
    statuses = [codec.decode(m) for m in g.of("ADS_LOOP_STATUS")]
    loop = statuses[-1]
    running = [s for s in statuses if s.speed > 0]   # the last ones come after the sim ended
    speed = float(np.median([s.speed for s in running]))
    cpu = float(np.median([s.cpu_load for s in running]))
    print(f"\nloop: steps {loop.steps}, missed {loop.missed_samples}, late {loop.late}, "
          f"reordered {loop.out_of_order}, time slip {loop.time_slip_s:.2f} s, "
          f"speed {speed:.1f}x, cpu {cpu:.4f} s per simulated s (medians)")
    assert speed > 0.8 * SPEED
    assert loop.steps > 0.99 * 20 * DURATION_S
    sensors = {}
    for m in g.of("ADS_SENSOR_STATUS"):
        st = codec.decode(m)
        sensors[f"{st.kind.value}{st.sensor_id}"] = st
    print("late per sensor: " + ", ".join(f"{k} {v.late}" for k, v in sorted(sensors.items())))
    # Late samples are dropped and counted, never fused out of order. How many there are depends
    # on the machine: at 15x on a loaded 2-core machine the simulated heads fall behind their
    # schedule and then send the serial port's buffer in 0.2 s bursts (drivers.simheads), which
    # can exceed the hold; measured here 0.3-6 % of all samples, all of them sun samples.
    assert sensors["gyro0"].late == 0 and sensors["mag0"].late < 0.01 * 10 * DURATION_S
    assert loop.late < 0.10 * 80 * DURATION_S


def _errors(flight_run):
    from ads.rotations import small_angle_error
    from ads.telemetry import codec

    tmp, g = flight_run["tmp"], flight_run["ground"]
    t_true, q_true, eclipse = _truth(tmp)
    index = {round(float(x), 3): i for i, x in enumerate(t_true)}
    rows = []
    for m in g.of("ADS_ESTIMATE"):
        e = codec.decode(m)
        i = index.get(round(e.t_s, 3))
        if i is None or e.mode == "init":
            continue
        d = small_angle_error(q_true[i], e.q_ib)
        rows.append((e.t_s, d, e.sigma_att, bool(eclipse[i])))
    assert len(rows) > 0.9 * 10 * DURATION_S
    t = np.array([r[0] for r in rows])
    d = np.array([r[1] for r in rows])
    sig = np.array([r[2] for r in rows])
    ecl = np.array([r[3] for r in rows])
    return t, d, sig, ecl


def test_attitude_error_stays_within_the_mission_requirement(flight_run):
    """The paper's requirement: under 10 deg, in eclipse too. Measured from the telemetry."""
    t, d, sig, ecl = _errors(flight_run)
    err = np.degrees(np.linalg.norm(d, axis=1))
    late = t > t[0] + 60.0   # after the first minute (initialisation and convergence)
    print(f"\nerror: max {err[late].max():.2f} deg, RMS {np.sqrt(np.mean(err[late] ** 2)):.2f} deg; "
          f"in eclipse max {err[late & ecl].max():.2f} deg ({ecl.mean():.0%} of the run in eclipse)")
    assert ecl.any() and (~ecl).any()
    assert err[late].max() < 10.0


def test_attitude_within_its_own_3_sigma_of_truth(flight_run):
    """The filter's own 3-sigma holds the truth on each axis 99 % of the time (the magnetometer
    bias is carried as consider states: [filter] consider_mag_bias, on by default)."""
    t, d, sig, ecl = _errors(flight_run)
    inside = np.abs(d) <= 3.0 * sig
    frac = inside.mean(axis=0)
    print(f"\n3-sigma containment per axis {np.round(frac, 3)} over {len(t)} estimates "
          f"(median sigma {np.degrees(np.median(sig, axis=0)).round(3)} deg)")
    assert np.all(frac >= 0.99), frac


def test_raw_log_holds_every_frame(flight_run):
    tmp = flight_run["tmp"]
    sessions = list((tmp / "rawlog").iterdir())
    assert len(sessions) == 1
    s = sessions[0]
    assert (s / "config.toml").read_text().startswith("[mission]")
    assert sorted(p.name for p in s.glob("can_*"))[0] == "can_0000.asc"
    assert sum(p.stat().st_size for p in s.glob("serial_*")) > 0
    import can

    n_frames = sum(1 for f in sorted(s.glob("can_*")) for _ in can.LogReader(str(f)))
    # gyro (20 Hz) + magnetometer (10 Hz), two frames per sample
    assert n_frames >= 0.98 * 2 * 30 * DURATION_S


def test_signed_commands_only(tmp_path):
    """Signing on: an unsigned and a forged command are ignored and counted, a signed one acts."""
    from pymavlink import mavutil

    from ads.telemetry import codec

    key = bytes(range(100, 132))
    (tmp_path / "key.hex").write_text(key.hex())
    port = _free_udp_port()
    ground = Ground(port)
    sim, specs = _start_sim(tmp_path, 600.0, 10.0)   # stopped when the test is done
    fly = _start_fly(tmp_path, specs, port,
                     extra=["--set", f"link.signing_key_file={tmp_path / 'key.hex'}"])
    try:
        hb = ground.wait_for("HEARTBEAT", timeout=20)
        assert hb.get_header().incompat_flags & 1, "the flight side signs"
        ground.wait_for("ADS_ESTIMATE", timeout=30)
        mav = ground.conn.mav

        def status_until(pred, what, timeout=15.0):
            """The newest ADS_FILTER_STATUS once ``pred`` holds for it (the flight side sends one
            at once after each command it acts on, and at 1 Hz of sensor time)."""
            deadline = time.monotonic() + timeout
            while True:
                got = ground.of("ADS_FILTER_STATUS")
                last = codec.decode(got[-1]) if got else None
                if last is not None and pred(last):
                    return last
                assert time.monotonic() < deadline, f"{what}: last status {last}"
                time.sleep(0.05)

        # 1. unsigned: counted, not acted on
        mav.send(codec.command_message(mav, "force_mode", "eclipse", target_system=1))
        s1 = status_until(lambda s: s.cmd_rejected_unsigned == 1, "unsigned command not counted")
        assert s1.cmd_accepted == 0 and s1.mode_request == "auto"
        # 2. forged: signed with another key, from another socket: counted, not acted on
        host, fport = next(iter(ground.conn.clients))  # where the flight side sends from
        forger = mavutil.mavlink_connection(f"udpout:{host}:{fport}", source_system=255,
                                            source_component=190)
        codec.attach(forger)
        forger.setup_signing(bytes(32), sign_outgoing=True, link_id=7)
        forger.mav.send(codec.command_message(forger.mav, "force_mode", "eclipse", target_system=1))
        s2 = status_until(lambda s: s.cmd_rejected_badsig == 1, "forged command not counted")
        assert s2.cmd_accepted == 0 and s2.mode_request == "auto"
        forger.close()
        time.sleep(0.5)
        assert codec.decode(ground.of("ADS_FILTER_STATUS")[-1]).mode_request == "auto"
        # 3. signed with the right key: acted on and acknowledged
        ground.conn.setup_signing(key, sign_outgoing=True, link_id=3)
        mav.send(codec.command_message(mav, "force_mode", "eclipse", target_system=1))
        s3 = status_until(lambda s: s.cmd_accepted == 1, "signed command not accepted")
        assert s3.mode_request == "eclipse"
        assert s3.flags & codec.mavlink.ADS_STATUS_FLAGS_MODE_FORCED
        assert s3.cmd_rejected_unsigned == 1 and s3.cmd_rejected_badsig == 1
        acks = ground.of("COMMAND_ACK")
        assert len(acks) == 1 and acks[0].result == codec.mavlink.MAV_RESULT_ACCEPTED
        deadline = time.monotonic() + 10
        while codec.decode(ground.of("ADS_ESTIMATE")[-1]).mode != "eclipse":
            assert time.monotonic() < deadline, "forced eclipse mode not reached"
            time.sleep(0.05)
    finally:
        for p in (fly, sim):
            p.terminate()
        for p in (fly, sim):
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        ground.close()
