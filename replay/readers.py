"""Reading logged passes: onboard raw logs into samples, tlogs into estimates, truth logs, .rrd contents.

Raw sensor logs (what ``ads replay sensors LOG`` takes)
------------------------------------------------------
The flight logger (:mod:`ads.flight.rawlog`) writes one session directory per run:
``config.toml`` (the resolved flight configuration), ``can_NNNN.asc|.blf`` (every CAN frame as
received), ``serial_NNNN.bin`` (every serial byte as read) and ``samples_NNNN.csv`` (every sample
the flight loop processed, in the order it processed them, in the sensor-log CSV contract plus
the extra columns ``kind, sensor_id, valid, seq``). :func:`open_raw_log` accepts

* a session directory: its ``samples`` stream when present (``source="auto"`` or
  ``"samples"``), else (or with ``source="raw"``) its CAN and serial streams decoded;
* one ``samples_NNNN.csv``, ``can_NNNN.asc/.blf`` or ``serial_NNNN.bin`` file (the session's
  ``config.toml`` next to it is used when present);
* a CSV in the plain sensor-log contract (``ads simulate``'s output, or the truth side channel
  of ``ads sim``): kind :data:`KIND_CONTRACT`, replayed through ``ads estimate``'s row loop.

Why the samples stream is the default: it is exactly what the filter consumed (values, order,
timestamps: ``repr`` floats round-trip bit for bit), so an offline re-run with the onboard
settings reproduces the onboard estimates to rounding. The CAN and serial captures are the
evidence *before* decoding (bad frames included); decoding them again here with the drivers'
own reader (:class:`drivers.can.CanSensorBus` over a python-can bus that reads the log,
:class:`drivers.serial.SerialSensorBus` over pyserial's ``loop://``) gives the same samples the
drivers gave in flight, but the interleaving of the two transports is rebuilt from sample time
(the serial capture has no arrival times), so a sample that was late onboard is used here.

Telemetry
---------
:func:`tlog_estimates` reads the ``ADS_ESTIMATE`` messages of a pass (through the ground's
:func:`ground.receiver.packets_from_tlog`: pymavlink's tlog reader) into arrays.

Rerun recordings
----------------
:func:`rrd_entities` lists the entity paths (and their components) of a ``.rrd`` with the
``rerun rrd print`` command that comes with the SDK; the blueprint store is left out.
"""

from __future__ import annotations

import math
import os
import re
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
import numpy as np

from ads.samples import Sample, SensorKind

KIND_SAMPLES = "samples"      # the flight logger's processed-sample CSV
KIND_RAW = "raw"              # CAN and/or serial captures, decoded here
KIND_CONTRACT = "contract"    # a plain sensor-log CSV (docs/conventions.md)

_KINDS = {k.value: k for k in SensorKind}


class RawLogError(ValueError):
    """A raw log that cannot be used; the message names the file (and line)."""


@dataclass
class RawLogSource:
    """Where the samples of a pass come from (:func:`open_raw_log`)."""

    kind: str                                   # KIND_SAMPLES, KIND_RAW or KIND_CONTRACT
    path: Path                                  # what the user named
    samples: list = field(default_factory=list)  # samples_NNNN.csv files, in order (KIND_RAW:
    #                                              the index of what the loop processed)
    can: list = field(default_factory=list)      # can_NNNN.* files
    serial: list = field(default_factory=list)   # serial_NNNN.bin files
    config: Path | None = None                  # the session's config.toml, if any
    late: list = field(default_factory=list)     # late_NNNN.csv: received, not processed

    def describe(self) -> str:
        if self.kind == KIND_SAMPLES:
            return f"{len(self.samples)} processed-sample file(s)"
        if self.kind == KIND_RAW:
            return f"{len(self.can)} CAN log(s), {len(self.serial)} serial capture(s), decoded"
        return "sensor-log CSV (contract)"


def _numbered(d: Path, stem: str, suffixes: tuple[str, ...]) -> list[Path]:
    return sorted(p for p in d.glob(f"{stem}_*") if p.suffix in suffixes and p.is_file())


def _is_samples_csv(path: Path) -> bool:
    """True if the CSV's header has the flight logger's ``kind`` and ``sensor_id`` columns."""
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            for line in f:
                s = line.strip()
                if not s or s.startswith("#"):
                    continue
                cols = [c.strip() for c in s.split(",")]
                return "kind" in cols and "sensor_id" in cols
    except OSError as exc:
        raise RawLogError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return False


