"""The dialect: generated code matches mavgen, ids are private, messages fit MAVLink 2."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import pymavlink
import pytest

from ads.telemetry import regenerate
from ads.telemetry.generated import cubesat_ads as dialect

PYMAVLINK_DEFS = Path(pymavlink.__file__).resolve().parent / "dialects" / "v20"


def test_generated_module_is_byte_identical_to_mavgen_output(tmp_path):
    fresh = tmp_path / "cubesat_ads.py"
    regenerate.generate(fresh)
    assert fresh.read_bytes() == regenerate.OUT.read_bytes(), (
        "ads/telemetry/generated/cubesat_ads.py differs from mavgen's output: run "
        "`python -m ads.telemetry.regenerate` and commit (never edit it by hand)")


def _ids(xml_path: Path, tag: str) -> dict[int, str]:
    root = ET.parse(xml_path).getroot()
    if tag == "message":
        return {int(m.get("id")): m.get("name") for m in root.iter("message")}
    return {int(e.get("value")): e.get("name")
            for en in root.iter("enum") if en.get("name") == "MAV_CMD" for e in en.iter("entry")}


def _ours(tag: str) -> dict[int, str]:
    return _ids(regenerate.XML, tag)


@pytest.mark.parametrize("tag", ["message", "command"])
def test_ids_are_in_the_private_range_and_collide_with_no_shipped_dialect(tag):
    ours = _ours(tag)
    assert ours and all(47000 <= i <= 47099 for i in ours), ours
    for other in sorted(PYMAVLINK_DEFS.glob("*.xml")):
        if other.name in ("all.xml",):
            continue
        clash = set(ours) & set(_ids(other, tag))
        assert not clash, f"{tag} ids {sorted(clash)} also in {other.name}"


def test_generated_module_knows_the_custom_and_standard_messages():
    names = {cls.msgname for cls in dialect.mavlink_map.values()}
    for name in ("ADS_ESTIMATE", "ADS_COVARIANCE", "ADS_FILTER_STATUS", "ADS_SENSOR_STATUS",
                 "ADS_LOOP_STATUS", "HEARTBEAT", "ATTITUDE_QUATERNION", "ATTITUDE_QUATERNION_COV",
                 "STATUSTEXT", "COMMAND_LONG", "COMMAND_ACK"):
        assert name in names
    assert dialect.WIRE_PROTOCOL_VERSION == "2.0"


def test_every_custom_message_fits_a_mavlink2_payload_and_has_an_extension():
    for msgid in _ours("message"):
        cls = dialect.mavlink_map[msgid]
        assert cls.unpacker.size <= 255, (cls.msgname, cls.unpacker.size)
    # later fields go after <extensions/>: each custom message has at least one (room to grow
    # is shown, and receivers are tested against truncated extension fields)
    root = ET.parse(regenerate.XML).getroot()
    for m in root.iter("message"):
        children = [c.tag for c in m]
        assert "extensions" in children, m.get("name")
