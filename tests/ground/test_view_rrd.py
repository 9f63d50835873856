"""The Rerun view end to end: real UDP loopback, real pymavlink parsing, the .rrd read back with
Rerun's own reader (rerun.chunk.RrdReader), entity paths and sample counts asserted."""

from __future__ import annotations

from collections import Counter, defaultdict

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from ads.rotations import to_xyzw
from ground.app import Pipeline
from ground.export import PassExporter
from ground.linkstats import LinkStats
from ground.receiver import Receiver, packets_from_tlog
from ground.recorder import TlogWriter
from ground.synth import HEADS, synth_stream
from ground.view import TelemetryView

from .conftest import UdpSender, free_udp_port, run_receiver

DURATION_S = 12.0          # 120 estimate steps, 12 status rounds; eclipse from 4 s to 8 s
N_EST = 120
N_STATUS = 12
N_SUNLIT = 80              # steps with a valid sun vector (not 4 s <= t < 8 s)


def read_rrd(path):
    """{entity: rows} of temporal data, {entity: set(timelines)}, {entity: [record batches]}."""
    rows, timelines, batches = Counter(), defaultdict(set), defaultdict(list)
    for ch in RrdReader(str(path)).stream():
        if ch.is_static:
            continue
        rows[ch.entity_path] += ch.num_rows
        timelines[ch.entity_path] |= set(ch.timeline_names)
        batches[ch.entity_path].append(ch.to_record_batch())
    return rows, timelines, batches


def corrupt(data: bytes) -> bytes:
    b = bytearray(data)
    b[12] ^= 0xFF          # a payload byte: the CRC no longer matches
    return bytes(b)


def unknown_frame(data: bytes) -> bytes:
    b = bytearray(data)
    b[7], b[8], b[9] = 0x97, 0xB7, 0x00     # message id 46999: not in the dialect
    return bytes(b)


@pytest.fixture(scope="module")
def live_pass(tmp_path_factory):
    """Receive a known synthetic pass over UDP loopback into .tlog + .rrd + export."""
    tmp = tmp_path_factory.mktemp("live")
    port = free_udp_port()
    packets = list(synth_stream(DURATION_S, seed=3))
    datagrams = [p.data for p in packets]
    first_est = next(p for p in packets if p.name == "ADS_ESTIMATE")
    # Bad traffic among the good: a corrupted estimate, an unknown message, junk bytes.
    datagrams.insert(50, corrupt(first_est.data))
    datagrams.insert(60, unknown_frame(datagrams[59]))
    datagrams.insert(70, b"not mavlink at all")
    rec = rr.RecordingStream("cubesat-ads-test")
    rrd = tmp / "pass.rrd"
    rec.save(str(rrd))
    receiver = Receiver(f"udpin:127.0.0.1:{port}")
    exporter = PassExporter()
    pipe = Pipeline(recorder=TlogWriter(tmp / "pass.tlog"), view=TelemetryView(rec),
                    exporter=exporter, stats=LinkStats())
    sender = UdpSender(port, datagrams, rate_hz=3000.0)
    sender.start()
    run_receiver(receiver, pipe, until=lambda: pipe.stats.received >= len(packets))
    sender.join()
    pipe.close()
    receiver.close()
    rec.flush()
    rec.disconnect()
    exporter.write(tmp / "pass.csv")
    return {"tmp": tmp, "rrd": rrd, "packets": packets, "pipe": pipe, "sent": sender.sent,
            "first_est": first_est}


