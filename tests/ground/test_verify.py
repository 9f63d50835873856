"""``ads ground verify``: every signature of a recorded pass, checked offline.

On ``tests/data/pass_signed/pass.tlog``: a 20 s demo pass flown with signing on
(``ads demo --duration 20 --speed 5 --key tests/data/pass_signed/signing.key``; the key file is
test data, not a secret), and on copies of it tampered with the way an attacker or a broken
recorder would: a payload byte changed with its CRC made good again, a frame recorded twice, the
whole pass played to the ground two minutes after it was signed, the wrong key.
"""

from __future__ import annotations

import json
import struct
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink import mavutil

from ads.telemetry import codec
from ads.telemetry.signing import load_key
from ground.receiver import PacketKind, packets_from_tlog
from ground.verify import verify_tlog

DATA = Path(__file__).resolve().parents[1] / "data" / "pass_signed"
PASS = DATA / "pass.tlog"
KEY_FILE = DATA / "signing.key"
ADS = Path(sys.executable).parent / "ads"


def _records(path: Path) -> list[tuple[bytes, bytes]]:
    """(8-byte timestamp, frame) of each record, split by the MAVLink 2 header's length field."""
    data, out, i = path.read_bytes(), [], 0
    while i < len(data):
        ts, i = data[i:i + 8], i + 8
        assert data[i] == 0xFD
        n = 10 + data[i + 1] + 2 + (13 if data[i + 2] & 1 else 0)
        out.append((ts, data[i:i + n]))
        i += n
    return out


def _write(path: Path, records) -> Path:
    path.write_bytes(b"".join(ts + frame for ts, frame in records))
    return path


def _cli(tlog, key=KEY_FILE, *extra):
    return subprocess.run([str(ADS), "ground", "verify", str(tlog), "--key", str(key), *extra],
                          capture_output=True, text=True, timeout=60)


def test_the_signed_demo_pass_verifies_and_stock_pymavlink_refuses_all_of_it():
    records = _records(PASS)
    r = _cli(PASS, KEY_FILE, "--json")
    assert r.returncode == 0, r.stdout + r.stderr
    rep = json.loads(r.stdout)
    assert rep["ok"] and rep["records"] == rep["good"] == len(records) > 1000
    assert rep["by_link"] == {"1": {"packets": len(records), "good": len(records),
                                    "bad_signature": 0, "replayed": 0, "stale": 0}}
    text = _cli(PASS).stdout
    assert f"verified: all {len(records)} records signed with this key" in text

    # pymavlink's own signing, as a stock script would set it up: the first packet of the
    # stream is more than a minute older than this machine's clock, so every one is refused
    conn = mavutil.mavlogfile(str(PASS), robust_parsing=True)
    codec.attach(conn)
    conn.setup_signing(load_key(KEY_FILE), sign_outgoing=False)
    kinds = []
    while (m := conn.recv_msg()) is not None:
        kinds.append(m.get_type())
    conn.close()
    assert len(kinds) == len(records) and set(kinds) == {"BAD_DATA"}


def _tamper_payload(frame: bytes) -> bytes:
    """Change the first payload byte and make the CRC good again (the signature cannot be)."""
    from pymavlink.generator.mavcrc import x25crc

    n = frame[1]
    body = bytearray(frame[:10 + n])
    body[10] ^= 0x55
    crc = x25crc(bytes(body[1:]))
    msgid = int.from_bytes(body[7:10], "little")
    crc.accumulate(bytes([codec.mavlink.mavlink_map[msgid].crc_extra]))
    return bytes(body) + struct.pack("<H", crc.crc) + frame[10 + n + 2:]


def test_a_changed_payload_with_a_good_crc_is_caught_by_its_signature(tmp_path):
    records = _records(PASS)
    k = next(i for i, (_, f) in enumerate(records) if int.from_bytes(f[7:10], "little") == 47000)
    records[k] = (records[k][0], _tamper_payload(records[k][1]))
    bad = _write(tmp_path / "tampered.tlog", records)
    # the CRC alone does not show it: the tampered estimate decodes
    assert [p.kind for p in packets_from_tlog(bad)][k] is PacketKind.OK
    r = _cli(bad, KEY_FILE, "--json")
    assert r.returncode == 1
    rep = json.loads(r.stdout)
    assert rep["by_link"]["1"] == {"packets": len(records), "good": len(records) - 1,
                                   "bad_signature": 1, "replayed": 0, "stale": 0}
    assert rep["problems"] == ["1 bad signature on link 1"]
    assert "NOT verified: 1 bad signature on link 1" in _cli(bad).stdout


def test_a_frame_recorded_twice_is_replayed(tmp_path):
    records = _records(PASS)
    rep = verify_tlog(_write(tmp_path / "twice.tlog", records[:500] + [records[100]]
                             + records[500:]), load_key(KEY_FILE))
    assert not rep.ok and rep.by_link()[1]["replayed"] == 1
    assert rep.good == len(records)


def test_a_pass_played_to_the_ground_two_minutes_after_signing_is_stale(tmp_path):
    late = [(struct.pack(">Q", struct.unpack(">Q", ts)[0] + 120_000_000), f)
            for ts, f in _records(PASS)]
    rep = verify_tlog(_write(tmp_path / "late.tlog", late), load_key(KEY_FILE))
    # the stream is never accepted, so each frame is judged as a first one and refused
    assert not rep.ok and rep.by_link()[1]["stale"] == len(late) and rep.good == 0
    # 55 s late is within the rules (the flight side's signing clock was 1.3 s behind already)
    assert -2.0 < verify_tlog(PASS, load_key(KEY_FILE)).streams[(1, 1, 1)].clock_offset_s < 0.0
    soon = [(struct.pack(">Q", struct.unpack(">Q", ts)[0] + 55_000_000), f)
            for ts, f in _records(PASS)]
    assert verify_tlog(_write(tmp_path / "soon.tlog", soon), load_key(KEY_FILE)).ok


def test_the_wrong_key_fails_every_signature_and_bad_input_exits_2(tmp_path):
    wrong = tmp_path / "wrong.key"
    wrong.write_text("another passphrase\n")
    r = _cli(PASS, wrong, "--json")
    assert r.returncode == 1
    d = json.loads(r.stdout)["by_link"]["1"]
    assert d["bad_signature"] == d["packets"] and d["good"] == 0
    private = tmp_path / "signing.key"     # mode 0600: no permission warning on stderr
    private.write_bytes(KEY_FILE.read_bytes())
    private.chmod(0o600)
    r = _cli(tmp_path / "missing.tlog", private)
    assert r.returncode == 2 and "missing.tlog" in r.stderr and len(r.stderr.splitlines()) == 1
    r = _cli(PASS, tmp_path / "missing.key")
    assert r.returncode == 2 and "missing.key" in r.stderr and len(r.stderr.splitlines()) == 1
