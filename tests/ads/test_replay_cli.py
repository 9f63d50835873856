"""``ads replay sensors`` refuses what it cannot trust: a raw log without the configuration it was
flown with, and truth quaternions that are not rotations; rows without truth are skipped."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from ads.cli import main

RAWLOG = Path(__file__).resolve().parents[1] / "data" / "pass_small" / "rawlog"


@pytest.fixture
def session_without_config(tmp_path):
    d = tmp_path / "20260101T000000Z"
    d.mkdir()
    for p in RAWLOG.iterdir():
        if p.name != "config.toml":
            shutil.copy(p, d / p.name)
    return d


@pytest.mark.parametrize("source", ["auto", "raw"])
def test_a_session_without_its_config_is_refused(capsys, session_without_config, source):
    rc = main(["replay", "sensors", str(session_without_config), "--source", source])
    cap = capsys.readouterr()
    assert rc == 2 and cap.out == ""
    err = cap.err.strip()
    assert len(err.splitlines()) == 1
    assert f"{session_without_config}: no config.toml" in err
    assert "--config FILE" in err and "--shipped-config" in err


def test_a_single_samples_file_without_a_config_beside_it_is_refused(capsys, tmp_path):
    f = tmp_path / "samples_0000.csv"
    shutil.copy(RAWLOG / "samples_0000.csv", f)
    assert main(["replay", "sensors", str(f)]) == 2
    assert "no config.toml" in capsys.readouterr().err


def test_the_config_given_in_so_many_words_is_used(capsys, session_without_config, tmp_path):
    # the session's own configuration, given with --config (less a key that has since moved)
    own = tmp_path / "flown.toml"
    own.write_text("".join(ln for ln in (RAWLOG / "config.toml").read_text().splitlines(True)
                           if not ln.startswith("sun_timeout_s")))
    assert main(["replay", "sensors", str(session_without_config), "--config", str(own),
                 "--json"]) == 0
    given = json.loads(capsys.readouterr().out)
    assert given["steps"] > 100 and sum(given["counters"]["rejected"].values()) == 0
    # the shipped example, asked for: used (on this pass it fits badly, which is why it is
    # never taken silently)
    assert main(["replay", "sensors", str(session_without_config), "--shipped-config",
                 "--json"]) == 0
    shipped = json.loads(capsys.readouterr().out)
    assert shipped["counters"] != given["counters"]


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory):
    p = tmp_path_factory.mktemp("rp") / "sim.csv"
    assert main(["simulate", "--scenario", "paper-1000s", "--duration", "120", "--seed", "3",
                 "--out", str(p), "--quiet"]) == 0
    return p


def _edit_truth(src: Path, dst: Path, edit) -> Path:
    lines = src.read_text().splitlines()
    head = next(i for i, ln in enumerate(lines) if not ln.startswith("#"))
    cols = lines[head].split(",")
    idx = [cols.index(c) for c in ("q_w", "q_x", "q_y", "q_z")]
    for k in range(head + 1, len(lines)):
        cells = lines[k].split(",")
        edit(k - head - 1, cells, idx)
        lines[k] = ",".join(cells)
    dst.write_text("\n".join(lines) + "\n")
    return dst


def test_zero_truth_is_refused_not_reported_as_perfect(capsys, tmp_path, sim_log):
    def zero(row, cells, idx):
        for i in idx:
            cells[i] = "0"

    bad = _edit_truth(sim_log, tmp_path / "zero.csv", zero)
    assert main(["replay", "sensors", str(bad), "--json"]) == 2
    cap = capsys.readouterr()
    assert "not a unit quaternion in" in cap.err and str(bad) in cap.err
    assert "0.000" not in cap.out


def test_a_nan_truth_row_is_skipped_not_turning_every_statistic_to_na(capsys, tmp_path, sim_log,
                                                                      caplog):
    assert main(["replay", "sensors", str(sim_log), "--json"]) == 0
    ref = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["replay"]

    def one_nan(row, cells, idx):
        if row == 700:
            cells[idx[1]] = "nan"

    bad = _edit_truth(sim_log, tmp_path / "nan.csv", one_nan)
    with caplog.at_level("WARNING", logger="replay"):
        assert main(["replay", "sensors", str(bad), "--json"]) == 0
    got = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["replay"]
    for k in ("sun_max_deg", "sun_rms_deg"):
        assert got[k] is not None and got[k] == pytest.approx(ref[k], rel=0.05), k
    assert got["sun_n"] + got["eclipse_n"] == ref["sun_n"] + ref["eclipse_n"] - 1
    assert any("1 of" in r.getMessage() and "truth rows without a finite quaternion skipped"
               in r.getMessage() for r in caplog.records)
