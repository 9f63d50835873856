"""``ads estimate``: runs over logs in the CSV contract, statistics, estimate CSV, bad input."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from ads.cli import main


@pytest.fixture(scope="module")
def log_path(tmp_path_factory):
    p = tmp_path_factory.mktemp("est") / "log.csv"
    assert main(["simulate", "--scenario", "paper-1000s", "--tau", "5e-7", "--seed", "2",
                 "--duration", "400", "--out", str(p), "--quiet"]) == 0
    return p


def run_json(capsys, *args):
    assert main(["estimate", *map(str, args), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def rewrite(src, dst, edit):
    """Copy a log, letting ``edit(header, rows)`` change the parsed lines (comments kept)."""
    lines = src.read_text().splitlines()
    comments = [ln for ln in lines if ln.startswith("#")]
    data = [ln for ln in lines if not ln.startswith("#")]
    header, rows = data[0].split(","), [ln.split(",") for ln in data[1:]]
    header, rows = edit(header, rows)
    dst.write_text("\n".join(comments + [",".join(header)] + [",".join(r) for r in rows]) + "\n")
    return len(comments) + 1   # line number of the header


@pytest.mark.parametrize("name", ["conventional", "bias-aided", "dynamics", "hybrid"])
def test_json_statistics_for_every_filter(capsys, log_path, name):
    res = run_json(capsys, log_path, "--filter", name)
    for k in ("max_deg", "rms_deg", "max_deg_sun_invalid", "rms_deg_sun_invalid", "rejected", "steps"):
        assert k in res
    assert res["steps"] == 3999
    assert 0 < res["rms_deg"] <= res["max_deg"] < 10
    assert res["rms_deg_sun_invalid"] <= res["max_deg_sun_invalid"]
    assert isinstance(res["rejected"], int)


def test_estimate_csv_has_the_design_columns(capsys, tmp_path, log_path):
    out = tmp_path / "est.csv"
    assert main(["estimate", str(log_path), "--filter", "hybrid", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "sun invalid" in text and "wrote" in text
    rows = list(csv.reader(ln for ln in out.read_text().splitlines() if not ln.startswith("#")))
    assert rows[0] == ["t", "q_w", "q_x", "q_y", "q_z", "w_x", "w_y", "w_z", "bias_x", "bias_y",
                       "bias_z", "dw_x", "dw_y", "dw_z", "sigma_att_x", "sigma_att_y",
                       "sigma_att_z", "mode", "nis", "rejected", "noise_sun", "noise_mag",
                       "noise_gyro", "qdy_scale", "rrw_scale"]
    body = rows[1:]
    assert len(body) == 4000
    modes = {r[17] for r in body}
    assert modes == {"sun", "eclipse"}
    for r in body:
        q = np.array(r[1:5], float)
        assert abs(np.linalg.norm(q) - 1) < 1e-9
        # dw_* is filled exactly in the 9-state (eclipse) mode of the hybrid
        assert (r[11] == "") == (r[17] == "sun")


def test_without_reference_columns_the_onboard_models_are_used(capsys, tmp_path, log_path):
    ref = run_json(capsys, log_path, "--filter", "conventional")
    bare = tmp_path / "bare.csv"

    def drop_refs(header, rows):
        keep = [i for i, c in enumerate(header) if not c.startswith(("sun_ref", "mag_ref"))]
        return [header[i] for i in keep], [[r[i] for i in keep] for r in rows]

    rewrite(log_path, bare, drop_refs)
    res = run_json(capsys, bare, "--filter", "conventional")
    assert res["max_deg"] == pytest.approx(ref["max_deg"], abs=0.05)
    # no '# epoch' line and no --epoch: a clear error
    noepoch = tmp_path / "noepoch.csv"
    noepoch.write_text("\n".join(ln for ln in bare.read_text().splitlines()
                                 if not ln.startswith("# epoch")) + "\n")
    assert main(["estimate", str(noepoch)]) == 2
    assert "--epoch" in capsys.readouterr().err
    res2 = run_json(capsys, noepoch, "--filter", "conventional", "--epoch", "2025-03-20T12:00:00Z")
    assert res2["max_deg"] == pytest.approx(res["max_deg"], abs=1e-9)


def test_nan_measurements_are_skipped_and_counted(capsys, tmp_path, log_path):
    bad = tmp_path / "nan.csv"

    def poison(header, rows):
        gy, mx = header.index("gyro_y"), header.index("mag_x")
        for r in rows[1000:1005]:
            r[gy] = "nan"
        n = 0
        for r in rows[1200:]:
            if r[mx] != "" and n < 3:
                r[mx] = "nan"
                n += 1
        return header, rows

    rewrite(log_path, bad, poison)
    res = run_json(capsys, bad, "--filter", "hybrid")
    assert res["invalid"]["gyro"] == 5
    assert res["invalid"]["mag"] == 3
    assert res["steps"] == 3999 - 5
    assert res["max_deg"] < 10


def one_line_error(capsys, path):
    """Exit 2, one line on stderr, nothing on stdout."""
    assert main(["estimate", str(path)]) == 2
    cap = capsys.readouterr()
    out = cap.err.strip()
    assert len(out.splitlines()) == 1 and cap.out == "", (cap.out, cap.err)
    return out


def test_missing_column_names_the_header_line(capsys, tmp_path, log_path):
    bad = tmp_path / "missing.csv"

    def drop(header, rows):
        i = header.index("mag_y")
        return header[:i] + header[i + 1:], [r[:i] + r[i + 1:] for r in rows]

    hline = rewrite(log_path, bad, drop)
    out = one_line_error(capsys, bad)
    assert f"{bad}:{hline}" in out and "mag_y" in out


def test_non_numeric_cell_names_its_line(capsys, tmp_path, log_path):
    bad = tmp_path / "text.csv"

    def poke(header, rows):
        rows[41][header.index("gyro_z")] = "abc"
        return header, rows

    hline = rewrite(log_path, bad, poke)
    out = one_line_error(capsys, bad)
    assert f"{bad}:{hline + 42}" in out and "gyro_z" in out and "abc" in out


def test_time_going_backwards_names_its_line(capsys, tmp_path, log_path):
    bad = tmp_path / "back.csv"

    def swap(header, rows):
        rows[100][0] = "5.0"
        return header, rows

    hline = rewrite(log_path, bad, swap)
    out = one_line_error(capsys, bad)
    assert f"{bad}:{hline + 101}" in out and "backwards" in out


def test_console_script_runs_in_a_fresh_process(log_path):
    p = subprocess.run([sys.executable, "-m", "ads", "estimate", str(log_path), "--filter",
                        "dynamics", "--q-dy", "1e-6", "--json"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)
    assert res["q_dy"] == 1e-6 and res["filter"] == "dynamics"


def test_help_states_q_dy_units(capsys):
    with pytest.raises(SystemExit):
        main(["estimate", "--help"])
    out = capsys.readouterr().out
    assert "rad^2/s^3" in out and "PSD" in out


def test_sun_invalid_rows_from_the_sun_gap_without_an_eclipse_column(capsys, tmp_path, log_path):
    with_col = run_json(capsys, log_path, "--filter", "conventional")
    bare = tmp_path / "noecl.csv"

    def drop(header, rows):
        i = header.index("eclipse")
        return header[:i] + header[i + 1:], [r[:i] + r[i + 1:] for r in rows]

    rewrite(log_path, bare, drop)
    res = run_json(capsys, bare, "--filter", "conventional")
    # the sun is lost at 300 s: rows more than 2 s after the last sun sample are the same set
    # less the first ~2 s after the loss, so the statistics agree closely
    assert res["max_deg"] == with_col["max_deg"]
    assert res["max_deg_sun_invalid"] == pytest.approx(with_col["max_deg_sun_invalid"], abs=0.05)


def test_without_truth_columns_no_statistics(capsys, tmp_path, log_path):
    bare = tmp_path / "notruth.csv"

    def drop(header, rows):
        keep = [i for i, c in enumerate(header) if c not in ("q_w", "q_x", "q_y", "q_z")]
        return [header[i] for i in keep], [[r[i] for i in keep] for r in rows]

    rewrite(log_path, bare, drop)
    res = run_json(capsys, bare, "--filter", "hybrid")
    assert res["max_deg"] is None and res["rms_deg_sun_invalid"] is None
    assert res["steps"] == 3999
    assert main(["estimate", str(bare)]) == 0
    assert "no truth columns" in capsys.readouterr().out


def test_consider_mag_bias_flag(capsys, tmp_path, log_path):
    """On by default (the consistent filter); --no-consider-mag-bias folds the bias into R."""
    sig = {}
    for flag, want in (([], True), (["--no-consider-mag-bias"], False), (["--consider-mag-bias"], True)):
        out = tmp_path / f"est_{want}_{len(flag)}.csv"
        res = run_json(capsys, log_path, "--filter", "conventional", "--out", out, *flag)
        assert res["consider_mag_bias"] is want
        assert f"# consider_mag_bias: {want}" in out.read_text()
        rows = [ln.split(",") for ln in out.read_text().splitlines()[1:] if not ln.startswith(("#", "t,"))]
        sig[want] = np.median([float(r[14]) for r in rows if r[14]])
    # the consider block adds the bias's share of the attitude uncertainty (200 nT on ~25 uT)
    assert sig[True] > 2.0 * sig[False], sig


def test_all_zero_truth_quaternions_are_refused_not_reported_perfect(capsys, tmp_path, log_path):
    bad = tmp_path / "zero_truth.csv"

    def zero(header, rows):
        cols = [header.index(c) for c in ("q_w", "q_x", "q_y", "q_z")]
        for r in rows:
            for i in cols:
                r[i] = "0"
        return header, rows

    rewrite(log_path, bad, zero)
    out = one_line_error(capsys, bad)
    assert f"{bad}: truth quaternion q_w, q_x, q_y, q_z not a unit quaternion in 4000 of 4000 " \
           f"rows (first: row 1, norm 0)" in out
    assert "0.000" not in out


def test_a_scaled_truth_row_is_refused_with_its_count(capsys, tmp_path, log_path):
    bad = tmp_path / "scaled_truth.csv"

    def scale(header, rows):
        i = header.index("q_w")
        for r in rows[100:103]:
            r[i] = repr(2.0 * float(r[i]) + 0.5)
        return header, rows

    rewrite(log_path, bad, scale)
    out = one_line_error(capsys, bad)
    assert "in 3 of 4000 rows (first: row 101" in out


def test_one_nan_truth_row_is_skipped_and_counted_not_every_statistic_na(capsys, tmp_path,
                                                                         log_path):
    ref = run_json(capsys, log_path, "--filter", "hybrid")
    bad = tmp_path / "nan_truth.csv"

    def blank(header, rows):
        i = header.index("q_x")
        rows[2000][i] = "nan"
        rows[2500][i] = ""
        return header, rows

    rewrite(log_path, bad, blank)
    res = run_json(capsys, bad, "--filter", "hybrid")
    assert res["truth_rows_skipped"] == 2 and ref["truth_rows_skipped"] == 0
    for k in ("max_deg", "rms_deg", "max_deg_sun_invalid", "rms_deg_sun_invalid"):
        assert res[k] is not None and res[k] == pytest.approx(ref[k], rel=0.05, abs=1e-3), k
    assert main(["estimate", str(bad), "--filter", "hybrid"]) == 0
    text = capsys.readouterr().out
    assert "n/a" not in text and "2 rows without a finite truth quaternion skipped" in text