def test_entity_paths_and_sample_counts(live_pass):
    rows, timelines, _ = read_rrd(live_pass["rrd"])
    per_step = ["/world/sat", "/attitude/q", "/attitude/euler_deg", "/rates/omega_dps",
                "/gyro_bias/bias_dps", "/gyro_bias/sigma3_dps", "/domega_dy/domega_dps",
                "/domega_dy/sigma3_dps", "/sigma3/att_deg", "/nis/value", "/nis/chi2_lower",
                "/nis/chi2_upper",
                # ADS_VECTORS, one per step: the field always (HIGHRES_IMU then no longer draws
                # it), the models' arrows, the field's angle to the estimate, both ages
                "/world/sat/mag_B", "/world/sun_I", "/world/mag_I", "/vectors/mag_B_uT",
                "/vectors/angle_deg/mag", "/vectors/age_s/sun", "/vectors/age_s/mag"]
    for path in per_step:
        assert rows[path] == N_EST, path
        assert {"onboard_time", "recv_time"} <= timelines[path], path
    # the sun only while it is valid (NaN in ADS_VECTORS during the eclipse)
    for path in ("/world/sat/sun_B", "/vectors/sun_B", "/vectors/angle_deg/sun"):
        assert rows[path] == N_SUNLIT, path
    per_status = ["/filter/rejected", "/loop/time_slip_s", "/loop/cpu_load",
                  "/loop/latency_ms"] + [f"/sensors/{k.value}{i}/age_s" for k, i in HEADS]
    # the common SYS_STATUS and ESTIMATOR_STATUS: health bits and test ratios as scalars
    per_status += [f"/status/healthy/{p}" for p in ("gyro", "mag", "sun", "ahrs")]
    per_status += ["/status/test_ratio/mag", "/status/test_ratio/sun", "/status/attitude_good"]
    for path in per_status:
        assert rows[path] == N_STATUS, path
    # SYS_STATUS has no time of its own: its rows are on the onboard timeline nonetheless
    assert {"onboard_time", "recv_time"} <= timelines["/status/healthy/gyro"]
    assert rows["/filter/mode"] == N_EST + N_STATUS
    # Modes: sun at start, eclipse at 4 s, sun again at 8 s; STATUSTEXT at both changes.
    assert rows["/events/mode"] == 3
    assert rows["/events/statustext"] == 2
    # Link statistics once a second of receive time (the pass arrives in well under 2 s).
    assert 1 <= rows["/link/rate_hz"] == rows["/link/loss_pct"] == rows["/link/errors"]
    # The three bad datagrams are reported as first-of-their-kind link events.
    assert rows["/events/link"] == 3
    assert set(rows) <= {p for p in rows if p.startswith(("/world", "/attitude", "/rates", "/gyro_bias",
                         "/domega_dy", "/sigma3", "/nis", "/filter", "/sensors", "/loop", "/link",
                         "/events", "/alarms", "/vectors", "/status"))}


def test_values_and_timelines(live_pass):
    _, _, batches = read_rrd(live_pass["rrd"])
    q_rows = []
    t_rows = []
    for rb in batches["/world/sat"]:
        q_rows += rb.column("Transform3D:quaternion").to_pylist()
        t_rows += rb.column("onboard_time").to_pylist()
    order = np.argsort([t.value for t in t_rows])
    t_s = np.array([t_rows[i].value for i in order]) * 1e-9
    np.testing.assert_allclose(t_s, np.arange(N_EST) / 10.0, atol=1e-9)  # exact ns, no truncation
    # The first estimate's q_ib, as Rerun xyzw (float32 on the wire).
    from ads.telemetry import codec
    mav = codec.new_mav()
    est = codec.decode(mav.parse_buffer(live_pass["first_est"].data)[0])
    np.testing.assert_allclose(q_rows[order[0]][0], to_xyzw(est.q_ib), atol=1e-7)
    # Mode text at the right onboard times.
    texts = []
    for rb in batches["/events/mode"]:
        texts += list(zip([t.value * 1e-9 for t in rb.column("onboard_time").to_pylist()],
                          [x[0] for x in rb.column("TextLog:text").to_pylist()]))
    assert sorted(texts) == [(0.0, "mode sun"), (4.0, "mode sun -> eclipse"), (8.0, "mode eclipse -> sun")]


def _column(batches, path, component):
    """(onboard_time s, value) rows of one component of an entity, in time order."""
    out = []
    for rb in batches[path]:
        t = [x.value * 1e-9 for x in rb.column("onboard_time").to_pylist()]
        out += zip(t, rb.column(component).to_pylist())
    return sorted(out, key=lambda r: r[0])