def open_raw_log(path: str | os.PathLike, source: str = "auto") -> RawLogSource:
    """Find out what ``path`` holds (module docstring). ``source``: auto | samples | raw."""
    if source not in ("auto", "samples", "raw"):
        raise ValueError(f"source must be auto, samples or raw, got {source!r}")
    p = Path(path)
    if p.is_dir():
        samples = _numbered(p, "samples", (".csv",))
        can = _numbered(p, "can", (".asc", ".blf"))
        ser = _numbered(p, "serial", (".bin",))
        cfg = p / "config.toml"
        cfg = cfg if cfg.is_file() else None
        if source in ("auto", "samples") and samples:
            return RawLogSource(KIND_SAMPLES, p, samples=samples, config=cfg)
        if source == "samples":
            raise RawLogError(f"{p}: no samples_NNNN.csv in this raw-log directory")
        if can or ser:
            return RawLogSource(KIND_RAW, p, can=can, serial=ser, config=cfg,
                                late=_numbered(p, "late", (".csv",)), samples=samples)
        raise RawLogError(f"{p}: not a raw-log directory (no samples_*.csv, can_*.asc/.blf or "
                          f"serial_*.bin)")
    if not p.is_file():
        raise RawLogError(f"{p}: no such file or directory")
    cfg = p.parent / "config.toml"
    cfg = cfg if cfg.is_file() else None
    suf = p.suffix.lower()
    late = _numbered(p.parent, "late", (".csv",))
    if suf in (".asc", ".blf"):
        return RawLogSource(KIND_RAW, p, can=[p], config=cfg, late=late)
    if suf == ".bin":
        return RawLogSource(KIND_RAW, p, serial=[p], config=cfg, late=late)
    if suf == ".csv":
        if _is_samples_csv(p):
            return RawLogSource(KIND_SAMPLES, p, samples=[p], config=cfg)
        return RawLogSource(KIND_CONTRACT, p, config=None)
    raise RawLogError(f"{p}: unknown raw-log type {p.suffix!r} (want a directory, .csv, .asc, "
                      f".blf or .bin)")


# --- the processed-sample CSV ---------------------------------------------------------------
def _float(cell: str) -> float:
    """A float cell; also numpy 2's scalar repr ``np.float64(0.25)`` (same digits inside)."""
    if cell[:1] == "n" and cell.endswith(")"):
        cell = cell[cell.index("(") + 1:-1]
    return float(cell)


def read_samples_csv(paths) -> list[Sample]:
    """The samples of the flight logger's ``samples_NNNN.csv`` files, in file order.

    Values and times are parsed from their ``repr`` text, so they are the flight loop's floats
    exactly. A sample with ``valid = 0`` has a NaN value (as the drivers give it).
    """
    out: list[Sample] = []
    nan3 = (math.nan, math.nan, math.nan)
    for path in ([paths] if isinstance(paths, (str, Path)) else paths):
        path = Path(path)
        with open(path, encoding="utf-8", newline="") as f:
            header = None
            for lineno, line in enumerate(f, 1):
                s = line.rstrip("\r\n")
                if not s or s.lstrip().startswith("#"):
                    continue
                cells = s.split(",")
                if header is None:
                    header = {c.strip(): i for i, c in enumerate(cells)}
                    need = ("t", "kind", "sensor_id", "valid", "seq")
                    missing = [c for c in need if c not in header]
                    if missing:
                        raise RawLogError(f"{path}:{lineno}: not a processed-sample CSV "
                                          f"(no column {', '.join(missing)})")
                    it, ik, isid, iv, iq = (header[c] for c in need)
                    cols = {k: [header[f"{p}_{a}"] for a in "xyz"]
                            for k, p in ((SensorKind.GYRO, "gyro"), (SensorKind.MAG, "mag"),
                                         (SensorKind.SUN, "sun"))}
                    continue
                if len(cells) != len(header):
                    raise RawLogError(f"{path}:{lineno}: expected {len(header)} fields, "
                                      f"found {len(cells)}")
                try:
                    kind = _KINDS[cells[ik]]
                    valid = cells[iv] == "1"
                    if valid:
                        c = cols[kind]
                        value = np.array([_float(cells[c[0]]), _float(cells[c[1]]),
                                          _float(cells[c[2]])])
                    else:
                        value = np.array(nan3)
                    out.append(Sample(kind, float(cells[it]), value, valid, int(cells[isid]),
                                      int(cells[iq])))
                except (KeyError, ValueError) as exc:
                    raise RawLogError(f"{path}:{lineno}: bad sample row: {exc}") from None
    return out


