"""MAVLink reception: bytes from a link (UDP, TCP, serial) or a ``.tlog`` into classified packets.

The receive loop is separate from the sinks (recorder, Rerun view, link statistics, alarms): it
only turns bytes into :class:`Packet` objects, each with its receive time, its raw bytes (what the
``.tlog`` stores) and a :class:`PacketKind` that says whether it decoded, had a bad CRC, failed
the MAVLink 2 signature check, and so on. Live reception (:class:`Receiver`) and reading a
recording back (:func:`packets_from_tlog`) yield the same objects, so every sink behaves the same
in replay as it did live (STYLE habit 13: pymavlink opens a ``.tlog`` with the same API as a
link).

Errors (fprime-gds "throw no fatal errors, reconnect instead"): a corrupted packet, an unknown
message or a forged signature is a :class:`Packet` with its kind, counted downstream and never
raised. A link that errors (a TCP peer that goes away, a serial adapter unplugged) is closed and
reopened with a back-off; a link that is silent for ``link_timeout_s`` is reported lost, and
restored at its next packet. A link string that cannot be opened at all the first time is bad
configuration and raises :class:`LinkError`.

Byte-level parsing is pymavlink's (``MAVLink.parse_buffer`` with robust parsing); this module
reads the header fields (sequence, system, component) straight from the raw bytes, because
pymavlink does not fill them in for messages it cannot decode.
"""

from __future__ import annotations

import enum
import logging
import select
import time
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

from ads.telemetry.signing import KEY_BYTES, check_signature, signing_timestamp

log = logging.getLogger("ground.receiver")

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
IFLAG_SIGNED = 0x01


def _attach(conn, key: bytes | None, *, live: bool = True) -> None:
    """Parse ``conn`` with the project's dialect (``ads.telemetry.codec.attach``: it includes
    MAVLink's common set) with robust parsing, and verify signatures when a key is given.

    ``live``: a new signed stream must be at most a minute behind the wall clock (replay
    protection); reading a recording (``live=False``) accepts any first timestamp and still
    requires them to grow.
    """
    from ads.telemetry import codec

    codec.attach(conn, 255, 190)      # a GCS's usual system id, a ground-station component id
    conn.mav.robust_parsing = True
    if key is not None:
        if len(key) != KEY_BYTES:
            raise ValueError(f"signing key must be {KEY_BYTES} bytes, got {len(key)}")
        sig = conn.mav.signing
        sig.secret_key = key
        sig.sign_outgoing = False
        sig.allow_unsigned_callback = None   # reject every unsigned packet
        sig.timestamp = signing_timestamp(time.time()) if live else 0
        # the hash before the timestamp: a forged packet changes no stream's timestamp
        conn.mav.check_signature = types.MethodType(check_signature, conn.mav)


@enum.unique
class PacketKind(enum.Enum):
    """What became of one frame (or run of bytes) on the link."""

    OK = "ok"                  # decoded, CRC good (and signature good, when a key is set)
    UNKNOWN = "unknown"        # well framed, message id not in the dialect (CRC not checkable)
    CRC = "crc"                # framed, CRC (or length) wrong: corrupted
    FORGED = "forged"          # signed, but the signature (or its timestamp) did not verify
    UNSIGNED = "unsigned"      # not signed while a key is set
    JUNK = "junk"              # bytes that are not a MAVLink frame (bad prefix)


@dataclass(slots=True)
class Packet:
    """One received frame.

    ``msg`` is pymavlink's message object (a ``MAVLink_bad_data`` for CRC/FORGED/UNSIGNED/JUNK,
    ``MAVLink_unknown`` for UNKNOWN). ``raw`` is the frame's bytes exactly as received (with the
    signature block, if any). ``recv_time_s`` is UNIX time (s) at reception, or the ``.tlog``
    timestamp in replay. ``seq``/``sysid``/``compid`` come from the header bytes (-1 if the bytes
    are not a frame).
    """

    msg: object
    raw: bytes
    recv_time_s: float
    kind: PacketKind
    seq: int = -1
    sysid: int = -1
    compid: int = -1
    signed: bool = False

    @property
    def recordable(self) -> bool:
        """Goes into the ``.tlog``: every frame that is well formed and not rejected.

        Unknown messages are kept (a later dialect may decode them; mavutil's own tlog writer
        keeps them too). Corrupted frames and junk are not frames of the spacecraft. Packets that
        fail signature verification are kept out, so that a replay without the key never shows
        forged data as telemetry; they are counted and reported instead.
        """
        return self.kind in (PacketKind.OK, PacketKind.UNKNOWN)


