"""Shared helpers of the ground tests: free loopback ports, a real UDP sender thread."""

from __future__ import annotations

import socket
import threading
import time

import pytest


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class UdpSender(threading.Thread):
    """Send byte strings to 127.0.0.1:port from another thread, ``rate_hz`` per second."""

    def __init__(self, port: int, datagrams, rate_hz: float = 2000.0, start_delay_s: float = 0.2):
        super().__init__(daemon=True)
        self.port = port
        self.datagrams = list(datagrams)
        self.rate_hz = rate_hz
        self.start_delay_s = start_delay_s
        self.sent = 0

    def run(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        time.sleep(self.start_delay_s)
        t0 = time.monotonic()
        for i, d in enumerate(self.datagrams):
            delay = t0 + i / self.rate_hz - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            sock.sendto(d, ("127.0.0.1", self.port))
            self.sent += 1
        sock.close()


def run_receiver(receiver, pipeline, until, timeout_s: float = 20.0) -> None:
    """Poll ``receiver`` into ``pipeline`` until ``until()`` is true (or fail after timeout)."""
    deadline = time.monotonic() + timeout_s
    while not until():
        if time.monotonic() > deadline:
            raise AssertionError("receiver did not get the expected packets in time")
        packets, events = receiver.poll(0.05)
        for p in packets:
            pipeline.handle_packet(p)
        for ev in events:
            pipeline.handle_link_event(ev)
        if pipeline.recorder is not None:
            pipeline.recorder.tick()


@pytest.fixture
def udp_port() -> int:
    return free_udp_port()
