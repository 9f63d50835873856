"""Lossless recording: a standard MAVLink ``.tlog`` written as the packets arrive.

Format (what pymavlink's ``mavutil`` writes with ``setup_logfile`` and what mavlogdump, MAVProxy
and QGroundControl read): for each packet, the receive time as an 8-byte big-endian unsigned
count of microseconds since the UNIX epoch, then the packet's bytes exactly as received
(header, payload, CRC and, when signed, the 13-byte signature block). Like mavutil, the two
low bits of the timestamp are cleared (mavutil's reader takes them as a link number).

Durability: records are collected whole in memory and handed to the kernel in one ``write``
on an unbuffered file at most ``flush_interval_s`` after the oldest unwritten one arrived (and
whenever the receive loop goes idle). A killed process (SIGKILL, a crash) therefore loses at most
the packets of the last ``flush_interval_s`` (0.5 s by default; the requirement is 1 s), and the
file never ends inside a record, because a record is never split across two writes. Data the
kernel has accepted survives the process; ``fsync_interval_s`` additionally forces it to the disk
now and then against a power cut (off by default: it costs milliseconds on an SD card).

Storage errors (a full disk, a medium gone, ``/dev/full``): the first failed write stops the
recording for good. The records that write held and every later one are counted in
``not_recorded`` and dropped, never kept in memory, and ``failed`` holds the error; the file keeps
what the kernel accepted before. The caller (``ground.app.Pipeline``) says so loudly and the
station exits non-zero. A retry is not attempted: a disk that fills once is full for the rest of
the pass, and a recording with a hole in it would pass for a whole one.
"""

from __future__ import annotations

import errno
import logging
import os
import struct
import time
from pathlib import Path

log = logging.getLogger("ground.recorder")

_TS = struct.Struct(">Q")


def tlog_timestamp_us(recv_time_s: float) -> int:
    """The 8-byte ``.tlog`` timestamp of a packet received at UNIX time ``recv_time_s`` (s):
    microseconds, rounded, with the two low bits cleared.

    Rounding (mavutil truncates) makes it idempotent: a time read back from a ``.tlog``
    (:func:`tlog_time_s`, a float within 0.24 us of the recorded microsecond at today's UNIX
    times) maps to the same timestamp again, where truncation could drop it by one 4 us step.
    """
    return int(recv_time_s * 1.0e6 + 0.5) & ~3


def tlog_time_s(recv_time_s: float) -> float:
    """``recv_time_s`` as a reader of the ``.tlog`` gets it back: the recorded timestamp, in
    seconds by pymavlink's own arithmetic (``tusec * 1.0e-6``, ``mavutil.mavlogfile``), so that
    live and replayed times are the same floats."""
    return tlog_timestamp_us(recv_time_s) * 1.0e-6


class TlogWriter:
    """Append packets to a ``.tlog``.

    Parameters
    ----------
    path : str or Path
        Output file; created (parents too) or truncated.
    flush_interval_s : float
        Longest time (s, monotonic wall clock) a received packet waits in memory before it is
        written to the kernel.
    fsync_interval_s : float or None
        If set, ``os.fsync`` at most this often (s).
    """

    def __init__(self, path: str | Path, *, flush_interval_s: float = 0.5,
                 fsync_interval_s: float | None = None) -> None:
        if flush_interval_s <= 0:
            raise ValueError(f"flush_interval_s must be positive, got {flush_interval_s}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb", buffering=0)
        self.flush_interval_s = float(flush_interval_s)
        self.fsync_interval_s = fsync_interval_s
        self._buf = bytearray()
        self._oldest_s: float | None = None
        self._last_fsync_s = time.monotonic()
        self.packets = 0          # records accepted
        self.bytes = 0            # bytes written to the kernel
        self.flushes = 0
        self.write_errors = 0
        self.not_recorded = 0     # records dropped because the file could not be written
        self.failed: OSError | None = None   # the error that stopped the recording
        self._pending = 0         # records in the buffer

    @property
    def recorded(self) -> int:
        """Records handed to the kernel (on disk, or in the page cache)."""
        return self.packets - self.not_recorded - self._pending

    def write(self, raw: bytes, recv_time_s: float) -> None:
        """Queue one packet (its raw bytes, received at UNIX time ``recv_time_s``)."""
        self.packets += 1
        if self.failed is not None:
            self.not_recorded += 1
            return
        self._buf += _TS.pack(tlog_timestamp_us(recv_time_s))
        self._buf += raw
        self._pending += 1
        if self._oldest_s is None:
            self._oldest_s = time.monotonic()
        elif time.monotonic() - self._oldest_s >= self.flush_interval_s:
            self.flush()

    def tick(self) -> None:
        """Call from the receive loop (also when idle): writes out what has waited long enough."""
        if self._oldest_s is not None and time.monotonic() - self._oldest_s >= self.flush_interval_s:
            self.flush()

    def flush(self) -> None:
        """Hand every queued record to the kernel now (one write of whole records)."""
        if self._buf:
            data = bytes(self._buf)
            view = memoryview(data)
            try:
                while view:            # a regular file takes it all; loop only for safety
                    n = self._f.write(view)
                    view = view[n:]
                self.bytes += len(data)
                self.flushes += 1
            except OSError as exc:     # disk full, medium gone: stop recording (module docstring)
                self.write_errors += 1
                self.bytes += len(data) - len(view)
                self.not_recorded += self._pending
                self.failed = exc
                log.error("tlog %s: write failed (%s); recording stopped, %d records lost",
                          self.path, exc.strerror or exc, self._pending)
            self._buf.clear()
            self._pending = 0
        self._oldest_s = None
        if self.failed is None and self.fsync_interval_s is not None and \
                time.monotonic() - self._last_fsync_s >= self.fsync_interval_s:
            try:
                os.fsync(self._f.fileno())
            except OSError as exc:
                if exc.errno == errno.EINVAL:
                    self.fsync_interval_s = None
                    return
                self.write_errors += 1
                self.failed = exc
                log.error("tlog %s: fsync failed (%s); recording stopped", self.path,
                          exc.strerror or exc)
            self._last_fsync_s = time.monotonic()

    def close(self) -> None:
        """Flush, fsync and close."""
        if self._f.closed:
            return
        self.flush()
        if self.failed is None:
            try:
                os.fsync(self._f.fileno())
            except OSError as exc:
                if exc.errno != errno.EINVAL:      # EINVAL: a file that cannot be synced (a pipe)
                    self.write_errors += 1
                    self.failed = exc
                    log.error("tlog %s: fsync at close failed (%s)", self.path,
                              exc.strerror or exc)
        try:
            self._f.close()
        except OSError as exc:
            self.write_errors += 1
            if self.failed is None:
                self.failed = exc

    def __enter__(self) -> "TlogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
