"""The serial backend: a pyserial port (device or URL) carrying COBS sensor packets."""

from __future__ import annotations

import select
import time

import serial

from drivers.base import SensorBus
from drivers.codecs.serial_frames import Deframer
from drivers.registry import TransportSpec, open_serial_port, parse_spec

READ_CHUNK = 4096


class SerialSensorBus(SensorBus):
    """All sensors on one serial port.

    Parameters
    ----------
    spec : str | TransportSpec | serial.SerialBase
        ``"serial:/dev/ttyUSB0@921600"``, ``"serial:loop://"`` (drivers.registry), or an open
        pyserial port (the caller keeps ownership).
    """

    def __init__(self, spec, layout=None, **kwargs):
        super().__init__(layout, **kwargs)
        if isinstance(spec, serial.SerialBase):
            self._port, self._owned = spec, False
            self.channel_info = f"serial:{spec.port}"
        else:
            spec = parse_spec(spec) if isinstance(spec, str) else spec
            assert isinstance(spec, TransportSpec)
            self._port, self._owned = open_serial_port(spec, timeout_s=0.0), True
            self.channel_info = spec.text
        self._timeout = self._port.timeout
        try:
            self._fd = self._port.fileno()
            self._port.timeout = self._timeout = 0
        except (AttributeError, NotImplementedError, OSError, ValueError,
                serial.SerialException):
            self._fd = None
        self.deframer = Deframer(self.sensor_health, self.bus_health)

    def _recv_raw(self, timeout_s):
        port = self._port
        try:
            if not port.is_open:
                port.open()                      # reconnect after an I/O error
            if self._fd is not None:
                # wait in select() with the port left non-blocking: changing pyserial's timeout
                # would reprogram the tty (tcsetattr) on every poll
                if not port.in_waiting and timeout_s != 0:
                    select.select([self._fd], [], [], timeout_s)
                waiting = port.in_waiting
                data = port.read(min(waiting, READ_CHUNK)) if waiting else b""
            else:                                # URL handlers without a descriptor (loop://)
                if timeout_s != self._timeout:
                    port.timeout = self._timeout = timeout_s
                data = port.read(1)
                if data:
                    waiting = port.in_waiting
                    if waiting:
                        data += port.read(min(waiting, READ_CHUNK))
        except (serial.SerialException, OSError, ValueError):
            self.bus_health.io_errors += 1
            try:
                port.close()
            except (serial.SerialException, OSError):
                pass
            time.sleep(0.05 if timeout_s is None else min(timeout_s, 0.05))
            return []
        return self.deframer.feed(data) if data else []

    def fileno(self) -> int:
        return self._port.fileno()

    def close(self) -> None:
        if self._owned and self._port is not None and self._port.is_open:
            try:
                self._port.close()
            except (serial.SerialException, OSError):
                pass
