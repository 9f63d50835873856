"""Raw log: every stream readable, rotation by size, and a kill -9 loses at most ~1 s."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import can
import numpy as np
import pytest

from ads.flight.rawlog import RawLog
from ads.samples import Sample, SensorKind
from ads.sensorlog import read_log


def _msg(i: int, t: float) -> can.Message:
    return can.Message(arbitration_id=0x100 + (i % 2), data=bytes([i % 256] * 8), timestamp=t,
                       is_extended_id=False)


@pytest.mark.parametrize("fmt", ["asc", "blf"])
def test_streams_read_back_and_rotate(tmp_path, fmt):
    log = RawLog(tmp_path, "[mission]\nepoch_utc = \"x\"\n", rotate_bytes=8192, can_format=fmt)
    for i in range(2000):
        log.can_frame(_msg(i, 1000.0 + i * 0.01))
        log.serial_bytes(bytes([i % 256]) * 5)
        log.sample(Sample(SensorKind.GYRO, i * 0.05, np.array([1e-3, -2e-3, 3e-3]), True, 0, i))
        if i % 2 == 0:
            log.sample(Sample(SensorKind.SUN, i * 0.05, np.full(3, np.nan), False, 2, i // 2))
    log.close()
    s = log.session
    assert (s / "config.toml").read_text().startswith("[mission]")
    cans = log.files_of("can")
    assert len(cans) > 2 and all(p.suffix == "." + fmt for p in cans)
    frames = [m for p in cans for m in can.LogReader(str(p))]
    assert len(frames) == 2000
    assert [m.data[0] for m in frames] == [i % 256 for i in range(2000)]
    serial = b"".join(p.read_bytes() for p in log.files_of("serial"))
    assert serial == b"".join(bytes([i % 256]) * 5 for i in range(2000))
    csvs = log.files_of("samples")
    assert len(csvs) > 2 and all(p.stat().st_size < 8192 + 200 for p in csvs)
    rows = 0
    for p in csvs:   # each rotated file is a complete sensor log in the CSV contract
        sl = read_log(p)
        rows += len(sl)
        g = sl.gyro_B[~np.isnan(sl.gyro_B[:, 0])]
        np.testing.assert_array_equal(g[0], [1e-3, -2e-3, 3e-3])
    assert rows == 3000
    assert log.errors == 0 and log.files == len(cans) + len(log.files_of("serial")) + len(csvs)


def test_write_errors_are_counted_not_raised(tmp_path):
    log = RawLog(tmp_path, "", rotate_bytes=4096)
    log.sample(Sample(SensorKind.GYRO, 0.0, np.zeros(3), True, 0, 0))
    log.samples.f.close()   # as if the disk went away under the file
    log.sample(Sample(SensorKind.GYRO, 0.05, np.zeros(3), True, 0, 1))   # lost, counted
    log.sample(Sample(SensorKind.GYRO, 0.10, np.zeros(3), True, 0, 2))   # goes on, next file
    log.close()
    assert log.errors == 1
    assert [len(read_log(p)) for p in log.files_of("samples")] == [1, 1]


CHILD = textwrap.dedent("""
    import sys, time
    import can, numpy as np
    from ads.flight.rawlog import RawLog
    from ads.samples import Sample, SensorKind
    log = RawLog(sys.argv[1], "", flush_interval_s=0.5, can_format=sys.argv[2])
    print(log.session, flush=True)
    i = 0
    while True:
        t = time.time()              # UNIX time, as python-can stamps received frames
        log.can_frame(can.Message(arbitration_id=0x100, data=bytes(8), timestamp=t))
        log.sample(Sample(SensorKind.GYRO, t, np.zeros(3), True, 0, i))
        log.serial_bytes(b"x" * 10)
        log.tick(t)
        print(repr(t), flush=True)   # handed to the log (what a kill may lose from here on)
        i += 1
        time.sleep(0.005)
""")


@pytest.mark.parametrize("fmt", ["asc", "blf"])
def test_kill_9_loses_at_most_a_second(tmp_path, fmt):
    """A writer killed with SIGKILL loses at most what it was handed since its last flush:
    under half a second (flush_interval_s) of its own sample times. Measured against the last
    sample the writer says it handed to the log, not against the wall clock of this process,
    so a machine busy enough to starve the writer does not count as loss."""
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(tmp_path), fmt],
                             stdout=subprocess.PIPE, text=True)
    session = child.stdout.readline().strip()
    time.sleep(2.7)
    t_kill = time.time()
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    handed = [float(x) for x in child.stdout.read().split()]
    from pathlib import Path

    assert handed, "the writer never ran"
    t_handed = handed[-1]
    assert t_handed <= t_kill
    s = Path(session)
    sl = read_log(s / "samples_0000.csv")
    assert 0.0 <= t_handed - sl.t[-1] < 0.6, f"CSV lost {t_handed - sl.t[-1]:.2f} s"
    # python-can's readers, as a CAN tool reads the file: absolute UNIX times (ASC from its
    # header's date, BLF from its file header, which a killed writer never finished before)
    kw = {"relative_timestamp": False} if fmt == "asc" else {}
    frames = list(can.LogReader(str(s / f"can_0000.{fmt}"), **kw))
    assert frames, "no CAN frame survived"
    assert abs(frames[0].timestamp - sl.t[0]) < 2e-3, (fmt, frames[0].timestamp, sl.t[0])
    assert 0.0 <= t_handed - frames[-1].timestamp < 0.6, \
        f"{fmt} lost {t_handed - frames[-1].timestamp:.2f} s"
    assert abs(frames[-1].timestamp - t_kill) < 60.0      # absolute time, not from zero
    # the serial bytes too, up to a flush (10 bytes a sample, at most 0.6 s at 200 Hz behind)
    assert (s / "serial_0000.bin").stat().st_size >= 10 * max(len(sl) - 120, 1)


@pytest.mark.parametrize("ms", [5, 86, 123])
def test_asc_frames_keep_their_absolute_time_whatever_the_milliseconds(tmp_path, ms):
    """python-can 4.6.1's ASCWriter writes the header's milliseconds unpadded (86 ms as ".86"),
    which its own reader takes for 860 ms; the raw log writes three digits, so a frame at
    hh:mm:ss.086 reads back at .086 (the stock writer: 0.774 s late)."""
    import datetime as dt

    t = dt.datetime(2026, 12, 18, 14, 0, 24, ms * 1000, tzinfo=dt.timezone.utc).timestamp()
    log = RawLog(tmp_path, "", can_format="asc", csv=False)
    for k in range(3):
        log.can_frame(can.Message(arbitration_id=0x100, data=bytes(8), timestamp=t + 0.01 * k))
    log.close()
    (path,) = log.files_of("can")
    frames = list(can.LogReader(str(path), relative_timestamp=False))
    assert [round(f.timestamp - t, 6) for f in frames] == [0.0, 0.01, 0.02]
