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
import math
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
MIN_RECORDED = 12                 # HEADER_LEN_V2 + 2: see Packet.recordable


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

        Frames shorter than 12 bytes (a MAVLink 1 frame with under 4 payload bytes, in practice
        junk that happens to frame) are not recorded either: pymavlink's tlog reader asks for 12
        bytes to start the next frame, so it would read the following record's timestamp into
        the frame and lose that record (found by the fuzz harness, tests/ground/fuzz.py).
        """
        return self.kind in (PacketKind.OK, PacketKind.UNKNOWN) and len(self.raw) >= MIN_RECORDED


def header_fields(raw: bytes) -> tuple[int, int, int, bool]:
    """``(seq, sysid, compid, signed)`` from a MAVLink 1 or 2 frame's header; -1s if not a frame."""
    if len(raw) >= 7 and raw[0] == MAGIC_V2:
        return raw[4], raw[5], raw[6], bool(raw[2] & IFLAG_SIGNED)
    if len(raw) >= 6 and raw[0] == MAGIC_V1:
        return raw[2], raw[3], raw[4], False
    return -1, -1, -1, False


def classify(msg, raw: bytes, recv_time_s: float, mav=None) -> Packet:
    """Wrap one pymavlink parser result as a :class:`Packet` with its kind.

    ``mav``: the parser that produced ``msg``. When it holds a signing key, a frame whose message
    id the dialect does not know (pymavlink returns those before it looks at the signature) must
    carry a signature that verifies too (``ads.telemetry.signing.check_signature``): unsigned it is UNSIGNED,
    badly signed FORGED, so that a signed link records signed packets only.
    """
    seq, sysid, compid, signed = header_fields(raw)
    mtype = msg.get_type()
    if mtype == "BAD_DATA":
        reason = getattr(msg, "reason", "")
        if reason == "Invalid signature":
            kind = PacketKind.FORGED if signed else PacketKind.UNSIGNED
        elif reason in ("Bad prefix", TRUNCATED) or seq < 0:
            kind = PacketKind.JUNK
        else:
            kind = PacketKind.CRC
    elif mtype.startswith("UNKNOWN_"):
        kind = PacketKind.UNKNOWN
        if mav is not None and mav.signing.secret_key is not None:
            if not signed:
                kind = PacketKind.UNSIGNED
            elif not mav.check_signature(bytearray(raw), sysid, compid):
                kind = PacketKind.FORGED
    else:
        kind = PacketKind.OK
    return Packet(msg, bytes(raw), recv_time_s, kind, seq, sysid, compid, signed)


TRUNCATED = "Truncated datagram"


class _Truncated:
    """Bytes left in the parser at the end of a datagram: the start of a frame that the datagram
    does not complete (classified JUNK). Shaped like pymavlink's ``MAVLink_bad_data``."""

    __slots__ = ("data", "reason")

    def __init__(self, data: bytes) -> None:
        self.data = data
        self.reason = TRUNCATED

    def get_type(self) -> str:
        return "BAD_DATA"


def _reset_parser(mav) -> bytes:
    """Empty pymavlink's parse buffer; returns the bytes that were waiting in it."""
    left = bytes(mav.buf[mav.buf_index:])
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = 6 + 2          # HEADER_LEN_V1 + 2: what the parser starts with
    mav.have_prefix_error = False
    return left


def parse_datagram(mav, data: bytes) -> list:
    """The frames of one datagram, parsed on their own: pymavlink's parser keeps the bytes of an
    incomplete frame for the next call, so a datagram that ends inside a frame (a truncated
    packet, a header with a false length) would swallow the start of the next datagram, genuine
    frames included. MAVLink over UDP sends whole frames per datagram (mavutil does), so the
    parser is emptied before and after each one; what is left over comes back as one
    :class:`_Truncated` result (classified JUNK, counted, never recorded)."""
    _reset_parser(mav)
    out = list(mav.parse_buffer(data) or [])
    left = _reset_parser(mav)
    if left:
        out.append(_Truncated(left))
    return out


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
        self._datagrams = False
        self.lost = False
        self.reconnects = 0
        self.chunks = 0            # datagrams (UDP) or reads (stream links) with bytes in them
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
        self._datagrams = isinstance(conn, mavutil.mavudp)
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
        mav = self.conn.mav
        for data in chunks:
            if data:
                self.chunks += 1
                frames = parse_datagram(mav, data) if self._datagrams else (mav.parse_buffer(data) or [])
                for m in frames:
                    packets.append(classify(m, _raw_bytes(m), t, mav))
        # Only frames that count as the spacecraft's (recordable: decoded, and verified when a
        # key is set) keep the link alive: junk or unsigned packets must not hide a lost link.
        if any(p.recordable for p in packets):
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


class TlogFormatError(ValueError):
    """The file is not a ``.tlog`` at all (a Rerun recording, say): one line naming it."""


# Receive times a .tlog record may carry (UNIX s): 2000-01-01 .. 2100-01-01.
TLOG_TIME_MIN_S = 946684800.0
TLOG_TIME_MAX_S = 4102444800.0
TLOG_STEP_S = 2.0        # a record within this of the one before is taken as it is ...
TLOG_CONFIRM = 3         # ... a jump further (a link outage, or a damaged timestamp) only when
#                          the next records agree with it
TLOG_MAX_HELD = 64       # records held while a jump is undecided
_MAGIC_NOT_TLOG = {b"RRF": "a Rerun recording (.rrd)", b"PAR1": "a Parquet file",
                   b"\x89PN": "a PNG image", b"PK\x03": "a zip archive"}


