"""Onboard raw logging of every sensor frame, for replay: rotated by size, flushed on a timer.

One session directory per run, ``<log.dir>/<UTC start>/``, holding

* ``config.toml`` — the resolved flight configuration (STYLE habit 8);
* ``can_NNNN.asc`` (or ``.blf``) — every CAN frame as received, through python-can's writers
  (``can.ASCWriter`` / ``can.BLFWriter``), before any decoding, so bad frames are there too;
* ``serial_NNNN.bin`` — the serial bytes exactly as read (the deframer resynchronises on replay);
* ``samples_NNNN.csv`` — the decoded samples in the sensor-log CSV contract (docs/conventions.md), one row
  per sample (only that sensor's columns filled), with extra columns ``kind, sensor_id, valid,
  seq`` that readers of the contract ignore.
* ``late_NNNN.csv`` — the samples the drivers delivered but the flight loop did not process
  (late: older than what it had already processed), same columns. With the captures they say
  exactly which samples the loop processed: the decoded CAN and serial captures minus these
  (``ads replay sensors --source raw``). Written even when ``csv`` is off; the file is made
  only when the first late sample comes.

Crash safety: every stream is flushed to the OS at most ``flush_interval_s`` after a write (the
flight loop calls :meth:`RawLog.tick`), so a ``kill -9`` loses at most that much. Why ASC is the
default CAN format: it is line-oriented, so a file cut at any point still reads back up to the
cut. BLF buffers whole compressed containers and writes its header only on close; to keep the
same guarantee, each flush closes the open container and rewrites the file header with the
measurement's start and stop time (python-can's private ``BLFWriter._flush`` and
``_write_header``: tested in ``tests/ads/test_flight_rawlog.py`` for the pinned python-can
range), so a file cut by SIGKILL keeps its frames and their absolute times (ASC has its start
date in its first lines from the start).

Rotation: a stream whose file reaches ``rotate_bytes`` is closed and the next number opened.
Write errors (disk full, removed directory) are counted in ``errors`` and never raised: the
flight loop keeps flying without a log rather than stop.
"""

from __future__ import annotations

import datetime as _dt
import math
from pathlib import Path

from ads.samples import Sample, SensorKind

CSV_COLUMNS = ("t", "gyro_x", "gyro_y", "gyro_z", "mag_x", "mag_y", "mag_z", "sun_x", "sun_y",
               "sun_z", "kind", "sensor_id", "valid", "seq")
_EMPTY3 = ",,"
_COL_OF = {SensorKind.GYRO: 0, SensorKind.MAG: 1, SensorKind.SUN: 2}


class _Rotating:
    """A numbered sequence of files ``<stem>_NNNN<suffix>``; subclasses open/write/close one."""

    def __init__(self, session: Path, stem: str, suffix: str, rotate_bytes: int, owner: "RawLog"):
        self.session, self.stem, self.suffix = session, stem, suffix
        self.rotate_bytes = rotate_bytes
        self.owner = owner
        self.index = -1
        self.bytes = 0          # bytes in the current file (estimate for BLF)
        self.dirty = False
        self.f = None

    def path(self, index: int) -> Path:
        return self.session / f"{self.stem}_{index:04d}{self.suffix}"

    def _next(self) -> None:
        self.close()
        self.index += 1
        self.bytes = 0
        try:
            self._open(self.path(self.index))
            self.owner.files += 1
        except OSError:
            self.owner.errors += 1
            self.f = None

    def _put(self, data, n: int) -> None:
        """Write ``data`` (``n`` bytes) to the open file, counting (not raising) an error."""
        try:
            self.f.write(data)
        except (OSError, ValueError):
            self.owner.errors += 1
            self._abandon()      # the next write starts the next file
            return
        self.bytes += n
        self.owner.bytes += n
        self.dirty = True

    def ensure(self) -> bool:
        if self.f is None or self.bytes >= self.rotate_bytes:
            self._next()
        return self.f is not None

    def _abandon(self) -> None:
        try:
            self._close()
        except (OSError, ValueError):
            pass
        self.f = None

    def flush(self) -> None:
        if self.f is not None and self.dirty:
            try:
                self._flush()
            except (OSError, ValueError):
                self.owner.errors += 1
            self.dirty = False

    def close(self) -> None:
        if self.f is not None:
            try:
                self._close()
            except (OSError, ValueError):
                self.owner.errors += 1
            self.f = None

    # hooks
    def _open(self, path: Path) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _flush(self) -> None:
        self.f.flush()

    def _close(self) -> None:
        self.f.close()


class _BinaryStream(_Rotating):
    def _open(self, path):
        self.f = open(path, "wb")

    def write(self, data: bytes) -> None:
        if self.ensure():
            self._put(data, len(data))


class _CsvStream(_Rotating):
    def __init__(self, *a, header_comment: str = "", **kw):
        super().__init__(*a, **kw)
        self.header_comment = header_comment

    def _open(self, path):
        self.f = open(path, "w", encoding="ascii", newline="\n")
        head = self.header_comment + ",".join(CSV_COLUMNS) + "\n"
        self.f.write(head)
        self.bytes += len(head)

    def write_sample(self, s: Sample) -> None:
        if not self.ensure():
            return
        col = _COL_OF[s.kind]
        v = s.value
        if s.valid and math.isfinite(v[0]):
            vec = f"{float(v[0])!r},{float(v[1])!r},{float(v[2])!r}"   # shortest exact text
        else:
            vec = _EMPTY3
        cells = [_EMPTY3, _EMPTY3, _EMPTY3]
        cells[col] = vec
        line = (f"{float(s.t_s)!r},{cells[0]},{cells[1]},{cells[2]},{s.kind.value},{s.sensor_id},"
                f"{int(s.valid)},{s.seq}\n")
        self._put(line, len(line))


