"""The sensor-log CSV contract: round trip, error messages naming file:line, speed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ads.sensorlog import REQUIRED_COLUMNS, LogWriter, SensorLogError, read_log, write_log

HEADER = ",".join(REQUIRED_COLUMNS)


def _write(path, text):
    path.write_text(text)
    return str(path)


def _row(t, *vals):
    cells = [f"{t:g}"] + ["" if v is None else str(v) for v in vals]
    cells += [""] * (len(REQUIRED_COLUMNS) - len(cells))
    return ",".join(cells)


def test_round_trip_with_optional_groups_and_meta(tmp_path):
    rng = np.random.default_rng(4)
    K = 57
    t = np.arange(K) * 0.1
    mag = rng.normal(size=(K, 3)) * 3e-5
    mag[1::10] = np.nan
    sun = rng.normal(size=(K, 3))
    sun[::3] = np.nan
    q = rng.normal(size=(K, 4))
    arrays = dict(gyro_B=rng.normal(size=(K, 3)) * 0.01, mag_B=mag, sun_B=sun,
                  sun_I=rng.normal(size=(K, 3)), mag_I=rng.normal(size=(K, 3)) * 3e-5,
                  q_ib=q, omega_B=rng.normal(size=(K, 3)), eclipse=(t > 3).astype(float))
    p = str(tmp_path / "log.csv")
    with LogWriter(p, groups=["sun_I", "mag_I", "q_ib", "omega_B", "eclipse"],
                   meta={"seed": 7, "epoch": "2025-03-20T12:00:00Z"}) as w:
        w.write(t[:20], **{k: v[:20] for k, v in arrays.items()})
        w.write(t[20:], **{k: v[20:] for k, v in arrays.items()})
    log = read_log(p)
    assert len(log) == K
    assert log.meta["seed"] == "7" and log.meta["epoch"] == "2025-03-20T12:00:00Z"
    np.testing.assert_allclose(log.t, t, rtol=0, atol=1e-12)
    for k, v in arrays.items():
        np.testing.assert_allclose(getattr(log, k), v, rtol=1e-11, atol=0, equal_nan=True)
    assert log.tau_B is None and log.has_truth and log.has_reference
    # NaN measurements are written as empty cells.
    row2 = open(p).read().splitlines()[3 + 1]
    assert ",," in row2
    # write_log of what was read gives the same arrays back
    p2 = str(tmp_path / "again.csv")
    write_log(p2, log)
    log2 = read_log(p2)
    np.testing.assert_array_equal(log2.q_ib, log.q_ib)
    assert log2.meta["seed"] == "7"


def test_empty_and_nan_cells_comments_crlf_and_extra_text_columns(tmp_path):
    text = ("# made: by hand\r\n" + HEADER + ",note\r\n"
            + _row(0.0, 1, 2, 3, 4, 5, 6) + ",hello\r\n"
            + "# a comment in the middle\r\n\r\n"
            + _row(0.5, 1, 2, 3, "nan", "nan", "nan", 0, 0, 1) + ",x y z\r\n")
    log = read_log(_write(tmp_path / "a.csv", text))
    assert log.meta == {"made": "by hand"}
    assert log.extra == ["note"]
    np.testing.assert_array_equal(log.t, [0.0, 0.5])
    assert np.isnan(log.sun_B[0]).all() and np.isnan(log.mag_B[1]).all()
    np.testing.assert_array_equal(log.sun_B[1], [0, 0, 1])
    assert log.q_ib is None and log.eclipse is None


def test_whitespace_cells_nan_spellings_and_t_not_first(tmp_path):
    cols = list(REQUIRED_COLUMNS[1:]) + ["t"]
    rows = ["1,2,3, , ,\t,NaN,nan,NAN,0.5", "1,2,3,4,5,6,0,0,1,0.7"]
    log = read_log(_write(tmp_path / "w.csv", ",".join(cols) + "\n" + "\n".join(rows) + "\n"))
    np.testing.assert_array_equal(log.t, [0.5, 0.7])
    assert np.isnan(log.mag_B[0]).all() and np.isnan(log.sun_B[0]).all()
    np.testing.assert_array_equal(log.sun_B[1], [0, 0, 1])
    rows = [",2,3,4,5,6,7,8,9,0.1"]
    log = read_log(_write(tmp_path / "l.csv", ",".join(cols) + "\n" + "\n".join(rows)))
    assert np.isnan(log.gyro_B[0, 0]) and log.gyro_B[0, 1] == 2.0


def test_missing_required_column_names_header_line(tmp_path):
    cols = [c for c in REQUIRED_COLUMNS if c != "mag_y"]
    p = _write(tmp_path / "m.csv", "# x: 1\n" + ",".join(cols) + "\n" + ",".join(["0"] * len(cols)))
    with pytest.raises(SensorLogError) as ei:
        read_log(p)
    assert str(ei.value) == f"{p}:2: missing required column 'mag_y'"
    assert isinstance(ei.value, ValueError)


def test_non_numeric_cell_names_line_and_column(tmp_path):
    lines = [HEADER] + [_row(0.1 * k, 1, 2, 3, 4, 5, 6) for k in range(20)]
    bad = lines[16].split(",")
    bad[REQUIRED_COLUMNS.index("mag_y")] = "abc"
    lines[16] = ",".join(bad)
    p = _write(tmp_path / "log.csv", "# c\n" + "\n".join(lines) + "\n")
    with pytest.raises(SensorLogError) as ei:
        read_log(p)
    assert str(ei.value) == f"{p}:18: column 'mag_y': not a number: 'abc'"
    assert "\n" not in str(ei.value)


def test_a_utf8_byte_order_mark_is_ignored(tmp_path):
    """What spreadsheet programs write first: not part of the first column's name."""
    body = "# grade: default\n" + HEADER + "\n" + _row(0.0, 1, 2, 3) + "\n" + _row(0.1, 4, 5, 6) + "\n"
    p = tmp_path / "bom.csv"
    p.write_bytes(b"\xef\xbb\xbf" + body.encode())
    log = read_log(p)
    np.testing.assert_array_equal(log.t, [0.0, 0.1])
    np.testing.assert_array_equal(log.gyro_B[1], [4, 5, 6])
    assert log.meta == {"grade": "default"}
    p.write_bytes(b"\xef\xbb\xbf" + body.split("\n", 1)[1].encode())   # BOM before the header
    assert len(read_log(p)) == 2


