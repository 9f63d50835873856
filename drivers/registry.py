"""Transports chosen by a configuration string, like python-can's interface names.

Grammar (docs/drivers.md)::

    spec     := can-spec | serial-spec
    can-spec := "can:" INTERFACE ":" CHANNEL [ "?" KEY "=" VALUE { "&" KEY "=" VALUE } ]
    serial-spec := "serial:" PORT [ "@" BAUD ]

    INTERFACE  any python-can interface name (socketcan, slcan, virtual, pcan, kvaser, ...)
    CHANNEL    passed to python-can as is (can0, chan0, /dev/ttyACM0@115200 for slcan's tty baud)
    KEY=VALUE  extra python-can keyword arguments; VALUE is read as int, float, true/false or text
    PORT       a device path or any pyserial URL (loop://, /dev/ttyUSB0, rfc2217://host:port)
    BAUD       digits only; default 921600

Examples: ``can:socketcan:can0``, ``can:virtual:chan0``,
``can:slcan:/dev/ttyACM0@115200?bitrate=1000000``, ``serial:/dev/ttyUSB0@921600``,
``serial:loop://``. The python-can interface ``udp_multicast`` is refused: its packets leave
the host.

Backends are imported only when opened (``can/interfaces/__init__.py`` style), so importing
``drivers`` costs neither python-can nor pyserial.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field

from drivers.base import DriverConfigError, SensorBus, SensorGroup, SensorLayout

#: scheme -> (module, class) of the SensorBus backend
BACKENDS: dict[str, tuple[str, str]] = {
    "can": ("drivers.can", "CanSensorBus"),
    "serial": ("drivers.serial", "SerialSensorBus"),
}

REFUSED_CAN_INTERFACES = {"udp_multicast": "its packets leave the host (only loopback is allowed)"}
DEFAULT_BAUD = 921600


@dataclass(frozen=True)
class TransportSpec:
    """A parsed configuration string."""

    scheme: str                      # "can" or "serial"
    channel: str                     # python-can channel, or pyserial port/URL
    interface: str | None = None     # python-can interface name (CAN only)
    baudrate: int | None = None      # serial only
    options: dict = field(default_factory=dict)
    text: str = ""

    def __str__(self):
        return self.text


def _value(text: str):
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def parse_spec(text: str) -> TransportSpec:
    """Parse a transport configuration string (grammar in the module docstring).

    Raises
    ------
    DriverConfigError
        naming the string and what is wrong with it.
    """
    if not isinstance(text, str) or ":" not in text:
        raise DriverConfigError(f"transport {text!r}: expected 'can:IFACE:CHANNEL' or "
                                f"'serial:PORT[@BAUD]'")
    scheme, rest = text.split(":", 1)
    if scheme == "can":
        if ":" not in rest:
            raise DriverConfigError(f"transport {text!r}: expected can:INTERFACE:CHANNEL")
        interface, channel = rest.split(":", 1)
        options = {}
        if "?" in channel:
            channel, query = channel.split("?", 1)
            for item in filter(None, query.split("&")):
                if "=" not in item:
                    raise DriverConfigError(f"transport {text!r}: option {item!r} is not KEY=VALUE")
                k, v = item.split("=", 1)
                options[k] = _value(v)
        if not interface or not channel:
            raise DriverConfigError(f"transport {text!r}: empty CAN interface or channel")
        if interface in REFUSED_CAN_INTERFACES:
            raise DriverConfigError(f"transport {text!r}: python-can interface {interface!r} "
                                    f"is not allowed: {REFUSED_CAN_INTERFACES[interface]}")
        from can.interfaces import VALID_INTERFACES   # names only; no backend is imported

        if interface not in VALID_INTERFACES:
            raise DriverConfigError(f"transport {text!r}: unknown python-can interface "
                                    f"{interface!r}; known: {', '.join(sorted(VALID_INTERFACES))}")
        return TransportSpec("can", channel, interface, None, options, text)
    if scheme == "serial":
        port, baud = rest, DEFAULT_BAUD
        if "@" in rest:
            head, tail = rest.rsplit("@", 1)
            if tail.isdigit():
                port, baud = head, int(tail)
        if not port:
            raise DriverConfigError(f"transport {text!r}: empty serial port")
        return TransportSpec("serial", port, None, baud, {}, text)
    raise DriverConfigError(f"transport {text!r}: unknown scheme {scheme!r}; "
                            f"known: {', '.join(BACKENDS)}")


def backend_class(scheme: str) -> type[SensorBus]:
    module, cls = BACKENDS[scheme]
    return getattr(importlib.import_module(module), cls)


def open_sensors(*specs: str, layout: SensorLayout | None = None, **kwargs):
    """Open the sensor reader the flight loop polls.

    One spec gives a :class:`~drivers.base.SensorBus`; several give a
    :class:`~drivers.base.SensorGroup` over them. ``kwargs`` go to each bus
    (``t0_s``, ``clock``, ``max_skew_s``).

    >>> sensors = open_sensors("can:socketcan:can0")                 # doctest: +SKIP
    >>> for sample in sensors.poll(timeout_s=0.05): ...              # doctest: +SKIP
    """
    if not specs:
        raise DriverConfigError("open_sensors needs at least one transport string")
    buses = []
    try:
        for text in specs:
            spec = parse_spec(text)
            buses.append(backend_class(spec.scheme)(spec, layout=layout, **kwargs))
    except Exception:
        for b in buses:
            b.close()
        raise
    return buses[0] if len(buses) == 1 else SensorGroup(buses)


def open_can_bus(spec: TransportSpec | str):
    """A python-can bus for a ``can:`` spec (the simulated heads send on it)."""
    import can

    spec = parse_spec(spec) if isinstance(spec, str) else spec
    if spec.scheme != "can":
        raise DriverConfigError(f"transport {spec.text!r} is not a can: spec")
    try:
        return can.Bus(interface=spec.interface, channel=spec.channel, **spec.options)
    except (can.CanError, OSError, ValueError, TypeError) as exc:
        raise DriverConfigError(f"transport {spec.text!r}: cannot open: {exc}") from exc


def open_serial_port(spec: TransportSpec | str, timeout_s: float | None = 0.0):
    """A pyserial port for a ``serial:`` spec."""
    import serial

    spec = parse_spec(spec) if isinstance(spec, str) else spec
    if spec.scheme != "serial":
        raise DriverConfigError(f"transport {spec.text!r} is not a serial: spec")
    try:
        return serial.serial_for_url(spec.channel, baudrate=spec.baudrate, timeout=timeout_s)
    except (serial.SerialException, OSError, ValueError) as exc:
        raise DriverConfigError(f"transport {spec.text!r}: cannot open: {exc}") from exc