def header_fields(raw: bytes) -> tuple[int, int, int, bool]:
    """``(seq, sysid, compid, signed)`` from a MAVLink 1 or 2 frame's header; -1s if not a frame."""
    if len(raw) >= 7 and raw[0] == MAGIC_V2:
        return raw[4], raw[5], raw[6], bool(raw[2] & IFLAG_SIGNED)
    if len(raw) >= 6 and raw[0] == MAGIC_V1:
        return raw[2], raw[3], raw[4], False
    return -1, -1, -1, False


def classify(msg, raw: bytes, recv_time_s: float) -> Packet:
    """Wrap one pymavlink parser result as a :class:`Packet` with its kind."""
    seq, sysid, compid, signed = header_fields(raw)
    mtype = msg.get_type()
    if mtype == "BAD_DATA":
        reason = getattr(msg, "reason", "")
        if reason == "Invalid signature":
            kind = PacketKind.FORGED if signed else PacketKind.UNSIGNED
        elif reason == "Bad prefix" or seq < 0:
            kind = PacketKind.JUNK
        else:
            kind = PacketKind.CRC
    elif mtype.startswith("UNKNOWN_"):
        kind = PacketKind.UNKNOWN
    else:
        kind = PacketKind.OK
    return Packet(msg, bytes(raw), recv_time_s, kind, seq, sysid, compid, signed)


def _raw_bytes(msg) -> bytes:
    if msg.get_type() == "BAD_DATA":
        return bytes(msg.data)
    return bytes(msg.get_msgbuf())


class LinkError(RuntimeError):
    """The link string cannot be opened (bad configuration: raised, not counted)."""


@dataclass(frozen=True)
class LinkEvent:
    """A change of link state worth telling the operator: ``lost``, ``restored``, ``error``,
    ``reopened``. ``recv_time_s`` is UNIX time."""

    kind: str
    recv_time_s: float
    text: str


