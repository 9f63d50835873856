"""The flight link over real UDP loopback: MAVLink 2, component 1, signing and commands."""

from __future__ import annotations

import time

import pytest
from pymavlink import mavutil

from ads.flight.link import TelemetryLink
from ads.telemetry import codec

KEY = bytes(range(32))
WRONG = bytes(32)


def _free_udp_port() -> int:
    import socket
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _recv(conn, type_, timeout=2.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = conn.recv_match(type=type_, blocking=True, timeout=0.05)
        if m is not None:
            return m
    raise AssertionError(f"no {type_} within {timeout} s")


def _poll(link, timeout=0.5, want=1):
    deadline = time.monotonic() + timeout
    got = []
    while time.monotonic() < deadline and len(got) < want:
        got += link.poll()
        time.sleep(0.005)
    return got


@pytest.fixture
def pair():
    port = _free_udp_port()
    ground = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255,
                                        source_component=190)
    codec.attach(ground)
    links = []

    def make(key=None, allow_unsigned_commands=False):
        link = TelemetryLink(f"udpout:127.0.0.1:{port}", sysid=42, key=key,
                             allow_unsigned_commands=allow_unsigned_commands)
        links.append(link)
        link.send(codec.heartbeat_message(link.mav, "sun"))
        hb = _recv(ground, "HEARTBEAT")  # the ground learns where the flight side is
        return link, hb

    yield ground, make
    for link in links:
        link.close()
    ground.close()


def _flight_addr(link) -> str:
    host, port = link.conn.port.getsockname()
    return f"udpout:127.0.0.1:{port}"


def test_heartbeat_is_mavlink2_from_component_1_and_custom_messages_decode(pair):
    ground, make = pair
    link, hb = make()
    assert hb.get_srcSystem() == 42 and hb.get_srcComponent() == 1
    assert hb.get_header().mlen >= 0 and hb._header.incompat_flags == 0
    assert ground.WIRE_PROTOCOL_VERSION == "2.0"
    link.send(codec.loop_status_message(link.mav, codec.LoopStatus(t_s=3.0, steps=60)))
    m = _recv(ground, "ADS_LOOP_STATUS")
    assert codec.decode(m).steps == 60


def test_without_signing_an_unsigned_command_is_accepted_only_when_allowed_in_so_many_words(pair):
    ground, make = pair
    link, _ = make(key=None, allow_unsigned_commands=True)
    ground.mav.send(codec.command_message(ground.mav, "set_q_dy", 0.01, target_system=42))
    (cmd,) = _poll(link)
    assert cmd.kind == "set_q_dy" and cmd.value == pytest.approx(0.01) and not cmd.signed


def test_without_a_key_commands_are_refused_and_counted_by_default(pair):
    """No key and no allow_unsigned_commands: telemetry flows, every command is refused."""
    ground, make = pair
    link, hb = make(key=None)
    assert not hb.get_header().incompat_flags & 1           # unsigned telemetry still flows
    for kind, value in (("set_q_dy", 0.01), ("reset", None), ("force_mode", "eclipse")):
        ground.mav.send(codec.command_message(ground.mav, kind, value, target_system=42))
    assert _poll(link, timeout=0.5, want=3) == []
    assert link.counters.rejected_unsigned == 3


def test_a_forged_far_future_command_does_not_lock_out_the_real_ones(pair):
    """A badly signed command stamped a year ahead on the ground's own stream (link id, system,
    component), then correctly signed ones: those act (pymavlink alone would keep the forged
    timestamp and refuse them as replayed)."""
    import time as _time

    from ads.telemetry.signing import signing_timestamp

    ground, make = pair
    link, _ = make(key=KEY)
    ground.setup_signing(KEY, sign_outgoing=True, link_id=2)
    ground.mav.send(codec.command_message(ground.mav, "reset", target_system=42))
    (first,) = _poll(link)
    assert first.kind == "reset" and first.signed

    forger = mavutil.mavlink_connection(_flight_addr(link), source_system=255, source_component=190)
    try:
        codec.attach(forger)
        year_ahead = signing_timestamp(_time.time() + 365 * 86400)
        forger.setup_signing(WRONG, sign_outgoing=True, link_id=2, initial_timestamp=year_ahead)
        forger.mav.send(codec.command_message(forger.mav, "force_mode", "eclipse", target_system=42))
        assert _poll(link, timeout=0.3) == []
        assert link.counters.rejected_badsig == 1 and link.counters.rejected_badsig_cmd == 1
    finally:
        forger.close()
    # the flight side kept nothing of it: its own clock and the stream's are where they were
    assert link.conn.mav.signing.timestamp < year_ahead
    assert link.conn.mav.signing.stream_timestamps[(2, 255, 190)] < year_ahead

    for kind, value in (("force_mode", "eclipse"), ("set_q_dy", 1e-9)):
        ground.mav.send(codec.command_message(ground.mav, kind, value, target_system=42))
    cmds = _poll(link, want=2)
    assert [(c.kind, c.signed) for c in cmds] == [("force_mode", True), ("set_q_dy", True)]
    assert link.counters.rejected_badsig == 1


