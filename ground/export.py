"""Export of a pass to one wide table (CSV or Parquet): one row per estimate, every signal a column.

Rows: one per ``ADS_ESTIMATE`` (or per ``ATTITUDE_QUATERNION`` for a sender without the custom
dialect), in arrival order. Columns: ``t`` (onboard time, s) and ``recv_time`` (UNIX s) first,
then the estimate in the names of DESIGN.md's estimate CSV (``q_w..q_z``, ``w_x..w_z`` rad/s,
``bias_x..``, ``dw_x..``, ``sigma_att_x..`` rad, ``mode``, ``nis``, ``nis_dof``, ``rejected``),
then the latest value, as of that row, of every other decoded message and of the link
statistics (sample and hold, the way an analyst lines up slower status messages with the
estimate): ``cov.*``, ``filter.*``, ``sensor.<kind><id>.*``, ``loop.*``, ``link.*``. A value
not received yet is empty (CSV) or null (Parquet).

Like the view, it is fed ``handle(msg, recv_time_s)`` with pymavlink messages, so a pass can
be exported live (``ads ground --export``) or from its ``.tlog`` later.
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


def _estimate_row(e) -> dict:
    """An EstimateMsg (or a standard Attitude) in DESIGN.md's estimate CSV names."""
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
                f.write("# ads ground pass export: one row per estimate; units in ground/export.py\n")
                w = csv.writer(f)
                w.writerow(cols)
                for r in self.rows:
                    w.writerow(["" if r.get(c) is None else r.get(c) for c in cols])
        elif suffix in (".parquet", ".pq"):
            import pyarrow as pa
            import pyarrow.parquet as pq

            table = pa.table({c: [r.get(c) for r in self.rows] for c in cols})
            pq.write_table(table, path)
        else:
            raise ValueError(f"export file {path}: suffix must be .csv or .parquet")
        return len(self.rows)