class Receiver:
    """Live MAVLink reception through pymavlink's ``mavutil`` link strings.

    Parameters
    ----------
    link : str
        pymavlink link string: ``udpin:127.0.0.1:14550``, ``udpout:HOST:PORT``,
        ``tcp:HOST:PORT``, ``tcpin:HOST:PORT``, a serial device ``/dev/ttyUSB0`` with ``baud``.
    key : bytes, optional
        32-byte signing key. With it, every packet must carry a valid MAVLink 2 signature;
        unsigned and forged ones come out as UNSIGNED/FORGED packets (not decoded, not recorded).
    link_timeout_s : float
        Silence (wall time) after which the link is reported lost.
    clock : callable
        UNIX time source (s); replaceable in tests.
    """

    def __init__(self, link: str, *, key: bytes | None = None, baud: int = 115200,
                 link_timeout_s: float = 3.0,
                 clock: Callable[[], float] = time.time) -> None:
        self.link = link
        self.key = key
        self.baud = baud
        self.link_timeout_s = float(link_timeout_s)
        self.clock = clock
        self.conn = None
        self._stream = False
        self.lost = False
        self.reconnects = 0
        self._last_rx_s: float | None = None   # set at the first poll: silence counts from then
        self._retry_at_s = 0.0
        self._backoff_s = 0.5
        self._open(first=True)

    # -- connection --------------------------------------------------------------------------
    def _open(self, first: bool = False) -> None:
        from pymavlink import mavutil

        try:
            # retries=0: one connection attempt; this loop does the retrying, with back-off.
            conn = mavutil.mavlink_connection(self.link, baud=self.baud, dialect="common",
                                              autoreconnect=False, retries=0)
        except Exception as exc:  # pymavlink raises bare OSError/serial exceptions
            if first:
                raise LinkError(f"cannot open link {self.link!r}: {exc}") from exc
            raise
        _attach(conn, self.key)
        if isinstance(conn, mavutil.mavudp):
            _enlarge_receive_buffer(conn.port)
        self.conn = conn
        self._stream = isinstance(conn, mavutil.mavtcp)
        if not first:
            log.info("link %s reopened", self.link)

    def _recv_stream(self) -> bytes:
        """Read a TCP link's socket directly: mavutil's ``mavtcp.recv`` prints and returns
        nothing on end of file, which would look like a quiet link; here EOF is a link error."""
        try:
            data = self.conn.port.recv(65535)
        except BlockingIOError:
            return b""
        if not data:
            raise EOFError("connection closed by the peer")
        return data

    def close(self) -> None:
        if self.conn is not None:
            try:
                self.conn.close()
            except OSError:
                pass
            self.conn = None

    # -- reception ---------------------------------------------------------------------------
    def poll(self, timeout_s: float = 0.1) -> tuple[list[Packet], list[LinkEvent]]:
        """Wait up to ``timeout_s`` for bytes; return the packets they completed and link events."""
        events: list[LinkEvent] = []
        now = self.clock()
        if self._last_rx_s is None:
            self._last_rx_s = now
        if self.conn is None:
            if now < self._retry_at_s:
                time.sleep(min(timeout_s, self._retry_at_s - now))
                return [], events
            try:
                self._open()
                self._backoff_s = 0.5
                self.reconnects += 1
                events.append(LinkEvent("reopened", now, f"link {self.link} reopened"))
            except Exception as exc:
                self._retry_at_s = now + self._backoff_s
                self._backoff_s = min(self._backoff_s * 2.0, 10.0)
                log.debug("reopen of %s failed: %s", self.link, exc)
                return [], events
        packets: list[Packet] = []
        fd = getattr(self.conn, "fd", None)
        try:
            if fd is not None and fd >= 0:
                ready, _, _ = select.select([fd], [], [], timeout_s)
                if not ready:
                    return packets, self._check_silence(events)
            if self._stream:
                chunks = [self._recv_stream()]
            else:
                chunks = [self.conn.recv(65535)]
                # UDP: one datagram per recv; drain what is queued without blocking.
                while chunks[-1] and fd is not None and len(chunks) < 256:
                    chunks.append(self.conn.recv(65535))
        except Exception as exc:  # noqa: BLE001 - any link failure (socket, serial, pymavlink's
            # own reconnect errors) is reported and the link reopened; never fatal.
            now = self.clock()
            events.append(LinkEvent("error", now, f"link {self.link} error: {exc}; reconnecting"))
            log.warning("link %s error: %s; reconnecting", self.link, exc)
            self.close()
            self._retry_at_s = now + self._backoff_s
            return packets, events
        t = self.clock()
        for data in chunks:
            if data:
                for m in self.conn.mav.parse_buffer(data) or []:
                    packets.append(classify(m, _raw_bytes(m), t))
        if packets:
            now = packets[-1].recv_time_s
            if self.lost:
                gap = now - self._last_rx_s
                events.append(LinkEvent("restored", now,
                                        f"link {self.link} restored after {gap:.1f} s of silence"))
                log.warning("link restored after %.1f s", gap)
                self.lost = False
            self._last_rx_s = now
        else:
            self._check_silence(events)
        return packets, events

    def _check_silence(self, events: list[LinkEvent]) -> list[LinkEvent]:
        now = self.clock()
        if not self.lost and now - self._last_rx_s > self.link_timeout_s:
            self.lost = True
            events.append(LinkEvent("lost", now, f"link {self.link} lost: no packet for "
                                                 f"{now - self._last_rx_s:.1f} s"))
            log.warning("link %s lost (no packet for %.1f s)", self.link, now - self._last_rx_s)
        return events


def packets_from_tlog(path: str | Path, *, key: bytes | None = None) -> Iterator[Packet]:
    """The packets of a ``.tlog`` as :class:`Packet` objects, receive time from its timestamps.

    Reads through pymavlink's own ``mavutil.mavlink_connection(path)`` (the tlog reader), so what
    comes out is what mavlogdump sees; replay feeds these to the same sinks as live reception.
    """
    from pymavlink import mavutil

    # mavlogfile is mavutil's plain tlog reader (mavlink_connection(path) picks the same class,
    # or its memory-mapped variant that indexes with the global dialect).
    conn = mavutil.mavlogfile(str(path), robust_parsing=True)
    _attach(conn, key, live=False)
    try:
        while True:
            m = conn.recv_msg()
            if m is None:
                break
            yield classify(m, _raw_bytes(m), float(m._timestamp))
    finally:
        conn.close()


UDP_RCVBUF_BYTES = 8 * 1024 * 1024


def _enlarge_receive_buffer(sock) -> None:
    """Ask for an 8 MiB UDP receive buffer (the kernel caps it at net.core.rmem_max).

    The default (~200 KB) holds well under a second of a sped-up pass (~600 datagrams/s in the
    demo at 12x); while the station is busy logging to Rerun the kernel then drops datagrams
    on loopback. The loss it leaves is still counted from the MAVLink sequence numbers.
    """
    import socket

    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RCVBUF_BYTES)
    except OSError as exc:  # not fatal: the link works with the default buffer
        log.warning("cannot enlarge the UDP receive buffer: %s", exc)