def test_vectors_on_the_box_turn_onto_the_models_with_the_estimate(live_pass):
    """The body-frame arrows are drawn under world/sat (rotated by q_ib): turned into ECI by
    the logged transform they must land on the model arrows. The angle series say the same."""
    from ads.rotations import from_xyzw, rotate

    _, _, batches = read_rrd(live_pass["rrd"])
    q = dict(_column(batches, "/world/sat", "Transform3D:quaternion"))
    for name in ("sun", "mag"):
        body = _column(batches, f"/world/sat/{name}_B", "Arrows3D:vectors")
        model = dict(_column(batches, f"/world/{name}_I", "Arrows3D:vectors"))
        assert body
        for t, v in body:
            v_I = rotate(from_xyzw(np.asarray(q[t][0])), np.asarray(v[0]))
            m_I = np.asarray(model[t][0])
            np.testing.assert_allclose(v_I / np.linalg.norm(v_I), m_I / np.linalg.norm(m_I), atol=1e-5)
            assert np.linalg.norm(v[0]) == pytest.approx(0.3, rel=1e-6)     # measured: 0.3 m
            assert np.linalg.norm(m_I) == pytest.approx(0.42, rel=1e-6)     # model: longer
        angles = [a[0] for _, a in _column(batches, f"/vectors/angle_deg/{name}", "Scalars:scalars")]
        assert max(angles) < 0.01
    # the sun's age grows through the eclipse (4 s .. 8 s) and is back to 0.02 s after it
    ages = {round(t, 3): a[0] for t, a in _column(batches, "/vectors/age_s/sun", "Scalars:scalars")}
    assert ages[7.9] == pytest.approx(3.92, abs=1e-3) and ages[8.0] == pytest.approx(0.02, abs=1e-6)


def test_bad_packets_counted_not_shown_and_tlog_readable(live_pass):
    pipe = live_pass["pipe"]
    s = pipe.stats.snapshot(pipe.stats.last_recv_s)
    assert s.received == len(live_pass["packets"])
    assert s.crc_errors == 1
    assert s.unknown == 1
    assert s.junk_bytes >= len(b"not mavlink at all")
    assert s.lost == 0
    # The .tlog holds every decoded packet and the unknown one (mavutil keeps those too), in
    # order, and pymavlink's own reader parses it without a bad byte.
    back = list(packets_from_tlog(live_pass["tmp"] / "pass.tlog"))
    kinds = Counter(p.kind.value for p in back)
    assert kinds == {"ok": len(live_pass["packets"]), "unknown": 1}
    good = [p.raw for p in back if p.kind.value == "ok"]
    assert good == [p.data for p in live_pass["packets"]]
    ts = [p.recv_time_s for p in back]
    assert ts == sorted(ts)


def test_replay_of_the_tlog_gives_the_same_view(live_pass, tmp_path):
    """Live and replay feed the view the same way: the tlog replayed gives the same rows."""
    rec = rr.RecordingStream("cubesat-ads-replay")
    rrd = tmp_path / "replay.rrd"
    rec.save(str(rrd))
    pipe = Pipeline(view=TelemetryView(rec))
    for p in packets_from_tlog(live_pass["tmp"] / "pass.tlog"):
        pipe.handle_packet(p)
    pipe.close()
    rec.flush()
    rec.disconnect()
    live_rows, _, _ = read_rrd(live_pass["rrd"])
    replay_rows, _, _ = read_rrd(rrd)
    for path, n in live_rows.items():
        if path.startswith(("/link", "/events/link")):
            continue      # the corrupted and junk datagrams are not in the tlog
        assert replay_rows[path] == n, path


def test_export_csv_one_row_per_estimate(live_pass):
    import csv

    with open(live_pass["tmp"] / "pass.csv") as f:
        lines = [ln for ln in f if not ln.startswith("#")]
    rows = list(csv.DictReader(lines))
    assert len(rows) == N_EST
    for col in ("t", "recv_time", "q_w", "q_x", "q_y", "q_z", "bias_x", "dw_x", "sigma_att_x",
                "mode", "nis", "cov.sigma_3", "filter.rejected_sun", "sensor.gyro0.age_s",
                "loop.cpu_load", "link.loss_pct"):
        assert col in rows[0], col
    assert [r["mode"] for r in rows[::40]] == ["sun", "eclipse", "sun"]
    assert float(rows[-1]["t"]) == pytest.approx(11.9)


