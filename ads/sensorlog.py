"""The sensor-log CSV contract (docs/conventions.md): read and write it, exactly.

This is the one module of the estimation side that touches files (Skyfield's ``iokit`` habit):
the simulator, the filters and the study stay pure and exchange :class:`SensorLog` arrays.

The contract
------------
One row per time step, a header row first, comma separated; lines starting with ``#`` are
comments (anywhere in the file); blank lines are skipped; a UTF-8 byte-order mark before the
first line (what spreadsheet programs write) is ignored. Columns (units SI, frames in brackets):

======================================  =====================================================
``t``                                   mission time, s (required; must not decrease)
``gyro_x, gyro_y, gyro_z``              rate, rad/s [body]
``mag_x, mag_y, mag_z``                 magnetic field, T [body]
``sun_x, sun_y, sun_z``                 unit sun vector [body]; empty when no valid sun sample
``sun_ref_x, sun_ref_y, sun_ref_z``     optional: unit sun vector [ECI] (reference)
``mag_ref_x, mag_ref_y, mag_ref_z``     optional: magnetic field, T [ECI] (reference)
``q_w, q_x, q_y, q_z``                  optional truth: ``q_ib`` (body -> ECI, scalar first)
``w_x, w_y, w_z``                       optional truth: body rate, rad/s [body]
``eclipse``                             optional truth: 0/1
``tau_x, tau_y, tau_z``                 optional: known control torque, N m [body]
======================================  =====================================================

A measurement cell is empty or ``nan`` when that sensor gave nothing that step. A number is
written in decimal ASCII (``-1.5``, ``2e-7``, ``nan``, ``inf``); Python's other spellings
(``1_0``, non-ASCII digits) are refused, as numpy's reader refuses them. Extra columns are
ignored by the reader: not parsed, any text allowed (their names are in :attr:`SensorLog.extra`).

Choice made here: the contract names ``t`` as required and lists the measurement columns; we
require the header to carry ``t`` *and* all nine measurement columns (a log says which sensors it
could have carried, and an empty cell says "no sample this step"), and an optional group is
all-or-nothing (``sun_ref_x`` without ``sun_ref_y`` is an error, not a silently ignored column).

Header comments
---------------
``# key: value`` lines are recorded as text in :attr:`SensorLog.meta` (``ads simulate`` writes
the description it used as ``# config.TABLE.KEY: VALUE`` lines, VALUE a TOML value). A ``# key =
value`` line is a TOML assignment: a quoted string's value is recorded without its quotes and a
trailing ``# comment`` is dropped (``# field = "igrf"  # the model`` gives ``igrf``). When the
comments before the header row hold a whole commented TOML document (a ``# [table]`` line among
them, and the block parses: what the flight loop's raw log ``samples_NNNN.csv`` writes, its
resolved configuration), the document is recorded in the same ``config.TABLE.KEY`` form as
``ads simulate``'s lines (arrays of tables as one inline array), and none of its keys bare:
a key such as ``rate_hz`` means nothing outside its table.

Errors
------
Every problem with a file raises :class:`SensorLogError` (a ``ValueError``) whose one-line message
names the file and the line, e.g. ``log.csv:17: column 'mag_y': not a number: 'abc'``.

Speed
-----
The reader parses with numpy's C tokenizer (``np.loadtxt``) after turning empty cells into
``nan`` with one regular-expression pass; only when that fails does it walk the lines in Python
to find and name the bad one. Measured on this project's 2-core machine: a 24-hour, 10 Hz log
(864,000 rows, 24 columns, 290 MB) loads in about 7 s (see ``tests/ads/test_sensorlog.py``).

Writing
-------
:class:`LogWriter` writes the resolved configuration as ``# key: value`` comment lines before the
header (so a log says how it was made), then blocks of rows, flushing after every block: a crash
loses at most the rows of the block being written.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
from dataclasses import dataclass, field
from typing import Iterable, Mapping

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

import numpy as np

__all__ = [
    "SensorLogError",
    "SensorLog",
    "LogWriter",
    "read_log",
    "write_log",
    "REQUIRED_COLUMNS",
    "GROUPS",
]


class SensorLogError(ValueError):
    """A sensor log that breaks the contract; the message names ``file:line``."""

    def __init__(self, path: str, line: int | None, message: str):
        self.path = str(path)
        self.line = line
        self.reason = message
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")


def _xyz(prefix: str) -> tuple[str, str, str]:
    return (f"{prefix}_x", f"{prefix}_y", f"{prefix}_z")


# Column groups: attribute name on SensorLog -> CSV column names, in order.
GROUPS: dict[str, tuple[str, ...]] = {
    "gyro_B": _xyz("gyro"),
    "mag_B": _xyz("mag"),
    "sun_B": _xyz("sun"),
    "sun_I": _xyz("sun_ref"),
    "mag_I": _xyz("mag_ref"),
    "q_ib": ("q_w", "q_x", "q_y", "q_z"),
    "omega_B": ("w_x", "w_y", "w_z"),
    "eclipse": ("eclipse",),
    "tau_B": _xyz("tau"),
}
MEASUREMENT_GROUPS = ("gyro_B", "mag_B", "sun_B")
OPTIONAL_GROUPS = ("sun_I", "mag_I", "q_ib", "omega_B", "eclipse", "tau_B")
REQUIRED_COLUMNS: tuple[str, ...] = ("t",) + sum((GROUPS[g] for g in MEASUREMENT_GROUPS), ())


@dataclass
class SensorLog:
    """A sensor log in memory. Shapes ``(K,)``/``(K, 3)``/``(K, 4)``; NaN where a sensor gave nothing.

    Optional groups are ``None`` when the file has no such columns. ``meta`` holds the ``# key:
    value`` comment lines (strings; module docstring, "Header comments"); ``extra`` the names of the columns outside the contract
    (ignored: not parsed).
    """

    t: np.ndarray
    gyro_B: np.ndarray
    mag_B: np.ndarray
    sun_B: np.ndarray
    sun_I: np.ndarray | None = None
    mag_I: np.ndarray | None = None
    q_ib: np.ndarray | None = None
    omega_B: np.ndarray | None = None
    eclipse: np.ndarray | None = None
    tau_B: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    extra: list = field(default_factory=list)
    path: str = ""

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def has_truth(self) -> bool:
        return self.q_ib is not None

    @property
    def has_reference(self) -> bool:
        return self.sun_I is not None and self.mag_I is not None


# --- reading ----------------------------------------------------------------------------------
_META_RE = re.compile(r"^#\s*([A-Za-z0-9_.\-]+)\s*[:=]\s*(.*?)\s*$")


_TABLE_RE = re.compile(r"^#\s*\[\[?\s*[A-Za-z0-9_.\-]+\s*\]\]?\s*$")
_ASSIGN_RE = re.compile(r"^#\s*[A-Za-z0-9_.\-]+\s*=")


def _toml_value(text: str):
    """The value of a TOML assignment's right-hand side (comment allowed), or None."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return None


