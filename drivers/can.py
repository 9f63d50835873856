"""The CAN backend: any python-can interface, frames decoded by the DBC codec."""

from __future__ import annotations

import time

import can

from drivers.base import SensorBus
from drivers.codecs.can_frames import CanFrameDecoder
from drivers.registry import TransportSpec, open_can_bus, parse_spec

#: frames taken per poll before returning what is decoded (keeps one poll bounded). 200 frames
#: (100 samples: 3.3 s of the shipped gyro and magnetometer) is about the sensor time of one
#: 4096-byte serial read (drivers.serial.READ_CHUNK: 160 sun packets, 3.2 s of five heads), so
#: that after a stall the backlogs of the two transports are read side by side and the flight
#: loop's reorder window does not see one run ahead of the other by tens of seconds.
MAX_FRAMES_PER_POLL = 200


class CanSensorBus(SensorBus):
    """All sensors on one CAN bus.

    Parameters
    ----------
    spec : str | TransportSpec | can.BusABC
        ``"can:socketcan:can0"`` etc. (drivers.registry), or an already open python-can bus
        (then the caller keeps ownership and :meth:`close` leaves it open).
    layout, **kwargs
        See :class:`drivers.base.SensorBus`.
    """

    def __init__(self, spec, layout=None, **kwargs):
        super().__init__(layout, **kwargs)
        if isinstance(spec, can.BusABC):
            self._bus, self._owned = spec, False
            self.channel_info = f"can:{spec.channel_info}"
        else:
            spec = parse_spec(spec) if isinstance(spec, str) else spec
            assert isinstance(spec, TransportSpec)
            self._bus, self._owned = open_can_bus(spec), True
            self.channel_info = spec.text
        self.decoder = CanFrameDecoder(sensor_health=self.sensor_health,
                                       bus_health=self.bus_health)

    def _recv_raw(self, timeout_s):
        out = []
        feed = self.decoder.feed
        try:
            msg = self._bus.recv(timeout_s)
            n = 0
            while msg is not None:
                r = feed(msg.arbitration_id, msg.data, is_extended=msg.is_extended_id,
                         is_remote=msg.is_remote_frame, is_error=msg.is_error_frame,
                         is_fd=msg.is_fd)
                if r is not None:
                    out.append(r)
                n += 1
                if n >= MAX_FRAMES_PER_POLL:
                    break
                msg = self._bus.recv(0.0)
        except (can.CanError, OSError, ValueError):
            # a failing adapter or a line python-can could not parse: count, wait, go on
            self.bus_health.io_errors += 1
            time.sleep(0.05 if timeout_s is None else min(timeout_s, 0.05))
        return out

    def fileno(self) -> int:
        return self._bus.fileno()

    def close(self) -> None:
        bus, self._bus = self._bus, (None if self._owned else self._bus)
        if self._owned and bus is not None:
            try:
                bus.shutdown()
            except (can.CanError, OSError):
                pass   # the adapter is already gone (unplugged, pty hung up): nothing to release
