"""Opening the sensor transports for the flight loop, with a tap that logs every raw frame.

The drivers read a python-can bus or a pyserial port that they are handed (their documented
``CanSensorBus(bus)`` / ``SerialSensorBus(port)`` forms). Here each is wrapped so that every CAN
frame and every serial byte is passed to the raw log *before* the driver decodes it — a bad frame
is logged as well as a good one, which is what replay needs to reproduce a fault:

* :class:`TappedCanBus` is a python-can ``BusABC`` around the real bus (python-can's own
  pattern: a bus that is a bus);
* :func:`tapped_serial_port` makes the pyserial port of the configured URL from a subclass of
  its own class whose ``read`` also hands the bytes to the log.
"""

from __future__ import annotations

from typing import Callable

import can
import serial


class TappedCanBus(can.BusABC):
    """A python-can bus that forwards to ``inner`` and calls ``tap(msg)`` on every received frame."""

    def __init__(self, inner: can.BusABC, tap: Callable[[can.Message], None] | None):
        self._inner = inner
        self._tap = tap
        super().__init__(channel=getattr(inner, "channel_info", "tapped"))
        self.channel_info = getattr(inner, "channel_info", "tapped")

    def _recv_internal(self, timeout):
        msg = self._inner.recv(timeout)
        if msg is not None and self._tap is not None:
            self._tap(msg)
        return msg, False

    def send(self, msg, timeout=None):
        self._inner.send(msg, timeout)

    def fileno(self):
        return self._inner.fileno()

    def shutdown(self):
        try:
            self._inner.shutdown()
        finally:
            super().shutdown()


def tapped_serial_port(url: str, baudrate: int, tap: Callable[[bytes], None] | None,
                       timeout_s: float = 0.0):
    """An open pyserial port for ``url`` (device path or pyserial URL) whose reads go to ``tap``."""
    try:
        probe = serial.serial_for_url(url, do_not_open=True)
    except (serial.SerialException, ValueError) as exc:
        from ads.flight.config import ConfigError

        raise ConfigError(f"[serial] port = {url!r}: {exc}") from None
    base = type(probe)

    if tap is None:
        port = base(None, baudrate=baudrate, timeout=timeout_s)
    else:
        class _Tapped(base):  # type: ignore[misc, valid-type]
            def read(self, size=1):
                data = super().read(size)
                if data:
                    tap(data)
                return data

        _Tapped.__name__ = f"Tapped{base.__name__}"
        port = _Tapped(None, baudrate=baudrate, timeout=timeout_s)
    port.port = url
    try:
        port.open()
    except (serial.SerialException, OSError, ValueError) as exc:
        from ads.flight.config import ConfigError

        raise ConfigError(f"[serial] port = {url!r}: cannot open: {exc}") from None
    return port
