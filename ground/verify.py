"""Offline check of a recorded pass's MAVLink 2 signatures: ``ads ground verify PASS.tlog --key FILE``.

Every record of the ``.tlog`` is read back through pymavlink's own tlog reader (with
:func:`ground.receiver.packets_from_tlog`, without a key, so nothing is dropped on the way) and its
frame checked against the signing rules, per stream (link id, system, component):

1. the signature is the key's: the first 6 bytes of SHA-256(key + frame up to the signature),
   over header, payload, CRC, link id and timestamp (``bad_signature`` otherwise: a wrong key, or a
   frame changed after it was signed);
2. the timestamp grows within the stream (``replayed`` otherwise: a frame seen before, or frames
   put out of order);
3. a stream's first timestamp is at most one minute behind the receiver's clock *when the frame
   was received* (``stale`` otherwise: a pass signed earlier and played to the ground later).

Rule 3 is where pymavlink's own signing cannot be used offline: it compares a new stream's
timestamp with the wall clock of the machine doing the check, so every packet of a pass recorded
more than a minute ago is refused (its ``MAVLink.check_signature`` also records a stream's
timestamp before it checks the hash; see :mod:`ground.receiver`). Here the receiver's clock is
the ``.tlog``'s own receive time of the record (what the ground's clock said then), or the newest
timestamp accepted so far if that is later, as the MAVLink 2 rules keep it. A stream whose first
frame is stale stays unknown, so its next frame is judged as a first one again (pymavlink does
the same).

Unsigned frames, frames with a bad CRC and bytes that are not frames are counted too. The
signature of a frame with a bad CRC is still checked (the CRC is inside what it covers): a good
signature over a bad CRC is a genuine frame of a dialect version other than this one. The pass
verifies when there is at least one record and every one is a frame with a good signature and a
good CRC.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ads.telemetry.signing import (NEW_STREAM_MAX_AGE, SIGNING_EPOCH_UNIX_S, signature_block,
                                   signature_matches, signing_timestamp)
from ground.receiver import PacketKind, packets_from_tlog

__all__ = ["StreamTally", "VerifyReport", "verify_tlog", "format_report"]


@dataclass
class StreamTally:
    """Counts of one signing stream (link id, system, component)."""

    link_id: int
    sysid: int
    compid: int
    packets: int = 0
    good: int = 0
    bad_signature: int = 0
    replayed: int = 0
    stale: int = 0
    first_timestamp: int | None = None       # of the first good frame (10 us since 2015)
    clock_offset_s: float | None = None      # its signing time minus its receive time (s)

    @property
    def first_signed_utc(self) -> str | None:
        if self.first_timestamp is None:
            return None
        t = SIGNING_EPOCH_UNIX_S + self.first_timestamp * 1e-5
        return _dt.datetime.fromtimestamp(t, _dt.timezone.utc).isoformat(timespec="milliseconds")


@dataclass
class VerifyReport:
    """The outcome of :func:`verify_tlog`. ``streams`` are keyed by (link id, sysid, compid)."""

    path: str
    records: int = 0
    signed: int = 0
    unsigned: int = 0
    crc_errors: int = 0
    unframed: int = 0
    streams: dict = field(default_factory=dict)

    @property
    def good(self) -> int:
        return sum(s.good for s in self.streams.values())

    @property
    def ok(self) -> bool:
        return self.records > 0 and self.good == self.records and self.crc_errors == 0

    def by_link(self) -> dict[int, dict[str, int]]:
        """Counts summed per link id."""
        out: dict[int, dict[str, int]] = {}
        for s in self.streams.values():
            d = out.setdefault(s.link_id, dict.fromkeys(
                ("packets", "good", "bad_signature", "replayed", "stale"), 0))
            for k in d:
                d[k] += getattr(s, k)
        return dict(sorted(out.items()))

    def problems(self) -> list[str]:
        """What keeps the pass from verifying, one phrase each (empty when it verifies)."""
        out = []
        for link, d in self.by_link().items():
            for k in ("bad_signature", "replayed", "stale"):
                if d[k]:
                    out.append(f"{d[k]} {k.replace('_', ' ')} on link {link}")
        for n, what in ((self.unsigned, "unsigned"), (self.crc_errors, "with a bad CRC"),
                        (self.unframed, "not MAVLink frames")):
            if n:
                out.append(f"{n} {what}")
        if self.records == 0:
            out.append("no records")
        return out

    def as_dict(self) -> dict:
        return {"path": self.path, "ok": self.ok, "records": self.records, "signed": self.signed,
                "good": self.good, "unsigned": self.unsigned, "crc_errors": self.crc_errors,
                "unframed": self.unframed, "problems": self.problems(),
                "by_link": {str(k): v for k, v in self.by_link().items()},
                "streams": [dict(asdict(s), first_signed_utc=s.first_signed_utc)
                            for s in self.streams.values()]}


def verify_tlog(path: str | Path, key: bytes) -> VerifyReport:
    """Check every signature of the ``.tlog`` at ``path`` with the 32-byte ``key`` (module
    docstring for the rules). Raises OSError if the file cannot be read."""
    path = Path(path)
    with open(path, "rb"):
        pass                                   # a missing or unreadable file raises here
    rep = VerifyReport(str(path))
    accepted: dict[tuple[int, int, int], int] = {}   # stream -> newest good timestamp
    newest = 0                                        # newest good timestamp of any stream
    for p in packets_from_tlog(path):
        rep.records += 1
        if p.kind is PacketKind.JUNK:
            rep.unframed += 1
            continue
        if p.kind is PacketKind.CRC:
            rep.crc_errors += 1
        block = signature_block(p.raw)
        if block is None:
            rep.unsigned += 1
            continue
        rep.signed += 1
        link_id, ts = block
        sk = (link_id, p.sysid, p.compid)
        tally = rep.streams.get(sk)
        if tally is None:
            tally = rep.streams[sk] = StreamTally(*sk)
        tally.packets += 1
        if not signature_matches(key, p.raw):
            tally.bad_signature += 1
            continue
        prev = accepted.get(sk)
        if prev is not None:
            if ts <= prev:
                tally.replayed += 1
                continue
        elif ts + NEW_STREAM_MAX_AGE < max(signing_timestamp(p.recv_time_s), newest):
            tally.stale += 1
            continue
        accepted[sk] = ts
        newest = max(newest, ts)
        tally.good += 1
        if tally.first_timestamp is None:
            tally.first_timestamp = ts
            tally.clock_offset_s = SIGNING_EPOCH_UNIX_S + ts * 1e-5 - p.recv_time_s
    rep.streams = dict(sorted(rep.streams.items()))
    return rep


def format_report(rep: VerifyReport, key_name: str = "") -> str:
    """The table ``ads ground verify`` prints."""
    lines = [f"{rep.path}: {rep.records} records, {rep.signed} signed, {rep.unsigned} unsigned, "
             f"{rep.crc_errors} with a bad CRC, {rep.unframed} not frames"
             + (f"; key {key_name}" if key_name else ""), "",
             f"{'link':>4s} {'sys:comp':>8s} {'packets':>8s} {'good':>8s} {'bad sig':>8s} "
             f"{'replayed':>8s} {'stale':>6s}  {'first signed (UTC)':29s} {'clock-recv (s)':>14s}"]
    for s in rep.streams.values():
        off = "" if s.clock_offset_s is None else f"{s.clock_offset_s:14.3f}"
        lines.append(f"{s.link_id:4d} {f'{s.sysid}:{s.compid}':>8s} {s.packets:8d} {s.good:8d} "
                     f"{s.bad_signature:8d} {s.replayed:8d} {s.stale:6d}  "
                     f"{s.first_signed_utc or '-':29s} {off}")
    if len(rep.streams) > 1:
        lines.append("")
        for link, d in rep.by_link().items():
            lines.append(f"link {link}: {d['packets']} packets, {d['good']} good, "
                         f"{d['bad_signature']} bad signature, {d['replayed']} replayed, "
                         f"{d['stale']} stale")
    lines.append("")
    lines.append(f"verified: all {rep.records} records signed with this key" if rep.ok else
                 "NOT verified: " + "; ".join(rep.problems()))
    return "\n".join(lines)
