"""Link statistics from the packets themselves: rate, loss from MAVLink sequence numbers, errors.

Pure bookkeeping driven by packet receive times (no clock), so replaying a ``.tlog`` gives the
same numbers as the live pass did.

Loss: every MAVLink sender numbers its packets 0..255 per (system, component). The loss is
counted exactly as pymavlink counts it (``mavutil.mavfile.post_message``, which ``mavloss.py``
reports): for each decoded packet of a sender after its first, ``(seq - (last_seq + 1)) % 256``
packets are lost. So a burst of 128 or more lost packets counts in full, the wrap from 255 to 0
is no loss, and a restarted sender (its numbers begin again at 0) counts the jump to its new
numbers; a duplicate or a reordered packet counts as 255 or so lost, as it does in pymavlink (UDP
on one host does not reorder; a jump of 128 or more is also counted in ``seq_jumps`` so that the
operator can tell a long burst, a restart or a reorder from ordinary loss). A gap longer than 255
packets cannot be seen in an 8-bit counter; an outage that long is reported by the receiver as a
lost link instead. As in pymavlink, only decoded frames count: not a corrupted, forged or
unsigned frame (its header cannot be trusted), not a frame of a message the dialect does not
know, and not the frames of a 3DR radio (system ``'3'``, component ``'D'``), which number their
own packets.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

from ground.receiver import Packet, PacketKind

RADIO = (ord("3"), ord("D"))   # a 3DR/SiK radio's own packets (mavutil's radio_tuple)


@dataclass(frozen=True)
class LinkSnapshot:
    """Link statistics at receive time ``recv_time_s`` (UNIX s). Rates over the last window."""

    recv_time_s: float
    rate_hz: float            # decoded packets per second, last window
    bytes_per_s: float        # bytes per second (all frames), last window
    loss_pct: float           # lost / (received + lost), last window, %
    loss_pct_total: float     # same since start, %
    received: int             # decoded (OK) packets since start
    lost: int                 # packets missing from sequence numbers since start
    seq_jumps: int            # sequence jumps of 128 or more (counted in lost as well)
    crc_errors: int
    forged: int               # signed, signature did not verify
    unsigned: int             # unsigned while a key is set
    unknown: int              # message id not in the dialect
    refused: int              # decoded, but a field out of range (ground.decode.Limits)
    junk_bytes: int           # bytes outside any frame
    sources: int              # distinct (system, component) senders seen

    def as_dict(self) -> dict[str, float]:
        return {k: float(getattr(self, k)) for k in self.__dataclass_fields__}


@dataclass
class LinkStats:
    """Accumulate :class:`Packet` objects; :meth:`snapshot` gives a :class:`LinkSnapshot`.

    ``window_s``: length (s) of the sliding window for rates and windowed loss.
    """

    window_s: float = 10.0
    received: int = 0
    lost: int = 0
    seq_jumps: int = 0
    counts: dict = field(default_factory=lambda: {k: 0 for k in PacketKind})
    junk_bytes: int = 0
    refused: int = 0              # messages refused by the range checks (counted by the caller)
    last_recv_s: float = 0.0      # receive time of the latest packet (UNIX s)
    _last_seq: dict = field(default_factory=dict)   # (sysid, compid) -> last sequence number
    # (t, received, lost, bytes) per packet inside the window
    _recent: deque = field(default_factory=deque)
    _win_rx: int = 0
    _win_lost: int = 0
    _win_bytes: int = 0

    def update(self, p: Packet) -> None:
        """Account for one packet."""
        self.counts[p.kind] += 1
        self.last_recv_s = p.recv_time_s
        lost = 0
        rx = 0
        if p.kind is PacketKind.JUNK:
            self.junk_bytes += len(p.raw)
        if p.kind is PacketKind.OK and p.seq >= 0:
            rx = 1
            src = (p.sysid, p.compid)
            if src != RADIO:
                last = self._last_seq.get(src)
                if last is not None:
                    lost = (p.seq - (last + 1)) % 256
                    if lost >= 128:
                        self.seq_jumps += 1
                self._last_seq[src] = p.seq
        self.received += rx
        self.lost += lost
        self._recent.append((p.recv_time_s, rx, lost, len(p.raw)))
        self._win_rx += rx
        self._win_lost += lost
        self._win_bytes += len(p.raw)
        self._expire(p.recv_time_s)

    def _expire(self, now_s: float) -> None:
        lo = now_s - self.window_s
        while self._recent and self._recent[0][0] < lo:
            _, rx, lost, nb = self._recent.popleft()
            self._win_rx -= rx
            self._win_lost -= lost
            self._win_bytes -= nb

    def snapshot(self, now_s: float) -> LinkSnapshot:
        """Statistics as of receive time ``now_s`` (UNIX s)."""
        self._expire(now_s)
        span = self.window_s
        if self._recent:
            # Before a full window has passed, divide by the time actually covered.
            span = min(self.window_s, max(now_s - self._recent[0][0], 1e-3))
        win_total = self._win_rx + self._win_lost
        total = self.received + self.lost
        c = self.counts
        return LinkSnapshot(
            recv_time_s=now_s,
            rate_hz=self._win_rx / span if self._recent else 0.0,
            bytes_per_s=self._win_bytes / span if self._recent else 0.0,
            loss_pct=100.0 * self._win_lost / win_total if win_total else 0.0,
            loss_pct_total=100.0 * self.lost / total if total else 0.0,
            received=self.received,
            lost=self.lost,
            seq_jumps=self.seq_jumps,
            crc_errors=c[PacketKind.CRC],
            forged=c[PacketKind.FORGED],
            unsigned=c[PacketKind.UNSIGNED],
            unknown=c[PacketKind.UNKNOWN],
            refused=self.refused,
            junk_bytes=self.junk_bytes,
            sources=len(self._last_seq),
        )