def test_log_vectors_draws_unit_arrows_on_the_body(tmp_path):
    rec = rr.RecordingStream("cubesat-ads-test")
    rrd = tmp_path / "v.rrd"
    rec.save(str(rrd))
    view = TelemetryView(rec)
    for k in range(5):
        view.log_vectors(0.1 * k, 1e9 + 0.1 * k, sun_B=[2.0, 0.0, 0.0], mag_B=[0.0, 3e-5, 0.0])
    view.log_vectors(0.6, 1e9, sun_B=[np.nan, 0, 0])          # no valid sun: nothing drawn
    view.close()
    rec.flush()
    rec.disconnect()
    rows, _, batches = read_rrd(rrd)
    assert rows["/world/sat/sun_B"] == 5 and rows["/world/sat/mag_B"] == 5
    v = batches["/world/sat/sun_B"][0].column("Arrows3D:vectors").to_pylist()[0][0]
    np.testing.assert_allclose(v, [0.3, 0.0, 0.0], rtol=1e-6)


def test_packet_loss_over_udp_raises_the_loss_alarm():
    """Every 8th packet dropped by the sender (12.5 % loss): measured from sequence numbers over
    real UDP, and the shipped table's packet_loss alarm (above 5 %) is raised."""
    from pathlib import Path

    from ground.alarms import AlarmTable

    port = free_udp_port()
    packets = [p.data for p in synth_stream(8.0, seed=4)]
    sent = [d for i, d in enumerate(packets) if i % 8 != 7]
    receiver = Receiver(f"udpin:127.0.0.1:{port}")
    table = AlarmTable.from_file(Path(__file__).resolve().parents[2] / "ground" / "alarms.toml")
    pipe = Pipeline(alarms=table, link_report_s=0.05)
    sender = UdpSender(port, sent, rate_hz=1500.0)
    sender.start()
    run_receiver(receiver, pipe, until=lambda: pipe.stats.received >= len(sent))
    sender.join()
    receiver.close()
    s = pipe.stats.snapshot(pipe.stats.last_recv_s)
    assert s.lost == len(packets) - len(sent)
    assert s.loss_pct_total == pytest.approx(12.5, abs=0.1)
    raised = [e for e in pipe.alarm_events if e.kind == "raise"]
    assert "packet_loss" in {e.rule for e in raised}


def test_without_ads_vectors_the_field_comes_from_highres_imu(tmp_path):
    """A sender with the standard HIGHRES_IMU and no ADS_VECTORS still gets its field arrow
    (once a second here); with both, only ADS_VECTORS draws it (see the live pass: N_EST rows)."""
    from ads.telemetry import codec

    rec = rr.RecordingStream("cubesat-ads-test")
    rrd = tmp_path / "imu.rrd"
    rec.save(str(rrd))
    view = TelemetryView(rec)
    mav = codec.new_mav()
    for p in synth_stream(5.0, seed=2, vectors=False):
        for m in mav.parse_buffer(p.data):
            view.handle(m, 1e9 + p.t_s)
    view.close()
    rec.flush()
    rec.disconnect()
    rows, _, _ = read_rrd(rrd)
    assert rows["/world/sat/mag_B"] == 5
    assert not any(p.startswith(("/vectors", "/world/sun_I", "/world/sat/sun_B")) for p in rows)


def _chunks_per_entity(path) -> Counter:
    return Counter(ch.entity_path for ch in RrdReader(str(path)).stream() if not ch.is_static)