def _follows(t: float, prev: float) -> bool:
    return prev - TLOG_STEP_S <= t <= prev + TLOG_STEP_S


class TlogReader:
    """The packets of a ``.tlog`` as :class:`Packet` objects, receive time from its timestamps.

    Reads through pymavlink's own tlog reader (``mavutil.mavlogfile``, what mavlogdump and
    ``mavutil.mavlink_connection(path)`` use), so what comes out is what mavlogdump sees; replay
    feeds these to the same sinks as live reception. Nothing in the file stops the reading:

    * every record's receive time is checked where it enters. It must lie in 2000..2100, and a
      record more than ``TLOG_STEP_S`` away from the one before is held until the next
      ``TLOG_CONFIRM`` records show whether the log really jumps there (a link outage, a log
      appended to on another day: the times are kept) or went back (a damaged timestamp, a bit
      flip gives years: the record gets the time of the one before it). Refused times are
      counted in ``bad_times``;
    * an exception inside pymavlink's parser on damaged bytes is counted in ``reader_errors``
      and the reading goes on one byte further;
    * a file that is plainly something else (a Rerun ``.rrd``, by its magic bytes) raises
      :class:`TlogFormatError` before anything is read.

    ``records`` counts the packets yielded.
    """

    def __init__(self, path: str | Path, *, key: bytes | None = None) -> None:
        self.path = Path(path)
        self.key = key
        self.records = 0
        self.bad_times = 0
        self.reader_errors = 0
        with open(self.path, "rb") as f:
            head = f.read(4)
        for magic, what in _MAGIC_NOT_TLOG.items():
            if head.startswith(magic):
                raise TlogFormatError(f"{self.path} is {what}, not a MAVLink .tlog")

    def _timed(self, p: Packet, t: float) -> list[Packet]:
        """Packets ready to go out, in file order, with checked receive times."""
        held = self._held
        if not (math.isfinite(t) and TLOG_TIME_MIN_S <= t <= TLOG_TIME_MAX_S):
            self.bad_times += 1
            held.append((p, None))
            if self._last is not None and len(held) == 1:
                return self._release(self._last)
            return self._release(None) if len(held) > TLOG_MAX_HELD else []
        if self._last is None or _follows(t, self._last):
            out = self._release(None, refuse_jumps=True, now=t)
            p.recv_time_s = t
            self._last = t
            return out + [p]
        # a jump: held until the next records decide
        own = [x for _, x in held if x is not None]
        if own and not _follows(t, own[-1]):
            out = self._release(None, refuse_jumps=True)     # the held jump was alone: damaged
            held = self._held
        else:
            out = []
        held.append((p, t))
        own = [x for _, x in held if x is not None]
        if len(own) >= TLOG_CONFIRM:                         # confirmed: a real jump
            out += self._release(None, keep_own=True)
        elif len(held) > TLOG_MAX_HELD:
            out += self._release(None, refuse_jumps=True)
        return out

    def _release(self, t_fill: float | None, *, refuse_jumps: bool = False,
                 keep_own: bool = False, now: float | None = None) -> list[Packet]:
        """Empty the held records: their own time (``keep_own``), else the last good time."""
        out = []
        for p, x in self._held:
            if keep_own and x is not None:
                self._last = x
                p.recv_time_s = x
            else:
                if x is not None and refuse_jumps:
                    self.bad_times += 1
                fill = t_fill if t_fill is not None else self._last
                p.recv_time_s = fill if fill is not None else (now or TLOG_TIME_MIN_S)
            out.append(p)
        self._held = []
        return out

    def __iter__(self) -> Iterator[Packet]:
        from pymavlink import mavutil

        self._last: float | None = None
        self._held: list = []
        # mavlogfile is mavutil's plain tlog reader (mavlink_connection(path) picks the same
        # class, or its memory-mapped variant that indexes with the global dialect).
        conn = mavutil.mavlogfile(str(self.path), robust_parsing=True)
        _attach(conn, self.key, live=False)
        try:
            while True:
                pos = conn.f.tell()
                try:
                    m = conn.recv_msg()
                except Exception as exc:  # noqa: BLE001 - pymavlink on damaged bytes
                    self.reader_errors += 1
                    if self.reader_errors <= 3:
                        log.warning("%s: reader error near byte %d: %r", self.path, pos, exc)
                    _reset_parser(conn.mav)
                    conn.f.seek(pos + 1)
                    continue
                if m is None:
                    break
                p = classify(m, _raw_bytes(m), 0.0, conn.mav)
                ready = self._timed(p, float(m._timestamp))
                if self._last is not None:
                    # mavlogfile resynchronises after a damaged frame by scanning for a
                    # timestamp within 3 days of the last message's; give it the checked one
                    # (a message with a damaged time would send that scan to the end of file)
                    conn._last_timestamp = self._last
                for q in ready:
                    self.records += 1
                    yield q
            for q in self._release(None, refuse_jumps=True):
                self.records += 1
                yield q
        finally:
            conn.close()


def packets_from_tlog(path: str | Path, *, key: bytes | None = None) -> Iterator[Packet]:
    """The packets of a ``.tlog`` (see :class:`TlogReader`; use that to read its counters)."""
    return iter(TlogReader(path, key=key))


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