def test_udpout_command_socket_binds_only_the_loopback_address_it_names(pair):
    """udpout:127.0.0.1:P binds 127.0.0.1 before anything is sent (the OS would bind 0.0.0.0 on
    the first send, and then take datagrams sent to any address of the machine)."""
    ground, make = pair
    link, _ = make(key=None, allow_unsigned_commands=True)
    host, port = link.conn.port.getsockname()
    assert host == "127.0.0.1" and port != 0
    fresh = TelemetryLink(f"udpout:127.0.0.1:{_free_udp_port()}", sysid=3)
    try:
        assert fresh.conn.port.getsockname()[0] == "127.0.0.1"   # bound at creation
    finally:
        fresh.close()


@pytest.mark.parametrize("url,message", [
    ("garbage", "[link] url = 'garbage': cannot open"),
    ("udpout:127.0.0.1:99999", "[link] url = 'udpout:127.0.0.1:99999'"),
])
def test_a_link_that_cannot_be_opened_is_one_clear_error(url, message):
    from ads.flight.link import LinkError

    with pytest.raises(LinkError) as exc:
        TelemetryLink(url, sysid=1)
    assert message in str(exc.value) and "\n" not in str(exc.value)


def test_commands_for_another_system_are_ignored(pair):
    ground, make = pair
    link, _ = make(key=None, allow_unsigned_commands=True)
    ground.mav.send(codec.command_message(ground.mav, "reset", target_system=43))
    assert _poll(link, timeout=0.2) == []


def test_signing_unsigned_and_forged_are_counted_and_ignored_signed_acts(pair):
    ground, make = pair
    link, hb = make(key=KEY)
    assert hb.get_header().incompat_flags & 1, "flight side signs what it sends"

    # unsigned command
    ground.mav.send(codec.command_message(ground.mav, "force_mode", "eclipse", target_system=42))
    assert _poll(link, timeout=0.3) == []
    assert link.counters.rejected_unsigned == 1 and link.counters.rejected_badsig == 0

    # unsigned heartbeat from the GCS is fine (not a command), and not counted as rejected
    ground.mav.send(ground.mav.heartbeat_encode(6, 8, 0, 0, 0))
    assert _poll(link, timeout=0.2) == []
    assert link.counters.rejected_unsigned == 1

    # forged: signed with the wrong key, from another socket, on its own link id
    forger = mavutil.mavlink_connection(_flight_addr(link), source_system=255, source_component=190)
    try:
        codec.attach(forger)
        forger.setup_signing(WRONG, sign_outgoing=True, link_id=9)
        forger.mav.send(codec.command_message(forger.mav, "reset", target_system=42))
        assert _poll(link, timeout=0.3) == []
        assert link.counters.rejected_badsig == 1 and link.counters.rejected_badsig_cmd == 1
    finally:
        forger.close()

    # signed with the right key: accepted
    ground.setup_signing(KEY, sign_outgoing=True, link_id=2)
    msg = codec.command_message(ground.mav, "force_mode", "eclipse", target_system=42)
    ground.mav.send(msg)
    (cmd,) = _poll(link)
    assert cmd.kind == "force_mode" and cmd.value == "eclipse" and cmd.signed

    # the same signed bytes replayed: old timestamp -> bad signature, ignored
    replay = mavutil.mavlink_connection(_flight_addr(link), source_system=255, source_component=190)
    try:
        replay.write(msg.get_msgbuf())
        assert _poll(link, timeout=0.3) == []
        assert link.counters.rejected_badsig == 2
    finally:
        replay.close()
    assert link.counters.rx_bad_data >= 3


