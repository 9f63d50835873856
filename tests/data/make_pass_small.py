"""Fly the small test pass again and replace tests/data/pass_small/ (see README.md beside this).

    python tests/data/make_pass_small.py

The replay tests compare the committed raw log re-run by the current code with the committed
onboard estimates; a change of the filter or the flight loop's sample handling makes them
differ (that is the point: a change in behaviour shows). When the change is intended, fly the
pass again with this script and commit the new files.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
DEST = HERE / "pass_small"
ROOT = HERE.parent.parent
# The code that turns the logged samples into estimates (fingerprinted in code.sha256, so the
# replay test can tell "the replay is wrong" from "the pass predates a change of this code").
ESTIMATION_PATH = ("ads/filters/*.py", "ads/flight/loop.py", "ads/flight/app.py",
                   "ads/flight/config.py", "ads/flight/flight.toml", "ads/models/*.py",
                   "ads/config.py", "ads/rotations.py", "ads/telemetry/codec.py",
                   "ground/view.py", "ground/app.py", "ground/decode.py")


def fingerprint() -> dict:
    files = sorted({p for pat in ESTIMATION_PATH for p in ROOT.glob(pat)})
    return {str(p.relative_to(ROOT)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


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
        (DEST / "code.sha256").write_text(json.dumps(fingerprint(), indent=1) + "\n")
    print(f"wrote {DEST}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
