"""The conventions live in the repository (docs/conventions.md), and the files follow them.

* nothing in the repository cites a design document that is not in it;
* every CSV kind the project writes reads with the one line docs/conventions.md gives,
  ``pandas.read_csv(path, comment="#")``, to its header's columns, numbers as numbers (and not
  with pandas' defaults: the ``#`` lines carry metadata other commands read);
* the columns docs/conventions.md lists are the ones the writers write.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]
CONVENTIONS = ROOT / "docs" / "conventions.md"
ADS = Path(sys.executable).parent / "ads"


def _repository_text_files() -> list[Path]:
    out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"],
                         cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    return [ROOT / p for p in out if Path(p).suffix in (".py", ".md", ".toml", ".xml", ".dbc", ".txt")]


def test_no_citation_of_a_design_document_outside_the_repository():
    this = Path(__file__).resolve()
    cited = [f"{p.relative_to(ROOT)}:{i}" for p in _repository_text_files() if p != this
             for i, line in enumerate(p.read_text(errors="replace").splitlines(), 1)
             if "DESIGN.md" in line]
    assert cited == []
    assert (ROOT / "README.md").read_text().count("docs/conventions.md") >= 1


def test_the_one_line_for_csv_is_in_the_conventions():
    assert 'pandas.read_csv(path, comment="#")' in CONVENTIONS.read_text()


def _doc_columns(section: str) -> list[str]:
    """Column names in the first table under the ``### section`` heading of conventions.md."""
    text = CONVENTIONS.read_text()
    body = text.split(f"### {section}", 1)[1].split("\n#", 1)[0]
    cols = []
    for row in re.findall(r"^\| `([^|]+)` \|", body, re.M):
        cols += [c.strip() for c in row.replace("`", "").split(",")]
    return cols


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("csv")
    subprocess.run([str(ADS), "simulate", "--scenario", "paper-1000s", "--duration", "30",
                    "--out", str(tmp / "log.csv")], check=True, capture_output=True, timeout=300)
    subprocess.run([str(ADS), "estimate", str(tmp / "log.csv"), "--filter", "hybrid",
                    "--out", str(tmp / "est.csv")], check=True, capture_output=True, timeout=300)
    return {"sensor log": tmp / "log.csv", "estimate": tmp / "est.csv",
            "raw log samples": ROOT / "tests" / "data" / "pass_small" / "rawlog" / "samples_0000.csv"}


@pytest.mark.parametrize("kind", ["sensor log", "estimate", "raw log samples"])
def test_every_csv_kind_reads_with_the_documented_line_and_not_without_it(written, kind):
    path = written[kind]
    lines = path.read_text().splitlines()
    assert lines[0].startswith("#"), "the metadata lines are what the convention is for"
    header = next(ln for ln in lines if ln and not ln.startswith("#")).split(",")
    df = pd.read_csv(path, comment="#")
    assert list(df.columns) == header and len(df) > 10
    assert pd.api.types.is_float_dtype(df["t"])
    with pytest.raises(pd.errors.ParserError):
        pd.read_csv(path)                         # what the one line is needed for


def test_the_documented_columns_are_the_written_ones(written):
    from ads.estimation import ESTIMATE_COLUMNS

    assert _doc_columns("The estimate output") == list(ESTIMATE_COLUMNS)
    est = pd.read_csv(written["estimate"], comment="#")
    assert list(est.columns) == list(ESTIMATE_COLUMNS)
    assert set(est["mode"]) <= {"init", "sun", "eclipse"}
    log = pd.read_csv(written["sensor log"], comment="#")
    documented = _doc_columns("The sensor log")
    assert documented[:10] == ["t", "gyro_x", "gyro_y", "gyro_z", "mag_x", "mag_y", "mag_z",
                               "sun_x", "sun_y", "sun_z"]
    assert set(log.columns) <= set(documented), set(log.columns) - set(documented)