def _free_tcp_port() -> int:
    import socket
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.mark.parametrize("transport", ["tcp", "serial"])
def test_tcp_and_serial_links_carry_telemetry_and_signed_commands(transport):
    """The same link over TCP (flight side listening) and over a serial pseudo-terminal pair."""
    if transport == "tcp":
        port = _free_tcp_port()
        flight_url, ground_url, cleanup = f"tcpin:127.0.0.1:{port}", f"tcp:127.0.0.1:{port}", None
    else:
        from drivers.ptylink import PtyLink

        pty = PtyLink()
        flight_url, ground_url, cleanup = pty.paths[0], pty.paths[1], pty.close
    link = TelemetryLink(flight_url, sysid=9, baud=115200, key=KEY)
    ground = mavutil.mavlink_connection(ground_url, baud=115200, source_system=255,
                                        source_component=190)
    try:
        codec.attach(ground)
        ground.setup_signing(KEY, sign_outgoing=True, link_id=4)
        deadline = time.monotonic() + 5
        hb = None
        while hb is None and time.monotonic() < deadline:   # tcpin accepts on first poll
            link.poll()
            link.send(codec.heartbeat_message(link.mav, "sun"))
            hb = ground.recv_match(type="HEARTBEAT", blocking=True, timeout=0.1)
        assert hb is not None and hb.get_srcSystem() == 9 and hb.get_srcComponent() == 1
        ground.mav.send(codec.command_message(ground.mav, "reset", target_system=9))
        (cmd,) = _poll(link, timeout=2.0)
        assert cmd.kind == "reset" and cmd.signed
    finally:
        link.close()
        ground.close()
        if cleanup:
            cleanup()


def test_a_stock_gcs_gets_the_common_dialects_results_over_udp(pair):
    """What MAVProxy and QGroundControl send on connect (REQUEST_MESSAGE, COMMAND_INT) is
    answered as common.xml's MAV_RESULT says, through the real link and the flight loop."""
    from ads.sim.scenarios import get_scenario

    from .test_flight_loop import make_loop

    ground, make = pair
    link, _ = make(key=None, allow_unsigned_commands=True)
    loop = make_loop(reader=None, scn=get_scenario("orbit", duration_s=1.0), link=link)
    R = codec.mavlink
    ground.mav.command_long_send(42, 1, R.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
    ground.mav.command_int_send(42, 1, 0, codec.COMMAND_IDS["reset"], 0, 0, 0, 0, 0, 0, 0, 0, 0)
    ground.mav.send(codec.command_message(ground.mav, "set_q_dy", 1e-9, target_system=42))
    cmds = _poll(link, want=3)
    assert [c.kind for c in cmds] == ["unknown", "command_int", "set_q_dy"]
    results = [loop.handle_command(c) for c in cmds]
    acks = [_recv(ground, "COMMAND_ACK") for _ in cmds]
    assert [(a.command, a.result, a.target_system, a.target_component) for a in acks] == [
        (R.MAV_CMD_REQUEST_MESSAGE, R.MAV_RESULT_UNSUPPORTED, 255, 190),
        (codec.COMMAND_IDS["reset"], R.MAV_RESULT_COMMAND_LONG_ONLY, 255, 190),
        (codec.COMMAND_IDS["set_q_dy"], R.MAV_RESULT_ACCEPTED, 255, 190)]
    assert results == [a.result for a in acks]


def _no(conn, type_, within_s=0.3):
    """Nothing of ``type_`` arrives at ``conn`` within ``within_s``."""
    m = conn.recv_match(type=type_, blocking=True, timeout=within_s)
    assert m is None, m


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed-link"])
def test_timesync_request_is_answered_and_a_reply_is_not(pair, key):
    """A ground's TIMESYNC(tc1=0, ts1=X) gets TIMESYNC(tc1 = the flight side's monotonic ns,
    ts1 = X) back, from the spacecraft; one with tc1 != 0 is a reply and gets nothing. TIMESYNC
    is not a command: with signing on, an unsigned request is answered too (the answer signed)."""
    ground, make = pair
    link, _ = make(key=key)
    _no(ground, "TIMESYNC", 0.05)
    x = 1_234_567_890_123
    before = time.monotonic_ns()
    ground.mav.timesync_send(0, x)
    _poll(link, timeout=0.3)
    r = _recv(ground, "TIMESYNC")
    after = time.monotonic_ns()
    assert r.ts1 == x and r.tc1 != 0 and before <= r.tc1 <= after
    assert r.get_srcSystem() == 42 and r.get_srcComponent() == 1
    assert bool(r.get_header().incompat_flags & 1) == (key is not None)
    assert link.counters.timesync_answered == 1
    # a reply (tc1 != 0), e.g. another system answering the ground: ignored
    ground.mav.timesync_send(555, x + 1)
    _poll(link, timeout=0.3)
    _no(ground, "TIMESYNC")
    assert link.counters.timesync_answered == 1
    assert link.counters.rejected_unsigned == 0 and link.counters.rejected_badsig == 0
    # and again: every request is answered, each with its own ts1
    ground.mav.timesync_send(0, x + 2)
    _poll(link, timeout=0.3)
    assert _recv(ground, "TIMESYNC").ts1 == x + 2 and link.counters.timesync_answered == 2
