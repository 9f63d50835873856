"""The telemetry dialect for stock MAVLink tools (mavlogdump, mavloss, MAVProxy, mavgen).

  ads dialect export DIR

writes DIR/v1.0/: cubesat_ads.xml and the standard definitions it includes (common.xml,
standard.xml, minimal.xml, copied from the installed pymavlink, the version that generated the
project's own module). Then, with pymavlink's tools:

  MDEF=DIR MAVLINK20=1 mavlogdump.py --dialect cubesat_ads pass.tlog
  MDEF=DIR MAVLINK20=1 mavloss.py --dialect cubesat_ads pass.tlog
  MDEF=DIR MAVLINK20=1 mavproxy.py --dialect=cubesat_ads --master=udpin:127.0.0.1:14550

"v1.0" is the MAVLink XML format's folder name (pymavlink looks for $MDEF/v1.0/NAME.xml); the
messages are MAVLink 2 only (ids above 255), hence MAVLINK20=1. On first use pymavlink generates
the Python into its own package (pymavlink/dialects/v20/cubesat_ads.py) and imports that copy from
then on, so after a change of the dialect that copy must go: this command says so, and exits 1,
when the copy there differs from the project's dialect. See docs/telemetry.md.
"""

from __future__ import annotations

HELP = "write the telemetry dialect as a message-definition tree for stock MAVLink tools"


def add_arguments(parser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    p = sub.add_parser("export", help="write DIR/v1.0/cubesat_ads.xml and the files it includes",
                       description="Write the message-definition tree that MDEF=DIR points "
                                   "pymavlink's tools and MAVProxy to.")
    p.add_argument("directory", metavar="DIR", help="the tree's root (MDEF=DIR); created if missing")


def cached_module_differs(path) -> str | None:
    """Why the module pymavlink generated earlier at ``path`` does not decode as the project's
    dialect does (a message missing, extra, renamed or with another CRC extra), or None."""
    import types
    from pathlib import Path

    from ads.telemetry.generated import cubesat_ads as ours

    # Compiled from its text, not imported: no bytecode cache is read or written (a cached .pyc
    # of a same-size file rewritten within a second would be taken for it).
    mod = types.ModuleType("_pymavlink_cached_cubesat_ads")
    mod.__file__ = str(path)
    try:
        exec(compile(Path(path).read_text(encoding="utf-8"), str(path), "exec"), mod.__dict__)
        theirs = {i: (c.msgname, c.crc_extra) for i, c in mod.mavlink_map.items()}
    except Exception as exc:  # noqa: BLE001 - any failure to load it is a reason to replace it
        return f"cannot be loaded ({type(exc).__name__}: {exc})"
    mine = {i: (c.msgname, c.crc_extra) for i, c in ours.mavlink_map.items()}
    for i in sorted(set(mine) | set(theirs)):
        if mine.get(i) != theirs.get(i):
            return f"message {i}: {theirs.get(i)} there, {mine.get(i)} in the project's dialect"
    return None


def run(args) -> int:
    import os
    import sys
    from pathlib import Path

    from ads.telemetry import regenerate

    root = Path(args.directory)
    try:
        written = regenerate.write_definitions(root / "v1.0")
    except OSError as exc:
        print(f"ads dialect export: cannot write {root / 'v1.0'}: {exc.strerror or exc}",
              file=sys.stderr)
        return 2
    for f in written:
        print(f"wrote {f}")
    mdef = root.resolve()
    print(f"\nuse with:\n  MDEF={mdef} MAVLINK20=1 mavlogdump.py --dialect cubesat_ads PASS.tlog\n"
          f"  MDEF={mdef} MAVLINK20=1 mavproxy.py --dialect=cubesat_ads --master=LINK")
    defs = regenerate.pymavlink_definitions()
    cached = defs / "cubesat_ads.py"
    if cached.exists():
        why = cached_module_differs(cached)
        if why is not None:
            print(f"ads dialect export: pymavlink already holds a cubesat_ads module from another "
                  f"version of the dialect, which stock tools import instead of generating from "
                  f"{mdef}: delete {cached} ({why})", file=sys.stderr)
            return 1
    elif not os.access(defs, os.W_OK):
        print(f"ads dialect export: note: pymavlink generates the module into {defs} on first "
              f"use, and that directory is not writable by this user", file=sys.stderr)
    return 0
