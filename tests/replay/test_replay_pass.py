"""Replay of the committed small pass (tests/data/pass_small, made by ``ads demo``; see its README).

The pass: 20 s of the ``pass`` scenario flown by ``ads demo --duration 20 --speed 5``: ads sim ->
slcan/serial ptys -> ads fly -> UDP loopback -> ads ground. Committed: the ground's ``pass.tlog``,
the flight loop's raw-log session (``rawlog/``: config.toml, CAN frames, serial bytes, processed
samples) and the entity list of the live ground recording (``live_entities.json``, from the live
``pass.rrd`` by :func:`replay.readers.rrd_entities`).
"""

from __future__ import annotations

import hashlib
import json
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from ads.cli import main as ads_main
from replay import readers
from replay.player import replay_tlog
from replay.session import replay_sensors

DATA = Path(__file__).resolve().parent.parent / "data" / "pass_small"
TLOG = DATA / "pass.tlog"
RAWLOG = DATA / "rawlog"


def _live_recording(tmp_path) -> Path:
    """The committed pass received live by ``ads ground`` (its packets sent over UDP loopback,
    as the flight loop sent them) and recorded to an .rrd by today's ground code."""
    from ground.receiver import packets_from_tlog
    from replay.procs import Child, ads_argv, free_udp_port

    port = free_udp_port()
    rrd = tmp_path / "live.rrd"
    ground = Child("ground", ads_argv("ground", "--link", f"udpin:127.0.0.1:{port}", "--rrd",
                                      str(rrd), "--duration", "60"), tmp_path / "ground.log").start()
    try:
        deadline = time.monotonic() + 30
        while "listening" not in ground.text():
            assert ground.running and time.monotonic() < deadline, ground.text()
            time.sleep(0.05)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            for k, p in enumerate(packets_from_tlog(TLOG)):
                sock.sendto(p.raw, ("127.0.0.1", port))
                if k % 20 == 19:
                    time.sleep(0.002)        # about the pass's own burst size; no socket overflow
        time.sleep(0.5)
    finally:
        ground.stop()
    assert "0 lost by sequence" in ground.text(), ground.text()
    return rrd


def test_tlog_replay_has_the_live_recordings_entities(tmp_path):
    live_rrd = _live_recording(tmp_path)
    r = replay_tlog(TLOG, rrd=tmp_path / "replay.rrd")
    assert r.packets > 1000 and r.lost == 0
    live = readers.rrd_entities(live_rrd)
    again = readers.rrd_entities(tmp_path / "replay.rrd")
    assert sorted(again) == sorted(live)
    for path, comps in live.items():
        assert again[path] == comps, path
    # the attitude itself is there, not only the static scene
    assert "Transform3D:quaternion" in again["/world/sat"]
    # and these are the entities the ground recorded live when the pass was flown, unless the
    # ground's view has changed since (then the live list here is the reference)
    flown = json.loads((DATA / "live_entities.json").read_text())
    assert set(flown) <= set(live) or _code_changed(), sorted(set(flown) - set(live))


def _code_changed() -> list[str]:
    """The files of the estimation path whose content differs from when the pass was flown
    (``code.sha256``, written by ``tests/data/make_pass_small.py``)."""
    root = Path(__file__).resolve().parents[2]
    made = json.loads((DATA / "code.sha256").read_text())
    now = {p: hashlib.sha256((root / p).read_bytes()).hexdigest() if (root / p).exists() else ""
           for p in made}
    return sorted(p for p in made if made[p] != now[p])


def test_reestimate_with_onboard_settings_matches_onboard_estimates():
    res = replay_sensors(RAWLOG, tlog=TLOG, plot=False, rrd=False)
    onboard = readers.tlog_estimates(TLOG)
    v = res.vs_onboard
    assert len(onboard) > 150
    assert v["matched"] == len(onboard)            # every onboard estimate has its replay step
    # float32 on the wire is ~1e-7 rad. A larger difference means the filter or the flight
    # loop's sample handling differs from the code that flew the pass: a change indicator. It
    # fails (never xfails), naming the changed files, so a change of filter output cannot land
    # unseen; fly the pass again with tests/data/make_pass_small.py and commit it with the change.
    if v["max_rad"] >= 1e-6 and _code_changed():
        pytest.fail(f"replay differs from the committed onboard estimates by {v['max_rad']:.2g} "
                     f"rad after changes to {_code_changed()}: fly the pass again with "
                     f"tests/data/make_pass_small.py")
    assert v["max_rad"] < 1e-6, v
    assert res.run.filter == "hybrid"
    assert res.run.q_dy == pytest.approx(2.8e-8)   # the session's own config.toml