# --- CAN and serial captures, through the drivers ------------------------------------------
class _LogBus:
    """Factory of a python-can bus that receives the frames of CAN log files (then nothing)."""

    @staticmethod
    def make(files):
        import can

        from replay.player import iter_can_log

        class LogBus(can.BusABC):
            """python-can bus whose ``recv`` returns the next logged frame, then None (one
            frame per read of the driver), and None at the end; ``now_s`` is the receive
            timestamp of the frame last returned (the reader's clock).

            One frame per read: the driver decodes a whole read with the clock it has after the
            read, so a read of many frames (up to its ``MAX_FRAMES_PER_POLL``, 1024: 17 s of a
            12x pass) would judge the first frame's time against the last frame's clock, and
            a wall-time gap of more than its ``max_skew_s`` there reads as a time jump. In
            flight a read takes what arrived since the last one; here each frame is read at
            its own receive time."""

            def __init__(self):
                self._it = (m for f in files for m in iter_can_log(f))
                self.now_s = 0.0
                self.done = False
                self._gave = False
                super().__init__(channel="log")
                self.channel_info = "log:" + ",".join(str(f) for f in files)

            def _recv_internal(self, timeout):
                if self._gave:
                    self._gave = False
                    return None, False
                m = next(self._it, None)
                if m is None:
                    self.done = True
                    return None, False
                self.now_s = float(m.timestamp)
                self._gave = True
                return m, False

            def send(self, msg, timeout=None):  # pragma: no cover - a log is read-only
                raise can.CanOperationError("a CAN log bus cannot send")

        return LogBus()


#: the CAN reader's tolerance between a frame's time and the time predicted from the receive
#: clock, offline (in flight 1 s). A flight reader that was starved of CPU for over a second
#: reads its backlog with a clock that jumped; whether it accepted the first frames after the
#: jump depended on when exactly it decoded them, which no capture records. Offline the reader
#: accepts them all (the wrap is still decided by the prediction: 10 s is under half the 42 s
#: wrap) and the processed-sample index decides what the flight loop used
#: (:func:`replay.reestimate.load_samples`).
OFFLINE_SKEW_S = 10.0


def decode_can_log(files, layout) -> tuple[list[Sample], dict]:
    """Samples of CAN log files decoded by the drivers' :class:`~drivers.can.CanSensorBus`.

    The reader's clock is the log's receive timestamp of the frame being decoded, so its time
    unwrapping sees the pass as it saw it in flight (its consistency check is wider:
    :data:`OFFLINE_SKEW_S`).
    Returns ``(samples in decode order, the reader's health counters)``.
    """
    from drivers.can import CanSensorBus

    bus = _LogBus.make(list(files))
    reader = CanSensorBus(bus, layout=layout, clock=lambda: bus.now_s, max_skew_s=OFFLINE_SKEW_S)
    out: list[Sample] = []
    try:
        while not bus.done:
            out.extend(reader.poll(0.0))
    finally:
        bus.shutdown()
    return out, reader.health()


def decode_serial_capture(files, layout, chunk: int = 4096) -> tuple[list[Sample], dict]:
    """Samples of serial captures decoded by the drivers' :class:`~drivers.serial.SerialSensorBus`
    (over pyserial's ``loop://``, fed ``chunk`` bytes at a time). The capture has no arrival
    times; the reader's clock stands still, so its time base predicts from the last sample."""
    import serial

    from drivers.serial import SerialSensorBus

    port = serial.serial_for_url("loop://", timeout=0)
    reader = SerialSensorBus(port, layout=layout, clock=lambda: 0.0)
    out: list[Sample] = []
    try:
        for f in files:
            with open(f, "rb") as fh:
                while True:
                    data = fh.read(chunk)
                    if not data:
                        break
                    port.write(data)
                    while port.in_waiting:
                        out.extend(reader.poll(0.0))
    finally:
        port.close()
    return out, reader.health()


def merge_by_time(*streams: list[Sample]) -> list[Sample]:
    """Samples of several transports in one time order (stable: equal times keep stream order,
    gyro first as the flight loop orders them)."""
    order = {SensorKind.GYRO: 0, SensorKind.MAG: 1, SensorKind.SUN: 2}
    tagged = [(s.t_s, order[s.kind], i, k, s) for i, st in enumerate(streams)
              for k, s in enumerate(st)]
    tagged.sort(key=lambda x: x[:4])
    return [x[4] for x in tagged]