@pytest.mark.parametrize("cell", ["1_0", "1_000.5", "\u0661\u0662", "0x10", "1e", "--1", "1.2.3"])
def test_python_only_number_spellings_are_refused_naming_line_and_column(tmp_path, cell):
    """``float()`` reads ``1_0`` as 10 and Arabic-Indic digits as numbers; the contract does not."""
    lines = [HEADER] + [_row(0.1 * k, 1, 2, 3) for k in range(5)]
    bad = lines[3].split(",")
    bad[REQUIRED_COLUMNS.index("gyro_y")] = cell
    lines[3] = ",".join(bad)
    p = tmp_path / "u.csv"
    p.write_text("\n".join(lines) + "\n", encoding="utf-8")
    with pytest.raises(SensorLogError) as ei:
        read_log(p)
    assert str(ei.value) == f"{p}:4: column 'gyro_y': not a number: {cell!r}"


def test_ads_estimate_csv_errors_go_to_stderr_exit_2(tmp_path):
    import subprocess
    import sys

    lines = [HEADER] + [_row(0.1 * k, 1, 2, 3) for k in range(5)]
    lines[2] = lines[2].replace("0.1,1,", "0.1,1_0,", 1)
    p = tmp_path / "u.csv"
    p.write_text("\n".join(lines) + "\n")
    r = subprocess.run([sys.executable, "-m", "ads", "estimate", str(p)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip() == f"ads estimate: {p}:3: column 'gyro_x': not a number: '1_0'"


def test_time_backwards_and_wrong_field_count(tmp_path):
    lines = [HEADER] + [_row(t, 1, 2, 3) for t in (0.0, 0.1, 0.2, 0.15, 0.3)]
    p = _write(tmp_path / "b.csv", "\n".join(lines))
    with pytest.raises(SensorLogError, match=r"b\.csv:5: time goes backwards: t = 0\.15 s after 0\.2 s"):
        read_log(p)
    lines = [HEADER, _row(0.0, 1), _row(0.1, 1) + ",7"]
    p = _write(tmp_path / "c.csv", "\n".join(lines))
    with pytest.raises(SensorLogError, match=r"c\.csv:3: expected 10 fields"):
        read_log(p)


def test_partial_group_empty_time_and_no_header(tmp_path):
    p = _write(tmp_path / "g.csv", HEADER + ",q_w,q_x\n" + _row(0, 1) + ",1,0\n")
    with pytest.raises(SensorLogError, match=r"g\.csv:1: partial column group"):
        read_log(p)
    p = _write(tmp_path / "e.csv", HEADER + "\n" + _row(0, 1) + "\n" + "," * 9 + "\n")
    with pytest.raises(SensorLogError, match=r"e\.csv:3: column 't': time is not finite"):
        read_log(p)
    p = _write(tmp_path / "h.csv", "# only comments\n\n")
    with pytest.raises(SensorLogError, match="no header row"):
        read_log(p)
    with pytest.raises(SensorLogError, match="cannot read"):
        read_log(str(tmp_path / "absent.csv"))


def test_writer_flushes_each_block(tmp_path):
    p = str(tmp_path / "f.csv")
    w = LogWriter(p, meta={"seed": 1})
    w.write(np.array([0.0, 0.1]), gyro_B=np.zeros((2, 3)))
    # Not closed: what a crash would leave behind is already a readable log.
    log = read_log(p)
    assert len(log) == 2 and np.isnan(log.mag_B).all()
    w.close()


@pytest.mark.slow
def test_day_long_log_loads(tmp_path):
    """24 h at 10 Hz (864,000 rows, 24 columns) loads whole and exact. Its speed is measured by
    bench/bench_sim_io.py, not here (timed tests fail on a shared machine)."""
    K = 864_000
    rng = np.random.default_rng(0)
    p = str(tmp_path / "day.csv")
    with LogWriter(p, groups=["sun_I", "mag_I", "q_ib", "omega_B", "eclipse"]) as w:
        for s in range(0, K, 144_000):
            k = min(144_000, K - s)
            mag = rng.normal(size=(k, 3)) * 3e-5
            mag[1::10] = np.nan
            w.write(np.arange(s, s + k) / 10.0, gyro_B=rng.normal(size=(k, 3)) * 0.01, mag_B=mag,
                    sun_B=np.where(rng.random((k, 1)) < 0.4, np.nan, rng.normal(size=(k, 3))),
                    sun_I=rng.normal(size=(k, 3)), mag_I=rng.normal(size=(k, 3)),
                    q_ib=rng.normal(size=(k, 4)), omega_B=rng.normal(size=(k, 3)),
                    eclipse=(rng.random(k) < 0.35).astype(float))
    log = read_log(p)
    assert len(log) == K
    np.testing.assert_array_equal(log.t[-3:], np.arange(K - 3, K) / 10.0)
    assert np.isnan(log.mag_B[1::10]).all() and np.isfinite(log.mag_B[0::10]).all()

_finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, width=64)
_cell = st.one_of(st.just(float("nan")), _finite)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(*[_cell] * 9, st.booleans()), min_size=1, max_size=30),
       st.lists(st.floats(min_value=0, max_value=10, allow_nan=False), min_size=1, max_size=30))
