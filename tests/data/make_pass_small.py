"""Fly the small test pass again and replace tests/data/pass_small/ (see README.md beside this).

    python tests/data/make_pass_small.py

The replay tests compare the committed raw log re-run by the current code with the committed
onboard estimates; a change of the filter or the flight loop's sample handling makes them
differ (that is the point: a change in behaviour shows). When the change is intended, fly the
pass again with this script and commit the new files.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
DEST = HERE / "pass_small"


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "demo"
        subprocess.run([sys.executable, "-m", "ads", "demo", "--duration", "20", "--speed", "5",
                        "--out", str(out)], check=True)
        from replay.readers import rrd_entities

        session = sorted((out / "rawlog").glob("*"))[-1]
        if DEST.exists():
            shutil.rmtree(DEST)
        DEST.mkdir(parents=True)
        shutil.copy2(out / "pass.tlog", DEST / "pass.tlog")
        (DEST / "rawlog").mkdir()
        for f in sorted(session.iterdir()):
            shutil.copy2(f, DEST / "rawlog" / f.name)
        live = rrd_entities(out / "pass.rrd")
        (DEST / "live_entities.json").write_text(
            json.dumps({k: sorted(v) for k, v in sorted(live.items())}, indent=1) + "\n")
    print(f"wrote {DEST}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