# --- telemetry ------------------------------------------------------------------------------
@dataclass
class TlogEstimates:
    """The ADS_ESTIMATE messages of a tlog. Shapes (K,), (K, 4), (K, 3)."""

    t_s: np.ndarray
    q_ib: np.ndarray
    sigma_att: np.ndarray
    mode: list
    step: np.ndarray
    packets: int = 0
    received: int = 0
    lost: int = 0
    speed: float = float("nan")   # median ADS_LOOP_STATUS.speed: sensor time per wall time

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


def tlog_estimates(path: str | os.PathLike) -> TlogEstimates:
    """Read the onboard estimates of a pass from its ``.tlog`` (module docstring)."""
    from ads.telemetry import codec
    from ground.linkstats import LinkStats
    from ground.receiver import PacketKind, packets_from_tlog

    if not Path(path).is_file():
        raise FileNotFoundError(f"no such tlog: {path}")
    t, q, sig, mode, step, speed = [], [], [], [], [], []
    stats = LinkStats()
    n = 0
    for p in packets_from_tlog(path):
        n += 1
        stats.update(p)
        if p.kind is not PacketKind.OK:
            continue
        name = p.msg.get_type()
        if name == "ADS_LOOP_STATUS":
            v = codec.decode(p.msg).speed
            if v == v and v > 0:
                speed.append(v)
            continue
        if name != "ADS_ESTIMATE":
            continue
        e = codec.decode(p.msg)
        t.append(e.t_s)
        q.append(e.q_ib)
        sig.append(e.sigma_att)
        mode.append(e.mode)
        step.append(e.step)
    snap = stats.snapshot(stats.last_recv_s)
    return TlogEstimates(np.asarray(t, dtype=float), np.asarray(q, dtype=float).reshape(-1, 4),
                         np.asarray(sig, dtype=float).reshape(-1, 3), mode,
                         np.asarray(step, dtype=np.int64), n, snap.received, snap.lost,
                         float(np.median(speed)) if speed else float("nan"))


@dataclass
class TlogHealth:
    """What a pass's tlog says of the flight loop's health: the last ``ADS_LOOP_STATUS`` and
    ``ADS_SENSOR_STATUS`` counters, the HEARTBEAT receive times, the packets per second."""

    loop: dict                 # the last ADS_LOOP_STATUS (steps, missed_samples, late, ...)
    sensors: dict              # "gyro0" -> the last ADS_SENSOR_STATUS of that sensor
    heartbeat_s: np.ndarray    # receive times (UNIX s) of every HEARTBEAT
    first_packet_s: float      # receive time of the first packet
    per_second: np.ndarray     # packets received in each whole second from the first packet

    recv_s: np.ndarray = field(default_factory=lambda: np.zeros(0))   # every packet's receive time

    def window_max(self, window_s: float = 1.0) -> int:
        """The most packets received in any ``window_s`` (sliding, from each packet on)."""
        r = self.recv_s
        if r.size == 0:
            return 0
        j = np.searchsorted(r, r + window_s, side="left")
        return int(np.max(j - np.arange(r.size)))

    @property
    def samples(self) -> int:
        """Samples the flight loop received (every sensor)."""
        return int(sum(d["samples"] for d in self.sensors.values()))

    @property
    def heartbeat_gap_max_s(self) -> float:
        """Longest time between two HEARTBEATs (receive time); NaN with fewer than two."""
        hb = self.heartbeat_s
        return float(np.max(np.diff(hb))) if hb.size > 1 else math.nan


def tlog_health(path: str | os.PathLike) -> TlogHealth:
    """Read :class:`TlogHealth` from a ``.tlog`` (pymavlink's reader, as :func:`tlog_estimates`)."""
    from ads.telemetry import codec
    from ground.receiver import PacketKind, packets_from_tlog

    loop: dict = {}
    sensors: dict = {}
    hb, recv = [], []
    for p in packets_from_tlog(path):
        recv.append(p.recv_time_s)
        if p.kind is not PacketKind.OK:
            continue
        name = p.msg.get_type()
        if name == "HEARTBEAT":
            hb.append(p.recv_time_s)
        elif name == "ADS_LOOP_STATUS":
            loop = _fields(codec.decode(p.msg))
        elif name == "ADS_SENSOR_STATUS":
            d = codec.decode(p.msg)
            sensors[f"{d.kind.value}{d.sensor_id}"] = _fields(d)
    r = np.asarray(recv, dtype=float)
    first = float(r[0]) if r.size else math.nan
    per_s = (np.bincount(np.floor(r - first).astype(np.int64)) if r.size
             else np.zeros(0, dtype=np.int64))
    return TlogHealth(loop, sensors, np.asarray(hb, dtype=float), first, per_s, np.sort(r))


