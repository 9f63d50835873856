"""Link statistics from the packets themselves: rate, loss from MAVLink sequence numbers, errors.

Pure bookkeeping driven by packet receive times (no clock), so replaying a ``.tlog`` gives the
same numbers as the live pass did.

Loss: every MAVLink sender numbers its packets 0..255 per (system, component). A jump from the
expected number to a later one counts the skipped numbers as lost (as mavutil's
``packet_loss``); a number that is *behind* the expected one by less than half the ring (128) is
a duplicate or a reordered packet (counted ``out_of_order``, not as loss: UDP may reorder). A gap
longer than 255 packets cannot be seen in an 8-bit counter; an outage of more than a ring is
reported by the receiver as a lost link instead. Only decoded frames (and well-framed unknown
ones) advance the sequence: a corrupted or forged frame's header cannot be trusted.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

from ground.receiver import Packet, PacketKind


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
    out_of_order: int
    crc_errors: int
    forged: int               # signed, signature did not verify
    unsigned: int             # unsigned while a key is set
    unknown: int              # message id not in the dialect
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
    out_of_order: int = 0
    counts: dict = field(default_factory=lambda: {k: 0 for k in PacketKind})
    junk_bytes: int = 0
    last_recv_s: float = 0.0      # receive time of the latest packet (UNIX s)
    _next_seq: dict = field(default_factory=dict)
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
        if p.kind in (PacketKind.OK, PacketKind.UNKNOWN) and p.seq >= 0:
            src = (p.sysid, p.compid)
            expected = self._next_seq.get(src)
            if expected is not None:
                diff = (p.seq - expected) % 256
                if diff >= 128:           # behind: duplicate or reordered
                    self.out_of_order += 1
                else:
                    lost = diff
                    self._next_seq[src] = (p.seq + 1) % 256
            else:
                self._next_seq[src] = (p.seq + 1) % 256
            if p.kind is PacketKind.OK:
                rx = 1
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
            out_of_order=self.out_of_order,
            crc_errors=c[PacketKind.CRC],
            forged=c[PacketKind.FORGED],
            unsigned=c[PacketKind.UNSIGNED],
            unknown=c[PacketKind.UNKNOWN],
            junk_bytes=self.junk_bytes,
            sources=len(self._next_seq),
        )
