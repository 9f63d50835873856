"""Export of a pass to one wide table (CSV or Parquet): one row per estimate, every signal a column.

Rows: one per ``ADS_ESTIMATE`` (or per ``ATTITUDE_QUATERNION`` for a sender without the custom
dialect), in arrival order. Columns: ``t`` (onboard time, s) and ``recv_time`` (UNIX s) first,
then the estimate in the names of the estimate CSV (docs/conventions.md: ``q_w..q_z``, ``w_x..w_z`` rad/s,
``bias_x..``, ``dw_x..``, ``sigma_att_x..`` rad, ``mode``, ``nis``, ``nis_dof``, ``rejected``),
then the latest value, as of that row, of every other decoded message and of the link
statistics (sample and hold, the way an analyst lines up slower status messages with the
estimate): ``cov.*``, ``filter.*``, ``sensor.<kind><id>.*``, ``loop.*``, ``link.*``. A value
not received yet is empty (CSV) or null (Parquet).

Like the view, it is fed ``handle(msg, recv_time_s)`` with pymavlink messages, so a pass can
be exported live (``ads ground --export``) or from its ``.tlog`` later.

Self-describing (:func:`column_meta`): every column's unit, frame and meaning go into the Parquet
schema as field metadata (``unit``, ``frame``, ``description``; units SI as in
docs/conventions.md, ``1`` for a count or a ratio) and into the CSV as ``# column NAME: unit
[frame] description`` comment lines before the header (read it with
``pandas.read_csv(path, comment="#")``).
"""

from __future__ import annotations

import csv
import dataclasses
import enum
import math
from pathlib import Path

import numpy as np

from ground.decode import DecodeError, decode, onboard_time_s, sensor_name

_PRIMARY = ("ADS_ESTIMATE", "ATTITUDE_QUATERNION")
_PREFIX = {"ADS_COVARIANCE": "cov", "ADS_FILTER_STATUS": "filter", "ADS_LOOP_STATUS": "loop",
           "HIGHRES_IMU": "imu"}
_SKIP = {"t_s", "kind", "sensor_id"}


def _clean(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, enum.Enum):
        return v.value
    if isinstance(v, (bool, np.bool_)):
        return int(v)
    if isinstance(v, np.generic):
        return v.item()
    return v


def _flat(prefix: str, obj) -> dict:
    """Columns ``prefix.field`` of a decoded dataclass; 3-vectors as ``_x/_y/_z``."""
    out = {}
    for f in dataclasses.fields(obj):
        if f.name in _SKIP:
            continue
        v = getattr(obj, f.name)
        if isinstance(v, np.ndarray):
            if v.ndim == 2:      # a covariance: its 1-sigma per state
                v = np.sqrt(np.clip(np.diag(v), 0.0, None))
                names = [f"sigma_{i}" for i in range(v.size)]
            else:
                names = [f"{f.name}_{'xyz'[i]}" if v.size == 3 else f"{f.name}_{i}" for i in range(v.size)]
            for n, x in zip(names, v):
                out[f"{prefix}.{n}"] = _clean(float(x))
        elif v is not None:
            out[f"{prefix}.{f.name}"] = _clean(v)
    return out


