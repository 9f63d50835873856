"""Regenerate the dialect's Python with pymavlink's mavgen: ``python -m ads.telemetry.regenerate``.

The dialect XML (:file:`cubesat_ads.xml`) is the one source; its Python lives in
:file:`generated/cubesat_ads.py` and is committed, so the flight side never runs mavgen (nor writes
into site-packages) at run time. ``tests/ads/test_telemetry_dialect.py`` regenerates into a
temporary directory and compares byte for byte: nobody edits the generated file by hand.

``<include>common.xml</include>`` is resolved against the XML definitions that ship inside the
installed pymavlink (``pymavlink/dialects/v20``: common.xml, standard.xml, minimal.xml). The
generator and those definitions come together, so pyproject pins pymavlink to the version that
produced the committed file; upgrading pymavlink means regenerating and committing the result.

``--check`` regenerates into a temporary directory and exits 1 (with the first differing line)
if the committed file differs.

:func:`write_definitions` writes the same set of XML files (the dialect and the standard files it
includes) into one directory: what mavgen runs on here, and what ``ads dialect export`` gives
stock tools (``MDEF=DIR``, docs/telemetry.md).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
XML = HERE / "cubesat_ads.xml"
OUT = HERE / "generated" / "cubesat_ads.py"


def pymavlink_definitions() -> Path:
    """The directory of XML definitions inside the installed pymavlink (common.xml and the rest)."""
    import pymavlink

    return Path(pymavlink.__file__).resolve().parent / "dialects" / "v20"


def included(xml: Path = XML) -> list[str]:
    """The file names ``xml`` includes, directly or through the files it includes, in the order
    met (common.xml -> standard.xml -> minimal.xml today), each resolved in the installed
    pymavlink's definitions."""
    import xml.etree.ElementTree as ET

    defs = pymavlink_definitions()
    seen: list[str] = []
    todo = [xml]
    while todo:
        for inc in ET.parse(todo.pop(0)).getroot().iter("include"):
            name = (inc.text or "").strip()
            if name and name not in seen:
                seen.append(name)
                todo.append(defs / name)
    return seen


def write_definitions(directory: Path) -> list[Path]:
    """Copy the dialect XML and every file it includes (from the installed pymavlink) into
    ``directory`` (created if missing); returns the files written, the dialect first.

    The set is complete: mavgen, or pymavlink's on-the-fly generation, resolves every
    ``<include>`` in it without looking anywhere else.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    defs = pymavlink_definitions()
    written = [directory / XML.name]
    shutil.copyfile(XML, written[0])
    for name in included():
        written.append(directory / name)
        shutil.copyfile(defs / name, written[-1])
    return written


def generate(out_path: Path) -> None:
    """Run mavgen (Python, MAVLink 2) on the dialect and write the module to ``out_path``."""
    from pymavlink.generator import mavgen, mavparse

    with tempfile.TemporaryDirectory(prefix="ads_mavgen_") as tmp:
        tmp_p = Path(tmp)
        write_definitions(tmp_p)
        out_base = tmp_p / "out" / out_path.stem
        out_base.parent.mkdir()
        opts = mavgen.Opts(str(out_base), wire_protocol=mavparse.PROTOCOL_2_0, language="Python3",
                           validate=True)
        # mavgen prints its progress; keep the command quiet unless it fails.
        cwd = os.getcwd()
        try:
            os.chdir(tmp)  # paths in the generated header are then relative, hence reproducible
            ok = mavgen.mavgen(opts, [XML.name])
        finally:
            os.chdir(cwd)
        if ok is False:
            raise RuntimeError(f"mavgen failed on {XML}")
        produced = out_base.with_suffix(".py")
        out_path.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(produced, out_path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ads.telemetry.regenerate", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--check", action="store_true",
                        help="compare with the committed file instead of overwriting it")
    args = parser.parse_args(argv)
    if not args.check:
        generate(OUT)
        print(f"wrote {OUT}")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        fresh = Path(tmp) / OUT.name
        generate(fresh)
        a, b = OUT.read_bytes(), fresh.read_bytes()
    if a == b:
        print(f"{OUT} is up to date")
        return 0
    for i, (la, lb) in enumerate(zip(a.splitlines(), b.splitlines()), 1):
        if la != lb:
            print(f"{OUT}:{i}: differs from mavgen output:\n  committed: {la!r}\n  mavgen:    {lb!r}")
            break
    else:
        print(f"{OUT}: length differs from mavgen output")
    return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
