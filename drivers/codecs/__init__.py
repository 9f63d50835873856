"""Pure byte <-> reading codecs: no bus, no clock, no device. Testable on bytes alone.

* :mod:`drivers.codecs.can_frames`: classic 8-byte CAN frames laid out in ``drivers/sensors.dbc``
  (cantools), with an end-to-end CRC-8 and an 8-bit sequence in every frame.
* :mod:`drivers.codecs.serial_frames`: COBS packets with length, 16-bit sequence and CRC-16.

Both carry the sensor's value in its own frame, in counts whose size (the LSB, SI units) is
declared once, in the DBC, and shared by the two transports (:func:`lsb_si`).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from ads.samples import SensorKind

DBC_PATH = Path(__file__).resolve().parent.parent / "sensors.dbc"

#: DBC message-name prefix of each sensor kind (sun heads add their index: SUN0, SUN1, ...)
DBC_PREFIX = {SensorKind.GYRO: "GYRO", SensorKind.MAG: "MAG", SensorKind.SUN: "SUN"}


@lru_cache(maxsize=None)
def load_dbc():
    """The sensor frame database (cantools), parsed once."""
    import cantools

    return cantools.database.load_file(str(DBC_PATH))


def dbc_message_name(kind: SensorKind, sensor_id: int) -> str:
    return DBC_PREFIX[kind] + (str(sensor_id) if kind is SensorKind.SUN else "")


@lru_cache(maxsize=None)
def lsb_si(kind: SensorKind) -> float:
    """Size of one count of the sensor's value, SI (rad/s, T, unit-vector component)."""
    msg = load_dbc().get_message_by_name(dbc_message_name(kind, 0) + "_A")
    return float(msg.get_signal_by_name("X").scale)