# Unit, frame and meaning of each column, by name (first match wins). "1": a count, a ratio or a
# code; frames as docs/conventions.md names them.
_Q = "q_ib, Hamilton, scalar first: body -> ECI"
_COLUMN_RULES: tuple[tuple[str, str, str, str], ...] = (
    ("t", "s", "", "onboard (mission) time of the estimate, from time_usec"),
    ("recv_time", "s", "", "UNIX time the ground received the estimate (.tlog timestamp)"),
    ("q_w", "1", "body->ECI", f"attitude {_Q}, scalar part"),
    ("q_[xyz]", "1", "body->ECI", f"attitude {_Q}, vector part"),
    ("w_[xyz]", "rad/s", "body", "estimated body rate omega_BN_B"),
    ("bias_[xyz]", "rad/s", "body", "estimated gyro bias"),
    ("dw_[xyz]", "rad/s", "body", "estimated d_omega_dy (paper eq. 11-1); empty without it"),
    ("sigma_att_[xyz]", "rad", "body", "1-sigma attitude error per body axis"),
    ("mode", "1", "", "filter mode: init, sun or eclipse"),
    ("nis", "1", "", "normalised innovation squared of the last fused measurement"),
    ("nis_dof", "1", "", "degrees of freedom of nis (chi-square)"),
    ("rejected", "1", "", "measurements gated out this step (count)"),
    ("fused", "1", "", "measurements fused this step (count)"),
    ("cov.sigma_[012]", "rad", "body", "1-sigma of error state ATT (ADS_COVARIANCE)"),
    ("cov.sigma_[345]", "rad/s", "body", "1-sigma of error state BIAS (ADS_COVARIANCE)"),
    ("cov.sigma_[678]", "rad/s", "body", "1-sigma of error state DOMEGA (ADS_COVARIANCE)"),
    ("filter.q_dy", "rad2/s3", "", "dynamics process noise Q_dy in use (ADS_FILTER_STATUS)"),
    ("filter.nis", "1", "", "last NIS (ADS_FILTER_STATUS)"),
    ("filter.mode*", "1", "", "mode / mode request (ADS_FILTER_STATUS)"),
    ("filter.flags", "1", "", "ADS_STATUS_FLAGS bitmask"),
    ("filter.*", "1", "", "count since start (ADS_FILTER_STATUS)"),
    ("sensor.*.health", "1", "", "head health: unknown, ok, silent, invalid"),
    ("sensor.*.age_s", "s", "", "sensor time since the head's last sample (ADS_SENSOR_STATUS)"),
    ("sensor.*", "1", "", "count since start (ADS_SENSOR_STATUS)"),
    ("loop.time_slip_s", "s", "", "sensor time bridged by gyro propagation gaps, accumulated"),
    ("loop.latency_max_s", "s", "", "largest read-to-processed wall time, last interval"),
    ("loop.speed", "1", "", "sensor seconds per wall second, last interval"),
    ("loop.cpu_load", "1", "", "process CPU seconds per sensor second, last interval"),
    ("loop.log_bytes", "By", "", "raw-log bytes written (wraps at 2^32)"),
    ("loop.*", "1", "", "count since start (ADS_LOOP_STATUS)"),
    ("link.rate_hz", "Hz", "", "decoded packets per second, 10 s window"),
    ("link.bytes_per_s", "By/s", "", "bytes per second, 10 s window"),
    ("link.loss_pct*", "%", "", "packet loss from sequence numbers (window / since start)"),
    ("link.junk_bytes", "By", "", "bytes that were not MAVLink frames"),
    ("link.refused", "1", "", "messages refused by the ground's range checks, since start"),
    ("link.seq_jumps", "1", "", "sequence jumps of 128 or more (restart, long burst), since start"),
    ("link.*", "1", "", "count since start (link statistics)"),
    ("imu.mag_B_[xyz]", "T", "body", "measured magnetic field (HIGHRES_IMU)"),
    ("imu.gyro_B_[xyz]", "rad/s", "body", "measured body rate (HIGHRES_IMU)"),
)


def column_meta(name: str) -> dict[str, str]:
    """``{"unit", "frame", "description"}`` of the export column ``name`` (module docstring)."""
    from fnmatch import fnmatchcase

    for pat, unit, frame, text in _COLUMN_RULES:
        if fnmatchcase(name, pat):
            return {"unit": unit, "frame": frame, "description": text}
    return {"unit": "1", "frame": "", "description": ""}