def _fields(obj) -> dict:
    names = getattr(obj, "__dataclass_fields__", None) or getattr(obj, "__slots__", ())
    return {n: getattr(obj, n) for n in names}


# --- Rerun recordings -----------------------------------------------------------------------
_CHUNK_RE = re.compile(r"^Chunk\(.*\) - (/\S*) - data columns: \[(.*)\]\s*$")


# ``rerun rrd print`` does not say which store a chunk belongs to. The blueprint's entities are
# the viewer's own roots (random view/container ids, the panels); the telemetry view logs none.
_BLUEPRINT_ROOTS = ("view", "container", "viewport", "blueprint_panel", "selection_panel",
                    "time_panel")


def _is_blueprint(entity: str, components) -> bool:
    root = entity.strip("/").split("/", 1)[0]
    return root in _BLUEPRINT_ROOTS or all(
        c.split(":", 1)[0].endswith("Blueprint") or c.startswith("ViewContents:")
        for c in components)


def rrd_entities(path: str | os.PathLike) -> dict[str, set[str]]:
    """``{entity path: {component, ...}}`` of a ``.rrd``'s recording (not its blueprint, not
    ``/__properties``); components as ``Archetype:field``."""
    from ground.app import rerun_executable

    res = subprocess.run([rerun_executable(), "rrd", "print", str(path)], capture_output=True,
                         text=True, timeout=120)
    if res.returncode != 0:
        raise RuntimeError(f"rerun rrd print {path}: {res.stderr.strip()[-500:]}")
    out: dict[str, set[str]] = {}
    for line in res.stdout.splitlines():
        m = _CHUNK_RE.match(line.strip())
        if not m or m.group(1).startswith("/__properties"):
            continue
        comps = {c for c in m.group(2).split() if c}
        if _is_blueprint(m.group(1), comps):
            continue
        out.setdefault(m.group(1), set()).update(comps)
    return out


def rrd_chunks(path: str | os.PathLike) -> int:
    """Number of chunks in the ``.rrd``, recording and blueprint, as ``rerun rrd stats`` counts
    them (``num_chunks``; the figure ``rerun rrd optimize`` reduces)."""
    from ground.app import rerun_executable

    res = subprocess.run([rerun_executable(), "rrd", "stats", "--no-decode", str(path)],
                         capture_output=True, text=True, timeout=120)
    m = re.search(r"^num_chunks = (\d[\d\s]*)$", res.stdout, re.M)   # "2 669": grouped
    if res.returncode != 0 or m is None:
        raise RuntimeError(f"rerun rrd stats {path}: {res.stderr.strip()[-500:]}")
    return int(re.sub(r"\s", "", m.group(1)))


def rrd_compare(a: str | os.PathLike, b: str | os.PathLike) -> tuple[bool, str]:
    """``rerun rrd compare --unordered A B`` (Rerun's own check that two recordings hold the same
    chunks, each with the same data, ignoring row ids): ``(equal, its first error line)``.

    ``--unordered`` because the SDK writes the static scene through its batching thread, whose
    chunks may land at another place in the file than in another run ("the Rerun data model is
    itself unordered", its help says); every chunk must still find its equal.
    """
    from ground.app import rerun_executable

    res = subprocess.run([rerun_executable(), "rrd", "compare", "--unordered", str(a), str(b)],
                         capture_output=True, text=True, timeout=300)
    why = next((ln.strip() for ln in (res.stderr + res.stdout).splitlines() if ln.strip()), "")
    return res.returncode == 0, why[:300]


def truth_log(path: str | os.PathLike):
    """The truth side channel of ``ads sim --truth`` (or any contract CSV with ``q_*``)."""
    from ads.sensorlog import read_log

    log = read_log(path)
    if log.q_ib is None:
        raise RawLogError(f"{path}: no truth columns q_w, q_x, q_y, q_z")
    return log