def test_round_trip_property(tmp_path_factory, rows, dts):
    """Any finite/NaN measurements written by LogWriter read back equal (12 significant digits)."""
    K = len(rows)
    t = np.cumsum(np.resize(np.asarray(dts), K))
    vals = np.array([r[:9] for r in rows], dtype=float)
    ecl = np.array([float(r[9]) for r in rows])
    p = str(tmp_path_factory.mktemp("rt") / "r.csv")
    with LogWriter(p, groups=["eclipse"]) as w:
        w.write(t, gyro_B=vals[:, 0:3], mag_B=vals[:, 3:6], sun_B=vals[:, 6:9], eclipse=ecl)
    log = read_log(p)
    np.testing.assert_allclose(log.t, t, rtol=1e-11, atol=1e-300)
    got = np.hstack([log.gyro_B, log.mag_B, log.sun_B])
    np.testing.assert_array_equal(np.isnan(got), np.isnan(vals))
    np.testing.assert_allclose(got, vals, rtol=1e-11, atol=1e-300, equal_nan=True)
    np.testing.assert_array_equal(log.eclipse, ecl)


RAW_LOG = Path(__file__).resolve().parents[1] / "data" / "pass_small" / "rawlog"


def test_toml_assignments_in_comments_are_read_as_toml(tmp_path):
    """``# key = value`` is TOML: the quotes and a trailing comment are not part of the value
    (``# key: value`` stays text, as before)."""
    p = _write(tmp_path / "a.csv", '# field = "igrf"     # magnetic field model\n'
                                   "# a_m = 6728137.0  # m\n# note: \"as is\"  # kept\n"
                                   "# free = not toml\n"
                                   f"{HEADER}\n{_row(0.0, 1, 2, 3)}\n")
    meta = read_log(p).meta
    assert meta["field"] == "igrf" and meta["a_m"] == "6728137.0"
    assert meta["note"] == '"as is"  # kept' and meta["free"] == "not toml"