def _estimate_row(e) -> dict:
    """An EstimateMsg (or a standard Attitude) in the estimate CSV's column names
    (docs/conventions.md)."""
    row = {name: float(v) for name, v in zip(("q_w", "q_x", "q_y", "q_z"), e.q_ib)}
    for attr, stem in (("omega_B", "w"), ("bias_B", "bias"), ("domega_B", "dw"), ("sigma_att", "sigma_att")):
        v = getattr(e, attr, None)
        if v is not None:
            for axis, x in zip("xyz", v):
                row[f"{stem}_{axis}"] = _clean(float(x))
    for k in ("mode", "nis", "nis_dof", "rejected", "fused"):
        if hasattr(e, k):
            row[k] = _clean(getattr(e, k))
    return row


class PassExporter:
    """Collect a pass; :meth:`write` to ``.csv`` or ``.parquet``."""

    def __init__(self) -> None:
        self.rows: list[dict] = []
        self._latest: dict = {}
        self._primary: str | None = None

    def handle(self, msg, recv_time_s: float) -> None:
        """Take one pymavlink message (live or from a ``.tlog``)."""
        try:
            d = decode(msg)
        except DecodeError:
            return
        self.handle_decoded(msg.get_type(), d, onboard_time_s(msg), recv_time_s)

    def handle_decoded(self, name: str, d, onboard_s: float | None, recv_time_s: float) -> None:
        if d is None:
            return
        if name in _PRIMARY:
            if self._primary is None or (name == "ADS_ESTIMATE" and self._primary != name):
                if self._primary is not None:
                    self.rows.clear()    # a custom-dialect sender: its estimates are the rows
                self._primary = name
            if name == self._primary:
                row = {"t": None if onboard_s is None else round(onboard_s, 6),
                       "recv_time": round(recv_time_s, 6)}
                row.update(_estimate_row(d))
                row.update(self._latest)
                self.rows.append(row)
        elif name == "ADS_SENSOR_STATUS":
            self._latest.update(_flat(f"sensor.{sensor_name(d)}", d))
        elif name in _PREFIX:
            self._latest.update(_flat(_PREFIX[name], d))

    def log_link(self, snap) -> None:
        """Latest link statistics (:class:`ground.linkstats.LinkSnapshot`) for the next rows."""
        for k, v in snap.as_dict().items():
            if k != "recv_time_s":
                self._latest[f"link.{k}"] = v

    def columns(self) -> list[str]:
        cols: dict[str, None] = {}
        for r in self.rows:
            for k in r:
                cols.setdefault(k, None)
        return list(cols)

    def write(self, path: str | Path) -> int:
        """Write ``.csv`` or ``.parquet`` (by suffix); returns the number of rows."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        cols = self.columns()
        suffix = path.suffix.lower()
        if suffix == ".csv":
            with open(path, "w", newline="") as f:
                f.write("# ads ground pass export: one row per estimate (docs/ground.md); read with "
                        "pandas.read_csv(path, comment='#')\n")
                for c in cols:
                    m = column_meta(c)
                    frame = f" [{m['frame']}]" if m["frame"] else ""
                    f.write(f"# column {c}: {m['unit']}{frame} {m['description']}".rstrip() + "\n")
                w = csv.writer(f)
                w.writerow(cols)
                for r in self.rows:
                    w.writerow(["" if r.get(c) is None else r.get(c) for c in cols])
        elif suffix in (".parquet", ".pq"):
            import pyarrow as pa
            import pyarrow.parquet as pq

            table = pa.table({c: [r.get(c) for r in self.rows] for c in cols})
            fields = [table.schema.field(c).with_metadata(
                {k: v for k, v in column_meta(c).items() if v}) for c in cols]
            schema = pa.schema(fields, metadata={
                "description": "ads ground pass export: one row per estimate (docs/ground.md)",
                "conventions": "docs/conventions.md: SI units; q_ib body->ECI, Hamilton, "
                               "scalar first; t mission time (s), recv_time UNIX time (s)"})
            pq.write_table(table.cast(schema), path)
        else:
            raise ValueError(f"export file {path}: suffix must be .csv or .parquet")
        return len(self.rows)
