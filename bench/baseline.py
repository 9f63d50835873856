"""Run a benchmark script of another revision, for a side-by-side figure in the same session.

``run(rev, script, args)`` checks the revision out into a temporary git worktree (kept under
the system temp directory for later runs), runs ``bench/<script>`` there with that tree first on
``PYTHONPATH`` and this interpreter, and returns its standard output. The revision's own
compiled kernels compile into its own tree's caches.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def worktree(rev: str) -> Path:
    sha = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", rev], check=True,
                         capture_output=True, text=True).stdout.strip()
    path = Path(tempfile.gettempdir()) / f"cubesat-ads-baseline-{sha}"
    if not (path / "ads").is_dir():
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "-f", str(path), sha],
                       check=True, capture_output=True, text=True)
    return path


def run(rev: str, script: str, args: list[str], timeout_s: float = 3600.0) -> str:
    tree = worktree(rev)
    env = dict(os.environ, PYTHONPATH=str(tree))
    env.pop("NUMBA_CACHE_DIR", None)        # the old kernels cache beside their own sources
    res = subprocess.run([sys.executable, str(tree / "bench" / script), *args], cwd=str(tree),
                         env=env, capture_output=True, text=True, timeout=timeout_s)
    if res.returncode != 0:
        raise RuntimeError(f"baseline {rev} {script} failed:\n{res.stderr[-2000:]}")
    return res.stdout
