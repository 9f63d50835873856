"""Sensor interfaces and transports: CAN (python-can), serial (pyserial), codecs, simulated heads.

The flight loop's entry points (docs/drivers.md)::

    from drivers import open_sensors, SensorLayout
    sensors = open_sensors("can:socketcan:can0", "serial:/dev/ttyS1@921600", layout=layout)
    samples = sensors.poll(timeout_s=0.05)     # list[ads.samples.Sample], arrival order
    sensors.health()                           # counters per bus and per sensor

Importing ``drivers`` loads neither python-can nor pyserial; the backends load when opened.
"""

from drivers.base import (BusHealth, DriverConfigError, RawReading, SensorBus, SensorConfig,
                          SensorGroup, SensorHealth, SensorLayout, head_mounting)
from drivers.registry import open_sensors, parse_spec

__all__ = ["BusHealth", "DriverConfigError", "RawReading", "SensorBus", "SensorConfig",
           "SensorGroup", "SensorHealth", "SensorLayout", "head_mounting", "open_sensors",
           "parse_spec"]
