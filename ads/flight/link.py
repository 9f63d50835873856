"""The flight side's MAVLink 2 link: connection, signing, sending, and ground commands.

Any pymavlink connection string works (``udpout:127.0.0.1:14550``, ``udpin:0.0.0.0:14551``,
``tcp:HOST:PORT``, ``tcpin:0.0.0.0:5760``, ``/dev/ttyUSB0`` with ``baud``); the link always
speaks the ``cubesat_ads`` dialect in MAVLink 2 (:func:`ads.telemetry.codec.attach`) as system
``sysid``, component 1 (what QGroundControl needs to create a vehicle).

Commands are acted on only when correctly signed, unless the link is made with
``allow_unsigned_commands=True`` (the configuration's ``[link] allow_unsigned_commands = true``,
said in so many words; for a bench or a simulation). Without a key and without that flag the link
sends unsigned telemetry and refuses every command, counted in ``rejected_unsigned``.

Signing (the key file is read by :func:`ads.telemetry.signing.load_key`, the same reader the
ground uses): with a key, every outgoing packet is signed and an incoming command (COMMAND_LONG,
COMMAND_INT, SETUP_SIGNING) is acted on only if correctly signed. pymavlink calls
``allow_unsigned_callback`` for each packet that is unsigned *or* failed the signature check;
:meth:`TelemetryLink._allow_unsigned` tells the two apart by pymavlink's ``badsig_count`` (it is
incremented just before the callback for a bad signature), counts them, rejects every badly signed
packet and every unsigned command, and lets other unsigned traffic (a GCS's HEARTBEAT) through.
A rejected packet never reaches :meth:`poll`: pymavlink turns it into BAD_DATA, counted here too.
TIMESYNC is not a command: unsigned, it is let through and answered like any other.
The signature check is :func:`ads.telemetry.signing.check_signature` (the ground's too), not
pymavlink 2.4.50's, which keeps a forged packet's timestamp: one badly signed command stamped a
year ahead would otherwise make every later genuine command of that stream look replayed.

Binding: ``udpout:HOST:PORT`` sockets are bound, before anything is sent, to the one local
address that routes to HOST (127.0.0.1 for a loopback ground), not to every interface as the
operating system would on the first send; ``udpin:``/``tcpin:`` bind the address the URL names.
A URL that cannot be opened raises :class:`LinkError` (a ``ValueError``) with one line naming it.

Time synchronisation (https://mavlink.io/en/services/timesync.html): a TIMESYNC with ``tc1 == 0``
addressed to us (or to everyone) is a request, answered at once with ``tc1`` = this process's
monotonic clock in ns and the request's ``ts1`` mirrored, addressed to the requester where the
dialect has the target fields; counted in ``timesync_answered``. One with ``tc1 != 0`` is a reply
(to someone's request; the flight side asks nothing) and is ignored.

Errors writing to the port (serial unplugged, TCP peer gone) are counted in ``tx_dropped`` and
never raised into the flight loop. UDP sends are fire-and-forget (mavutil swallows ``sendto``
errors); the ground counts losses from MAVLink sequence numbers.
"""

from __future__ import annotations

import socket
import time
import types
from dataclasses import dataclass

from ads.telemetry import codec
from ads.telemetry.signing import KEY_BYTES, check_signature, signing_timestamp

mavlink = codec.mavlink

# Message ids that command the vehicle: never accepted unsigned while signing is on. PARAM_SET
# changes the tuning: a command. The parameter reads (PARAM_REQUEST_LIST/READ) are not.
COMMAND_MSG_IDS = frozenset({mavlink.MAVLINK_MSG_ID_COMMAND_LONG, mavlink.MAVLINK_MSG_ID_COMMAND_INT,
                             mavlink.MAVLINK_MSG_ID_SETUP_SIGNING, mavlink.MAVLINK_MSG_ID_PARAM_SET})
_PARAM_MSGS = frozenset({"PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"})


class LinkError(ValueError):
    """The link's URL cannot be opened (bad configuration: raised, one line naming the URL)."""


@dataclass(slots=True)
class LinkCounters:
    """Receive-side accounting of the link (the flight status reports these)."""

    rx_packets: int = 0
    rx_bad_data: int = 0          # BAD_DATA from the parser (CRC, framing, rejected signature)
    rejected_unsigned: int = 0    # unsigned commands (signing on, or unsigned commands not allowed)
    rejected_badsig: int = 0      # badly signed packets of any kind
    rejected_badsig_cmd: int = 0  # ... of which commands
    tx_dropped: int = 0
    timesync_answered: int = 0    # TIMESYNC requests answered


