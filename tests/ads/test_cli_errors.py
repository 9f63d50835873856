"""One-line errors, not tracebacks, for outputs of ``ads ground`` that cannot be written."""

from __future__ import annotations

import subprocess
import sys

import pytest

from .test_flight_link import _free_udp_port




@pytest.mark.parametrize("args,needle", [
    (["--tlog", "/proc/x.tlog"], "ads ground: --tlog /proc/x.tlog: No such file or directory"),
    (["--rrd", "/proc/x.rrd"], "ads ground: --rrd /proc/x.rrd: "),
])
def test_ads_ground_output_that_cannot_be_written_is_one_line_exit_2(tmp_path, args, needle):
    r = subprocess.run([sys.executable, "-m", "ads", "ground", "--link",
                        f"udpin:127.0.0.1:{_free_udp_port()}", "--duration", "30", *args],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("ads ground:")]
    assert len(lines) == 1 and lines[0].startswith(needle), r.stderr
    assert "/proc/x" in lines[0]
