"""Child processes for the end-to-end demo: started in their own process groups, stopped in order.

Each child runs in a new session (``start_new_session=True``), so a Ctrl-C at the terminal
reaches only the supervisor, which then stops the children itself, in the order it chooses
(the sender before the receivers, so the last packets are still recorded) and with escalation:
SIGINT (the tools' clean shutdown: flush and close their files), then SIGTERM, then SIGKILL,
each after a timeout, to the whole process group (a child's own children go too). Output goes
to a log file per child, never to a pipe that could fill and block it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path


def ads_argv(*args: str) -> list[str]:
    """``ads ARGS`` run with this interpreter (works in a venv that is not activated)."""
    return [sys.executable, "-m", "ads", *args]


@dataclass
class Child:
    """One supervised child process. ``log``: where its stdout and stderr go."""

    name: str
    argv: list
    log: Path
    env: dict | None = None
    proc: subprocess.Popen | None = None
    started_s: float = 0.0
    stop_signal: str = ""          # the signal that ended it ("" = exited by itself)
    _fh: object = None

    def start(self) -> "Child":
        self.log.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.log, "wb")
        env = dict(os.environ if self.env is None else self.env)
        env.setdefault("PYTHONUNBUFFERED", "1")
        self.proc = subprocess.Popen(self.argv, stdin=subprocess.DEVNULL, stdout=self._fh,
                                     stderr=subprocess.STDOUT, env=env, start_new_session=True)
        self.started_s = time.monotonic()
        return self

    @property
    def pid(self) -> int:
        return self.proc.pid if self.proc is not None else -1

    def poll(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def text(self) -> str:
        try:
            return self.log.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""

    def wait(self, timeout_s: float) -> int | None:
        if self.proc is None:
            return None
        try:
            return self.proc.wait(timeout=max(timeout_s, 0.0))
        except subprocess.TimeoutExpired:
            return None

    def signal_group(self, sig: int) -> None:
        if not self.running:
            return
        try:
            os.killpg(self.proc.pid, sig)        # the group's id is the child's pid (new session)
        except ProcessLookupError:
            pass

    def stop(self, timeouts_s=(8.0, 4.0, 2.0)) -> int | None:
        """SIGINT, then SIGTERM, then SIGKILL to the child's group, waiting ``timeouts_s``."""
        for sig, t in zip((signal.SIGINT, signal.SIGTERM, signal.SIGKILL), timeouts_s):
            if not self.running:
                break
            self.stop_signal = signal.Signals(sig).name
            self.signal_group(sig)
            self.wait(t)
        self.close()
        return self.poll()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


@dataclass
class Supervisor:
    """Children started in order; :meth:`stop_all` stops the running ones in the given order."""

    children: list = field(default_factory=list)

    def start(self, child: Child) -> Child:
        self.children.append(child.start())
        return child

    def stop_all(self, order: list | None = None, timeouts_s=(8.0, 4.0, 2.0)) -> None:
        for c in (order or list(reversed(self.children))):
            c.stop(timeouts_s)
        for c in self.children:
            c.close()


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port on ``host`` that nothing is bound to right now."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]