def _asc_writer(path: str):
    """python-can's ASCWriter with its header date's milliseconds written as three digits.

    python-can 4.6.1 formats them unpadded (``_format_header_datetime``: 86 ms becomes
    ``:24.86``), and its own ASCReader, like CANoe, reads that as 860 ms: in one start out of
    ten (milliseconds below 100) every frame's absolute time came back up to 0.9 s late
    (``tests/ads/test_flight_rawlog.py`` caught it). Three digits are what CANoe writes."""
    import can

    class _ASCWriter(can.ASCWriter):
        def _format_header_datetime(self, dt):
            return dt.strftime(self.FORMAT_DATE.format(f"{dt.microsecond // 1000:03d}"))

    return _ASCWriter(path)


class _CanStream(_Rotating):
    def _open(self, path):
        import can

        self.f = can.BLFWriter(str(path)) if self.suffix == ".blf" else _asc_writer(str(path))

    def write_frame(self, msg) -> None:
        if not self.ensure():
            return
        before = self.f.file.tell() if self.suffix != ".blf" else 0
        try:
            self.f.on_message_received(msg)
        except (OSError, ValueError):
            self.owner.errors += 1
            self._abandon()
            return
        n = (self.f.file.tell() - before) if self.suffix != ".blf" else 32 + msg.dlc
        self.bytes += n
        self.owner.bytes += n
        self.dirty = True

    def _flush(self):
        w = self.f
        if self.suffix == ".blf" and hasattr(w, "_flush"):
            w._flush()   # close the open BLF container (see the module docstring)
            if getattr(w, "start_timestamp", None) is not None and hasattr(w, "_write_header") \
                    and w.file.seekable():
                # The file header holds the measurement's start (and stop) time, to which every
                # frame's time is relative; python-can writes it only in stop(). Rewrite it now,
                # so a killed process leaves frames with their absolute time.
                end = w.file.tell()
                w.file.seek(0)
                w._write_header(end)
                w.file.seek(end)
        w.file.flush()

    def _close(self):
        self.f.stop()


class RawLog:
    """The raw log of one flight session.

    Parameters
    ----------
    directory : parent directory; a session directory named after ``start_utc`` is made in it.
    config_toml : the resolved configuration, written to ``config.toml`` and as ``#`` comments
        at the head of each CSV file.
    rotate_bytes : a stream starts a new file once its current one reaches this size.
    flush_interval_s : wall-clock seconds between flushes (:meth:`tick`).
    can_format : ``"asc"`` or ``"blf"``.
    csv : also write the decoded samples.
    """

    def __init__(self, directory: str | Path, config_toml: str = "", *, rotate_bytes: int = 16 << 20,
                 flush_interval_s: float = 0.5, can_format: str = "asc", csv: bool = True,
                 start_utc: _dt.datetime | None = None):
        start = start_utc or _dt.datetime.now(_dt.timezone.utc)
        base = Path(directory) / start.strftime("%Y%m%dT%H%M%SZ")
        session = base
        k = 1
        while session.exists():
            session = Path(f"{base}_{k}")
            k += 1
        session.mkdir(parents=True)
        self.session = session
        self.errors = 0
        self.bytes = 0
        self.files = 0
        self.flush_interval_s = flush_interval_s
        self._next_flush = None
        (session / "config.toml").write_text(config_toml, encoding="utf-8")
        comment = "".join(f"# {line}\n" for line in config_toml.splitlines())
        self.can = _CanStream(session, "can", "." + can_format, rotate_bytes, self)
        self.serial = _BinaryStream(session, "serial", ".bin", rotate_bytes, self)
        self.samples = (_CsvStream(session, "samples", ".csv", rotate_bytes, self,
                                   header_comment=comment) if csv else None)
        self.late_samples = _CsvStream(session, "late", ".csv", rotate_bytes, self,
                                       header_comment=comment)
        self._streams = [s for s in (self.can, self.serial, self.samples, self.late_samples)
                         if s is not None]

    # the three inputs ----------------------------------------------------------------------
    def can_frame(self, msg) -> None:
        """One python-can ``Message`` as received."""
        self.can.write_frame(msg)

    def serial_bytes(self, data: bytes) -> None:
        """Bytes as read from the serial port."""
        if data:
            self.serial.write(bytes(data))

    def sample(self, s: Sample) -> None:
        """One decoded sample (sensor-log CSV)."""
        if self.samples is not None:
            self.samples.write_sample(s)

    def late(self, s: Sample) -> None:
        """One sample the flight loop received but did not process (``late_NNNN.csv``)."""
        self.late_samples.write_sample(s)

    # housekeeping -------------------------------------------------------------------------
    def tick(self, wall_s: float) -> None:
        """Flush what was written if ``flush_interval_s`` has passed since the last flush."""
        if self._next_flush is None:
            self._next_flush = wall_s + self.flush_interval_s
        elif wall_s >= self._next_flush:
            self.flush()
            self._next_flush = wall_s + self.flush_interval_s

    def flush(self) -> None:
        """Hand everything written to the OS (which keeps it across a kill of this process)."""
        for s in self._streams:
            s.flush()

    def close(self) -> None:
        for s in self._streams:
            s.flush()
            s.close()

    def discard_if_empty(self) -> bool:
        """Close, and remove the session directory if nothing but its config was written (a
        flight that could not start). Returns True if removed."""
        self.close()
        if self.bytes:
            return False
        for p in self.session.iterdir():
            p.unlink()
        self.session.rmdir()
        return True

    def files_of(self, stem: str) -> list[Path]:
        """The files of one stream (``"can"``, ``"serial"``, ``"samples"``) in order."""
        return sorted(self.session.glob(f"{stem}_*"))
