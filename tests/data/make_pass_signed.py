"""Fly the small signed test pass again and replace tests/data/pass_signed/pass.tlog.

    python tests/data/make_pass_signed.py     # = ads demo --duration 20 --speed 5 --key ..., then copied

The pass is the demo's with MAVLink 2 signing on, keyed by ``pass_signed/signing.key`` (test
data, not a secret); ``tests/ground/test_verify.py`` checks its signatures offline and those of
tampered copies. Its timestamps are those of the day it was flown, which is the point: stock
pymavlink refuses a signed stream that starts more than a minute before the checking machine's
clock.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
DEST = HERE / "pass_signed"


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "demo"
        subprocess.run([sys.executable, "-m", "ads", "demo", "--duration", "20", "--speed", "5",
                        "--out", str(out), "--key", str(DEST / "signing.key")], check=True)
        shutil.copy2(out / "pass.tlog", DEST / "pass.tlog")
    print(f"wrote {DEST / 'pass.tlog'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