def test_live_rrd_needs_no_optimize_and_its_tlog_replay_compares_equal(tmp_path):
    """The committed demo pass received live over UDP loopback, with a viewer stream beside the
    file: the file's chunk count is what `rerun rrd optimize` makes of it (within 2x), and the
    recording replayed from the .tlog the station wrote is equal to it by `rerun rrd compare`."""
    import subprocess
    from pathlib import Path

    from ground.app import open_recording, rerun_executable
    from replay.player import replay_tlog
    from replay.readers import rrd_chunks, rrd_compare

    src = Path(__file__).resolve().parents[1] / "data" / "pass_small" / "pass.tlog"
    datagrams = [p.raw for p in packets_from_tlog(src)]
    port = free_udp_port()
    receiver = Receiver(f"udpin:127.0.0.1:{port}")
    sinks = open_recording(rrd=tmp_path / "live.rrd")
    viewer = rr.RecordingStream("cubesat-ads", recording_id="viewer", send_properties=False)
    viewer.save(str(tmp_path / "viewer.rrd"))   # stands for a viewer's gRPC sink: a real stream
    view = TelemetryView(sinks.recording, live=viewer)
    pipe = Pipeline(recorder=TlogWriter(tmp_path / "live.tlog"), view=view)
    sender = UdpSender(port, datagrams, rate_hz=1500.0)
    sender.start()
    run_receiver(receiver, pipe, until=lambda: sum(pipe.stats.counts.values()) >= len(datagrams))
    sender.join()
    pipe.close()
    receiver.close()
    sinks.close()
    viewer.flush()
    viewer.disconnect()

    exe = rerun_executable()
    subprocess.run([exe, "rrd", "optimize", str(tmp_path / "live.rrd"), "-o",
                    str(tmp_path / "opt.rrd")], check=True, capture_output=True, timeout=120)
    live, optimized = rrd_chunks(tmp_path / "live.rrd"), rrd_chunks(tmp_path / "opt.rrd")
    assert live <= 2 * optimized, (live, optimized)
    # the viewer got the same rows in the small chunks of its 0.25 s flushes
    assert read_rrd(tmp_path / "viewer.rrd")[0] == read_rrd(tmp_path / "live.rrd")[0]
    assert sum(_chunks_per_entity(tmp_path / "viewer.rrd").values()) > \
        2 * sum(_chunks_per_entity(tmp_path / "live.rrd").values())

    replay_tlog(tmp_path / "live.tlog", rrd=tmp_path / "replay.rrd")
    equal, why = rrd_compare(tmp_path / "live.rrd", tmp_path / "replay.rrd")
    assert equal, why
    # and the check can fail: a replay that misses one packet is not equal
    cut = tmp_path / "cut.tlog"
    data = (tmp_path / "live.tlog").read_bytes()
    first = len(next(iter(packets_from_tlog(tmp_path / "live.tlog"))).raw) + 8
    cut.write_bytes(data[first:])
    replay_tlog(cut, rrd=tmp_path / "cut.rrd")
    assert not rrd_compare(tmp_path / "live.rrd", tmp_path / "cut.rrd")[0]


def test_archive_chunks_are_cut_by_rows_and_receive_time_alone(tmp_path):
    """10 Hz for 30 s of receive time: chunks of at most ``chunk_rows`` rows or
    ``chunk_span_s`` of receive time per entity, whatever the wall clock did; the live stream's
    idle flushes do not touch the archive."""
    def run(name, **kw):
        rec = rr.RecordingStream("cubesat-ads-test", send_properties=False)
        rec.save(str(tmp_path / f"{name}.rrd"))
        live = rr.RecordingStream("cubesat-ads-test", send_properties=False)
        live.save(str(tmp_path / f"{name}_live.rrd"))
        view = TelemetryView(rec, live=live, **kw)
        for k in range(300):
            view.log_vectors(0.1 * k, 1e9 + 0.1 * k, mag_B=[0.0, 3e-5, 0.0])
            if k % 7 == 0:
                view.idle()
        view.close()
        for s in (rec, live):
            s.flush()
            s.disconnect()
        assert read_rrd(tmp_path / f"{name}.rrd")[0] == read_rrd(tmp_path / f"{name}_live.rrd")[0]
        assert _chunks_per_entity(tmp_path / f"{name}_live.rrd")["/world/sat/mag_B"] >= 300 // 7
        return _chunks_per_entity(tmp_path / f"{name}.rrd")["/world/sat/mag_B"]

    assert run("rows", chunk_span_s=10.0, chunk_rows=64) == 5      # 4 x 64 rows + 44
    assert run("span", chunk_span_s=10.0) == 3                     # 101 + 101 + 98 rows


