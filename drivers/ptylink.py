"""Two pseudo-terminals joined back to back: a null-modem cable in software.

What ``socat -d -d pty,raw,echo=0 pty,raw,echo=0`` does, without needing socat: bytes written
to one end's device (``/dev/pts/N``) come out of the other's. Both ends are real tty devices,
so pyserial, and python-can's ``slcan`` interface (which talks to a serial device), open them as
they would open a USB adapter. Two ``slcan`` buses on the two ends exchange CAN frames: each
sends ``tIIILDD..\\r`` lines and parses the other's; the open/close commands each side writes
(``O\\r``, ``C\\r``, ``S8\\r``) arrive at the peer as lines that are not frames, which
python-can's slcan skips.

Both slave ends are put in raw mode at creation and held open by the link, so the line
discipline never echoes, translates CR or swallows bytes before a user opens the device, and
a user closing and reopening an end does not hang the link up. The copy blocks when the far
end's buffer is full (back-pressure, like RTS/CTS), so nothing is lost between the two ends.

Run ``python -m drivers.ptylink`` to print the two device paths and keep the link up.
"""

from __future__ import annotations

import os
import select
import sys
import threading
import tty


class PtyLink:
    """``PtyLink().paths == ("/dev/pts/A", "/dev/pts/B")``; use as a context manager."""

    def __init__(self):
        self._fds = []
        self._masters = []
        paths = []
        for _ in range(2):
            m, s = os.openpty()
            tty.setraw(s)
            tty.setraw(m)
            self._fds += [m, s]
            self._masters.append(m)
            paths.append(os.ttyname(s))
        self.paths: tuple[str, str] = tuple(paths)
        self.bytes_copied = [0, 0]
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._copy, args=(0, 1), daemon=True, name="ptylink-a>b"),
            threading.Thread(target=self._copy, args=(1, 0), daemon=True, name="ptylink-b>a"),
        ]
        for t in self._threads:
            t.start()

    def _copy(self, src: int, dst: int) -> None:
        m_src, m_dst = self._masters[src], self._masters[dst]
        while not self._stop.is_set():
            try:
                r, _, _ = select.select([m_src], [], [], 0.1)
                if not r:
                    continue
                data = os.read(m_src, 65536)
                view = memoryview(data)
                while view and not self._stop.is_set():
                    _, w, _ = select.select([], [m_dst], [], 0.1)
                    if w:
                        n = os.write(m_dst, view)
                        view = view[n:]
                self.bytes_copied[src] += len(data)
            except OSError:
                return

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=1.0)
        for fd in self._fds:
            try:
                os.close(fd)
            except OSError:
                pass
        self._fds = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def main() -> int:  # pragma: no cover - manual tool
    import time

    with PtyLink() as link:
        print(f"{link.paths[0]} <-> {link.paths[1]}", flush=True)
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