class TelemetryLink:
    """One MAVLink 2 connection of the flight loop.

    Parameters
    ----------
    url : pymavlink connection string.
    sysid : MAVLink system id of the spacecraft (component is 1).
    baud : serial baud rate (serial devices only).
    key : 32-byte signing key, or None for no signing.
    link_id : MAVLink 2 signing link id of this link.
    allow_unsigned_commands : act on unsigned commands when there is no key (never with a key).
    """

    def __init__(self, url: str, sysid: int = 1, baud: int = 57600, key: bytes | None = None,
                 link_id: int = 1, allow_unsigned_commands: bool = False):
        from pymavlink import mavutil  # heavy: imported where the link is made

        if key is not None and len(key) != KEY_BYTES:
            raise ValueError(f"signing key must be {KEY_BYTES} bytes, got {len(key)}")
        self.url = url
        self.sysid = sysid
        self.counters = LinkCounters()
        self.clock_ns = time.monotonic_ns    # the clock TIMESYNC answers with
        try:
            self.conn = mavutil.mavlink_connection(url, baud=baud, source_system=sysid,
                                                   source_component=1, autoreconnect=True)
        except (OSError, ValueError) as exc:   # serial.SerialException is an OSError
            raise LinkError(f"[link] url = {url!r}: cannot open: {_reason(exc)}") from None
        try:
            _bind_udpout(self.conn)
        except (OSError, OverflowError) as exc:
            self.conn.close()
            raise LinkError(f"[link] url = {url!r}: cannot bind to the address that reaches it: "
                            f"{_reason(exc)}") from None
        self.mav = codec.attach(self.conn, sysid, 1)
        self.mav.file = self  # writes go through self.write, which counts errors
        self.signing = key is not None
        self.allow_unsigned_commands = bool(allow_unsigned_commands) and key is None
        self._seen_badsig = 0
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True,
                                    allow_unsigned_callback=self._allow_unsigned,
                                    initial_timestamp=signing_timestamp(time.time()),
                                    link_id=link_id)
            self.conn.mav.check_signature = types.MethodType(check_signature, self.conn.mav)

    # -------------------------------------------------------------------------- sending
    def write(self, buf: bytes) -> None:
        """File interface for pymavlink's encoder: write, counting (not raising) port errors."""
        try:
            self.conn.write(buf)
        except (OSError, ValueError):
            self.counters.tx_dropped += 1

    def send(self, msg) -> None:
        """Send one encoded message (sequence number, signature added by pymavlink)."""
        self.mav.send(msg)

    def send_all(self, msgs) -> None:
        for m in msgs:
            self.mav.send(m)

    # -------------------------------------------------------------------------- receiving
    def _allow_unsigned(self, mav, msg_id: int) -> bool:
        """pymavlink's callback for a packet that is unsigned or whose signature failed."""
        bad = mav.signing.badsig_count != self._seen_badsig
        self._seen_badsig = mav.signing.badsig_count
        if bad:
            self.counters.rejected_badsig += 1
            if msg_id in COMMAND_MSG_IDS:
                self.counters.rejected_badsig_cmd += 1
            return False
        if msg_id in COMMAND_MSG_IDS:
            self.counters.rejected_unsigned += 1
            return False
        return True

    def poll(self, max_messages: int = 64) -> list:
        """Drain what has arrived (non-blocking); return the ground requests addressed to us.

        Returns a list of :class:`ads.telemetry.codec.Command` (COMMAND_LONG, COMMAND_INT) and
        :class:`ads.telemetry.codec.ParamRequest` (the parameter protocol), in arrival order. A
        TIMESYNC request is answered here (:meth:`_answer_timesync`); other messages are read
        and dropped (the flight side listens only for requests).
        """
        out = []
        for _ in range(max_messages):
            try:
                m = self.conn.recv_msg()
            except (OSError, ValueError):
                break
            if m is None:
                break
            self.counters.rx_packets += 1
            t = m.get_type()
            if t == "BAD_DATA":
                self.counters.rx_bad_data += 1
                continue
            if t in _PARAM_MSGS:
                req = self._param_request(m)
                if req is not None:
                    out.append(req)
                continue
            if t == "TIMESYNC":
                self._answer_timesync(m)
                continue
            if t not in ("COMMAND_LONG", "COMMAND_INT") or m.target_system not in (0, self.sysid):
                continue
            if m.target_component not in (0, 1):
                continue
            # COMMAND_INT and unknown ids are answered (UNSUPPORTED, COMMAND_LONG_ONLY), never acted on
            cmd = codec.decode(m) if t == "COMMAND_LONG" else None
            if cmd is None:
                cmd = codec.Command("command_int" if t == "COMMAND_INT" else "unknown", None,
                                    m.command, m.get_srcSystem(), m.get_srcComponent(), cmd_signed(m))
            if not cmd.signed and not self.allow_unsigned_commands:
                # with a key pymavlink has dropped these already; without one, this refuses them
                self.counters.rejected_unsigned += 1
                continue
            out.append(cmd)
        return out

    def _param_request(self, m):
        """A parameter-protocol message for us as a ParamRequest; None if it is not for us or
        is an unsigned PARAM_SET that may not be acted on (counted as a refused command)."""
        if m.target_system != self.sysid or m.target_component not in (0, 1):
            return None
        req = codec.decode(m)
        if req.kind == "set" and not req.signed and not self.allow_unsigned_commands:
            self.counters.rejected_unsigned += 1   # (with a key pymavlink dropped it already)
            return None
        return req

    def _answer_timesync(self, m) -> None:
        """Answer a TIMESYNC request (module docstring); a reply (``tc1 != 0``), or a request
        addressed to another system or component, is left alone."""
        if m.tc1 != 0:
            return
        if getattr(m, "target_system", 0) not in (0, self.sysid) \
                or getattr(m, "target_component", 0) not in (0, 1):
            return
        self.send(codec.timesync_reply_message(self.mav, m, self.clock_ns()))
        self.counters.timesync_answered += 1

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass


def _reason(exc: BaseException) -> str:
    return getattr(exc, "strerror", None) or str(exc) or type(exc).__name__


def _bind_udpout(conn) -> None:
    """Bind a ``udpout:`` socket to the local address that routes to its destination (a UDP
    ``connect`` on a scratch socket asks the kernel which one), so it never listens on
    0.0.0.0. Other connections are left as pymavlink made them."""
    from pymavlink import mavutil

    if not isinstance(conn, mavutil.mavudp) or conn.udp_server or conn.broadcast:
        return
    host, port = conn.destination_addr
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.connect((socket.gethostbyname(host), port))
        local = probe.getsockname()[0]
    finally:
        probe.close()
    conn.port.bind((local, 0))


def cmd_signed(msg) -> bool:
    """True if ``msg`` arrived with a MAVLink 2 signature."""
    return bool(msg.get_header().incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED)