def test_another_q_dy_gives_other_estimates():
    """The comparison can fail: with another Q_dy the re-run leaves the onboard estimates."""
    res = replay_sensors(RAWLOG, q_dy=2.8e-4, filter_name="dynamics", tlog=TLOG, plot=False,
                         rrd=False)
    assert res.run.q_dy == pytest.approx(2.8e-4)
    assert res.vs_onboard["max_rad"] > 1e-4


def test_raw_captures_decode_to_what_the_filter_consumed():
    """The CAN log and serial capture, decoded again by the drivers, contain every sample the
    flight loop processed, bit for bit; the re-run takes exactly those (not the ones that came
    too late or that the drivers refused in flight)."""
    from ads.flight.app import sensor_layout
    from replay.reestimate import flight_config, load_samples

    processed = readers.read_samples_csv(readers.open_raw_log(RAWLOG).samples)
    src = readers.open_raw_log(RAWLOG, "raw")
    assert src.kind == readers.KIND_RAW and src.can and src.serial
    decoded, health = load_samples(src, sensor_layout(flight_config(src.config)))

    def key(s):
        return (s.kind, s.sensor_id, s.t_s, s.valid, tuple(np.nan_to_num(s.value, nan=9.0)))

    missing = {key(s) for s in processed} - {key(s) for s in decoded}
    assert not missing
    assert health["can"]["bus"]["frames_in"] > 0 and health["serial"]["bus"]["bytes_in"] > 0
    # what load_samples gives is exactly what the loop processed, in its order
    assert [key(s) for s in decoded] == [key(s) for s in processed]
    assert health["selection"]["missing"] == 0
    # re-estimated from the decoded captures: every onboard estimate, to float32 rounding
    res = replay_sensors(RAWLOG, source="raw", tlog=TLOG, plot=False, rrd=False)
    assert res.vs_onboard["matched"] == len(readers.tlog_estimates(TLOG))
    assert res.vs_onboard["max_rad"] < 1e-6


def test_cli_sensors_writes_csv_rrd_png(tmp_path, capsys):
    rc = ads_main(["replay", "sensors", str(RAWLOG), "--tlog", str(TLOG), "--q-dy", "1e-6",
                   "--out", str(tmp_path), "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["q_dy"] == 1e-6 and out["vs_onboard"]["matched"] > 150
    from ads.estimation import ESTIMATE_COLUMNS

    lines = [ln for ln in (tmp_path / "estimates.csv").read_text().splitlines()
             if not ln.startswith("#")]
    assert lines[0].split(",") == list(ESTIMATE_COLUMNS)
    assert len(lines) - 1 == out["steps"]
    assert (tmp_path / "errors.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    ents = readers.rrd_entities(tmp_path / "replay.rrd")
    assert {"/replay/q", "/onboard/q", "/replay/diff_onboard_rad"} <= set(ents)


def test_cli_tlog_form_without_the_word(tmp_path, capsys):
    rc = ads_main(["replay", str(TLOG), "--rrd", str(tmp_path / "r.rrd"), "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["packets"] > 1000 and (tmp_path / "r.rrd").stat().st_size > 0


def test_cli_missing_log_is_a_clear_error(tmp_path, capsys):
    rc = ads_main(["replay", "sensors", str(tmp_path / "nope")])
    assert rc == 2
    assert "no such file or directory" in capsys.readouterr().err


def test_samples_csv_bad_row_names_file_and_line(tmp_path):
    text = (RAWLOG / "samples_0000.csv").read_text().splitlines()
    data = [i for i, ln in enumerate(text) if ln and not ln.startswith("#")]
    bad = data[5]
    cells = text[bad].split(",")
    cells[0] = "abc"
    text[bad] = ",".join(cells)
    p = tmp_path / "samples_0000.csv"
    p.write_text("\n".join(text) + "\n")
    with pytest.raises(readers.RawLogError, match=rf"samples_0000.csv:{bad + 1}:"):
        readers.read_samples_csv([p])


def test_contract_csv_rerun_is_ads_estimate(tmp_path, capsys):
    """A sensor-log CSV is re-run exactly as ``ads estimate`` runs it (same rows, same file)."""
    log = tmp_path / "sim.csv"
    assert ads_main(["simulate", "--scenario", "paper-1000s", "--duration", "120", "--seed", "3",
                     "--out", str(log), "--quiet"]) == 0
    assert ads_main(["estimate", str(log), "--filter", "dynamics", "--q-dy", "1e-7",
                     "--out", str(tmp_path / "est.csv")]) == 0
    assert ads_main(["replay", "sensors", str(log), "--filter", "dynamics", "--q-dy", "1e-7",
                     "--out", str(tmp_path / "r"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["replay"]["sun_rms_deg"] is not None      # the CSV's own truth columns

    def rows(p):
        return [ln for ln in Path(p).read_text().splitlines() if not ln.startswith("#")]

    assert rows(tmp_path / "est.csv") == rows(tmp_path / "r" / "estimates.csv")