def test_a_raw_log_header_is_its_flight_configuration():
    """The flight loop's raw log carries its resolved configuration as a commented TOML
    document: read in the ``config.TABLE.KEY`` form of ``ads simulate``'s header (arrays of
    tables too), the same values as the session's config.toml, and no bare keys."""
    from ads.flight import config as fc
    from ads.flight.spacecraft import table_from_meta

    log = read_log(RAW_LOG / "samples_0000.csv")
    assert log.meta["config.mission.field"] == '"igrf"'
    assert not any(k in log.meta for k in ("field", "rate_hz", "epoch_utc"))
    table = table_from_meta(log.meta)
    assert len(table["sensors"]["sun"]["heads"]) == 5
    assert fc.from_dict(table) == fc.from_dict(fc.tomllib.loads(
        (RAW_LOG / "config.toml").read_text()))


def test_ads_estimate_runs_on_a_raw_log_with_the_flight_s_references(capsys):
    """``ads estimate samples_0000.csv`` (it failed on the quoted field model): the sensors and
    body of the header, and the onboard references of its [mission] exactly as ``ads fly``
    built them (the pass's own epoch and true anomaly, not a default orbit)."""
    import json

    from ads.cli import main
    from ads.estimation import references
    from ads.flight import config as fc
    from ads.flight.app import onboard_reference

    f = RAW_LOG / "samples_0000.csv"
    assert main(["estimate", str(f), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["described_by"] == "the log's header" and res["steps"] > 300
    assert res["rejected"] == 0
    log = read_log(f)
    sun_I, mag_I = references(log)
    want_sun, want_mag, _ = onboard_reference(fc.load(RAW_LOG / "config.toml")).at(log.t)
    np.testing.assert_allclose(sun_I, np.reshape(want_sun, (-1, 3)), rtol=0, atol=1e-12)
    np.testing.assert_allclose(mag_I, np.reshape(want_mag, (-1, 3)), rtol=0, atol=1e-15)