def _closure(dist: str, extras: tuple[str, ...] = ()) -> set[str]:
    """Names of the distributions ``dist[extras]`` needs, itself included, from the installed
    metadata (markers evaluated for this interpreter)."""
    from importlib import metadata

    from packaging.requirements import Requirement

    seen: set[str] = set()
    todo = [(dist, extras)]
    while todo:
        name, ex = todo.pop()
        key = name.lower().replace("_", "-")
        if (key, ex) in seen:
            continue
        seen.add((key, ex))
        for line in metadata.requires(name) or []:
            req = Requirement(line)
            envs = [{"extra": e} for e in ex] or [{"extra": ""}]
            if req.marker is None or any(req.marker.evaluate(env) for env in envs):
                todo.append((req.name, tuple(sorted(req.extras))))
    return {k for k, _ in seen}


def test_the_dataframe_query_in_the_docs_runs_on_what_the_ground_extra_installs(live_pass, tmp_path):
    """The fenced block after the ``query`` marker in docs/ground.md, run as written on a
    recording; every third-party module it loads comes from a distribution that
    ``cubesat-ads[ground]`` requires (so no other extra is needed)."""
    import json
    import re
    import subprocess
    import sys
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[2] / "docs" / "ground.md").read_text()
    m = re.search(r"<!-- query:[^>]*-->\n```python\n(.*?)```", doc, re.S)
    assert m, "docs/ground.md lost its query block"
    (tmp_path / "out" / "demo").mkdir(parents=True)
    (tmp_path / "out" / "demo" / "pass.rrd").write_bytes(live_pass["rrd"].read_bytes())
    probe = ("import sys\n_before = set(sys.modules)\n" + m.group(1) + "\nimport json\n"
             "print(json.dumps(sorted({n.split('.')[0] for n in set(sys.modules) - _before})))\n")
    r = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    out = r.stdout.splitlines()
    assert out[0].startswith(f"{N_EST} ") and "/attitude/q:Scalars:scalars" in out[0]

    from importlib import metadata

    owners = metadata.packages_distributions()
    needed = {d.lower().replace("_", "-") for mod in json.loads(out[-1]) for d in owners.get(mod, [])}
    assert {"datafusion", "rerun-sdk", "pyarrow"} <= needed
    allowed = _closure("cubesat-ads", ("ground",))
    assert needed <= allowed, f"not installed by cubesat-ads[ground]: {sorted(needed - allowed)}"


def test_export_describes_every_column_in_parquet_field_metadata_and_csv_comments(live_pass,
                                                                                 tmp_path):
    import pandas as pd
    import pyarrow.parquet as pq

    ex = live_pass["pipe"].exporter
    ex.write(tmp_path / "p.parquet")
    schema = pq.read_schema(tmp_path / "p.parquet")
    meta = {f.name: {k.decode(): v.decode() for k, v in (f.metadata or {}).items()} for f in schema}
    assert all("unit" in m and m.get("description") for m in meta.values()), \
        [n for n, m in meta.items() if "unit" not in m or not m.get("description")]
    assert meta["w_x"] == {"unit": "rad/s", "frame": "body",
                           "description": "estimated body rate omega_BN_B"}
    assert meta["q_w"]["frame"] == "body->ECI" and meta["sigma_att_z"]["unit"] == "rad"
    assert meta["cov.sigma_4"]["unit"] == "rad/s" and meta["recv_time"]["unit"] == "s"
    assert meta["link.loss_pct"]["unit"] == "%" and meta["sensor.gyro0.age_s"]["unit"] == "s"
    assert b"conventions" in schema.metadata
    # the CSV: the same, as comment lines; read with the one documented line
    df = pd.read_csv(live_pass["tmp"] / "pass.csv", comment="#")
    assert list(df.columns) == ex.columns() and len(df) == N_EST
    text = (live_pass["tmp"] / "pass.csv").read_text()
    assert "# column w_x: rad/s [body] estimated body rate omega_BN_B\n" in text