def _toml_text(v) -> str:
    """A TOML value's text (inline form): what :func:`_toml_value` reads back to ``v``."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if v != v else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)      # a TOML basic string
    if isinstance(v, list):
        return "[" + ", ".join(_toml_text(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_toml_text(x)}" for k, x in v.items()) + "}"
    return json.dumps(str(v))            # dates and times: as their text


def _skip(line: str, meta: dict) -> bool:
    """True for a blank or comment line; a ``# key: value`` or ``# key = value`` comment is
    recorded in ``meta`` (module docstring, "Header comments")."""
    s = line.strip()
    if not s:
        return True
    if s.startswith("#"):
        m = _META_RE.match(s)
        if m:
            value = m.group(2)
            if _ASSIGN_RE.match(s):
                v = _toml_value(value)
                if isinstance(v, str):
                    value = v
                elif v is not None:
                    value = _toml_text(v)
            meta.setdefault(m.group(1), value)
        return True
    return False


def _toml_document(comments: list[str]) -> dict | None:
    """The ``config.TABLE.KEY -> TOML text`` lines of a commented TOML document (the comment
    lines before the header), or None when they are not one (module docstring)."""
    if not any(_TABLE_RE.match(c.strip()) for c in comments):
        return None
    text = "\n".join(c.strip()[2:] if c.strip().startswith("# ") else c.strip()[1:]
                     for c in comments)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        return None
    out: dict[str, str] = {}

    def flatten(node: dict, prefix: str) -> None:
        for k, v in node.items():
            if isinstance(v, dict):
                flatten(v, f"{prefix}{k}.")
            else:
                out[f"config.{prefix}{k}"] = _toml_text(v)

    flatten(doc, "")
    return out


_NUMBER_RE = re.compile(r"[+-]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|nan|inf|infinity)",
                        re.IGNORECASE | re.ASCII)


def _number(cell: str) -> float:
    """One cell: empty is NaN; otherwise a decimal number (module docstring), else ValueError."""
    s = cell.strip()
    if s == "":
        return math.nan
    if not _NUMBER_RE.fullmatch(s):
        raise ValueError(s)
    return float(s)


def _parse_python(path: str, lines: list[str], numbers: list[int], header: list[str],
                  use: list[int]) -> np.ndarray:
    """The slow, exact path: parse cell by cell, raising for the first bad line.

    Used only when numpy's tokenizer refused the file: either a line is bad (the error names
    it) or the file has a legal form the fast path does not handle (whitespace-only cells).
    """
    n = len(header)
    out = np.empty((len(lines), len(use)))
    for r, (text, lineno) in enumerate(zip(lines, numbers)):
        cells = text.rstrip("\r").split(",")
        if len(cells) != n:
            raise SensorLogError(path, lineno, f"expected {n} fields (header), found {len(cells)}")
        for k, i in enumerate(use):
            try:
                out[r, k] = _number(cells[i])
            except ValueError:
                raise SensorLogError(path, lineno, f"column {header[i]!r}: not a number: "
                                     f"{cells[i].strip()!r}") from None
    return out


def read_log(path: str | os.PathLike, *, required: Iterable[str] = REQUIRED_COLUMNS) -> SensorLog:
    """Read a sensor log in the CSV contract (module docstring).

    Parameters
    ----------
    path : the CSV file.
    required : the columns that must be in the header (default :data:`REQUIRED_COLUMNS`).

    Raises
    ------
    SensorLogError
        Missing file, no header, a missing required column, a partial optional group, a row with
        the wrong number of fields, a cell of a contract column that is not a number, a
        non-finite time, or time going backwards; the message names ``file:line``.
    """
    path = str(path)
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as exc:
        raise SensorLogError(path, None, f"cannot read: {exc.strerror or exc}") from None
    if raw.startswith(b"\xef\xbb\xbf"):
        raw = raw[3:]                      # a UTF-8 byte-order mark (spreadsheet export)
    if b"\r" in raw:
        raw = raw.replace(b"\r\n", b"\n").replace(b"\r", b"\n")

    meta: dict[str, str] = {}
    header: list[str] | None = None
    header_line = 0
    comments: list[str] = []
    # The header and the comments before it are found line by line; the data in bulk below.
    pos = 0
    lineno = 0
    while pos < len(raw):
        end = raw.find(b"\n", pos)
        end = len(raw) if end < 0 else end
        lineno += 1
        line = raw[pos:end].decode("utf-8", errors="replace")
        pos = end + 1
        if _skip(line, {}):
            comments.append(line)
            continue
        header = [c.strip() for c in line.strip().split(",")]
        header_line = lineno
        break
    if header is None:
        raise SensorLogError(path, None, "no header row")
    document = _toml_document(comments)
    if document is not None:
        meta.update(document)
    else:
        for line in comments:
            _skip(line, meta)
    dup = {c for c in header if header.count(c) > 1}
    if dup:
        raise SensorLogError(path, header_line, f"duplicate column(s) {sorted(dup)}")
    missing = [c for c in required if c not in header]
    if missing:
        raise SensorLogError(path, header_line,
                             f"missing required column{'s' if len(missing) > 1 else ''} "
                             + ", ".join(repr(c) for c in missing))
    for g in OPTIONAL_GROUPS:
        have = [c for c in GROUPS[g] if c in header]
        if have and len(have) != len(GROUPS[g]):
            lack = [c for c in GROUPS[g] if c not in header]
            raise SensorLogError(path, header_line,
                                 f"partial column group: has {have} but not {lack}")

    body = raw[pos:].rstrip(b" \t\n")
    # Line numbers of the data rows: contiguous after the header unless the body has comment
    # or blank lines (then filtered in Python, the slow path).
    numbers: list[int] | range
    if b"\n#" in body or b"\n\n" in body or body.startswith(b"#") or b"\n \n" in body:
        lines = body.decode("utf-8", errors="replace").split("\n")
        keep = [(ln, header_line + 1 + j) for j, ln in enumerate(lines) if not _skip(ln, meta)]
        body = "\n".join(ln for ln, _ in keep).encode("utf-8")
        numbers = [n for _, n in keep]
    else:
        numbers = range(header_line + 1, header_line + 1 + (body.count(b"\n") + 1 if body else 0))

    known = {"t"}.union(*[set(v) for v in GROUPS.values()])
    use = [i for i, c in enumerate(header) if c in known]
    used = [header[i] for i in use]
    if body:
        # Empty cells -> "nan" with bytes.replace (5x faster than a regular expression here):
        # two passes catch runs of empties, then a leading and a trailing empty per line.
        fixed = body
        if b",," in fixed:
            fixed = fixed.replace(b",,", b",nan,")
            if b",," in fixed:
                fixed = fixed.replace(b",,", b",nan,")
        if b",\n" in fixed:
            fixed = fixed.replace(b",\n", b",nan\n")
        if b"\n," in fixed:
            fixed = fixed.replace(b"\n,", b"\nnan,")
        if fixed.endswith(b","):
            fixed += b"nan"
        if fixed.startswith(b","):
            fixed = b"nan" + fixed
        try:
            arr = np.loadtxt(io.BytesIO(fixed), delimiter=",", dtype=float, ndmin=2,
                             comments=None, usecols=use)
            # loadtxt with usecols does not see a row with extra trailing fields: the total
            # comma count must also match (a row short of one and another long by one would
            # cancel; the fields they moved would then fail to parse or be extra-column text).
            if body.count(b",") != arr.shape[0] * (len(header) - 1):
                raise ValueError("field count")
        except ValueError:
            lines = body.decode("utf-8", errors="replace").split("\n")
            arr = _parse_python(path, lines, list(numbers), header, use)
    else:
        arr = np.empty((0, len(use)))

    col = {name: i for i, name in enumerate(used)}
    t = arr[:, col["t"]].copy() if "t" in col else np.arange(arr.shape[0], dtype=float)
    bad_t = ~np.isfinite(t)
    if bad_t.any():
        k = int(np.argmax(bad_t))
        raise SensorLogError(path, numbers[k], f"column 't': time is not finite: {t[k]!r}")
    back = np.diff(t) < 0.0
    if back.any():
        k = int(np.argmax(back)) + 1
        raise SensorLogError(path, numbers[k],
                             f"time goes backwards: t = {t[k]:.9g} s after {t[k - 1]:.9g} s")

    def group(g: str) -> np.ndarray | None:
        names = GROUPS[g]
        if names[0] not in col:
            return None
        out = arr[:, [col[c] for c in names]]
        return out[:, 0].copy() if len(names) == 1 else np.ascontiguousarray(out)

    k_rows = arr.shape[0]
    nan3 = np.full((k_rows, 3), np.nan)
    return SensorLog(
        t=t,
        gyro_B=group("gyro_B") if "gyro_x" in col else nan3.copy(),
        mag_B=group("mag_B") if "mag_x" in col else nan3.copy(),
        sun_B=group("sun_B") if "sun_x" in col else nan3.copy(),
        sun_I=group("sun_I"),
        mag_I=group("mag_I"),
        q_ib=group("q_ib"),
        omega_B=group("omega_B"),
        eclipse=group("eclipse"),
        tau_B=group("tau_B"),
        meta=meta,
        extra=[c for c in header if c not in known],
        path=path,
    )


# --- writing ----------------------------------------------------------------------------------
def columns_for(groups: Iterable[str], extra: Iterable[str] = ()) -> list[str]:
    """CSV column names for ``t`` + the given :data:`GROUPS` (measurements always) + extras."""
    cols = list(REQUIRED_COLUMNS)
    for g in groups:
        if g in MEASUREMENT_GROUPS:
            continue
        cols.extend(GROUPS[g])
    cols.extend(extra)
    return cols


class LogWriter:
    """Write a sensor log block by block; the file is flushed after every block.

    ``LogWriter(path, groups=("sun_I", "mag_I", "q_ib", "omega_B", "eclipse"), meta={...})``
    then ``write(t=..., gyro_B=..., ...)`` with arrays of one block (``(K,)``/``(K, 3)``) for
    every group named, and ``close()`` (or use it as a context manager). NaN measurements are
    written as empty cells. Numbers are written with 12 significant digits (``%.12g``): 0.1 us
    in ``t`` up to 10^5 s, and far below every sensor's noise.
    """

    FMT = "%.12g"

    def __init__(self, path: str | os.PathLike, groups: Iterable[str] = (),
                 meta: Mapping[str, object] | None = None, extra: Iterable[str] = ()):
        self.path = str(path)
        self.groups = [g for g in MEASUREMENT_GROUPS] + [g for g in groups
                                                         if g not in MEASUREMENT_GROUPS]
        for g in self.groups:
            if g not in GROUPS:
                raise ValueError(f"unknown column group {g!r}; known: {', '.join(GROUPS)}")
        self.extra = list(extra)
        self.columns = columns_for(self.groups, self.extra)
        parent = os.path.dirname(os.path.abspath(self.path))
        os.makedirs(parent, exist_ok=True)
        self._f = open(self.path, "w", encoding="utf-8", newline="\n")
        for key, value in (meta or {}).items():
            for i, part in enumerate(str(value).splitlines() or [""]):
                self._f.write(f"# {key}: {part}\n" if i == 0 else f"#   {part}\n")
        self._f.write(",".join(self.columns) + "\n")
        self._f.flush()
        self.rows = 0

    def write(self, t: np.ndarray, **arrays: np.ndarray) -> None:
        t = np.asarray(t, dtype=float).reshape(-1)
        k = t.shape[0]
        parts = [t[:, None]]
        for g in self.groups:
            if g not in arrays or arrays[g] is None:
                if g in MEASUREMENT_GROUPS:
                    parts.append(np.full((k, 3), np.nan))
                    continue
                raise ValueError(f"LogWriter.write: missing group {g!r}")
            a = np.asarray(arrays[g], dtype=float).reshape(k, -1)
            if a.shape[1] != len(GROUPS[g]):
                raise ValueError(f"LogWriter.write: {g} has {a.shape[1]} columns, "
                                 f"expected {len(GROUPS[g])}")
            parts.append(a)
        for name in self.extra:
            parts.append(np.asarray(arrays[name], dtype=float).reshape(k, 1))
        block = np.hstack(parts)
        buf = io.StringIO()
        np.savetxt(buf, block, fmt=self.FMT, delimiter=",")
        out = buf.getvalue().replace("nan", "")
        self._f.write(out)
        self._f.flush()
        self.rows += k

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            self._f.close()

    def __enter__(self) -> "LogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_log(path: str | os.PathLike, log: SensorLog, meta: Mapping[str, object] | None = None,
              block_rows: int = 10000) -> None:
    """Write a whole :class:`SensorLog` (its optional groups that are not ``None``)."""
    groups = [g for g in OPTIONAL_GROUPS if getattr(log, g) is not None]
    m = dict(log.meta)
    m.update(meta or {})
    with LogWriter(path, groups=groups, meta=m) as w:
        for s in range(0, len(log), block_rows):
            sl = slice(s, s + block_rows)
            w.write(log.t[sl], **{g: getattr(log, g)[sl] for g in w.groups})
