"""The ground station: the receive loop and the sinks it feeds, live or from a ``.tlog``.

Layers (fprime-gds style): :class:`ground.receiver.Receiver` turns link bytes into packets;
:class:`Pipeline` hands each packet to the sinks — the ``.tlog`` recorder first (the source of
truth: it is written before anything else can fail), then link statistics, the Rerun view, the
alarm table and the pass export. Replay builds the same :class:`Pipeline` without a recorder and
feeds it :func:`ground.receiver.packets_from_tlog`, so it shows and raises exactly what the live
pass did.

Rerun sinks (:func:`open_recording`): an ``.rrd`` file, a spawned viewer, or a served gRPC
stream. The file is one recording stream and the viewers another, with the same recording id, so
that the file gets large chunks cut by the data alone and a viewer small ones every 0.25 s
(:mod:`ground.view`). ``rerun.serve_grpc`` of the SDK binds every interface (0.0.0.0, checked with ``ss
-ltn`` on rerun-sdk 0.41.0) and has no bind option, so ``--serve`` instead starts the ``rerun``
CLI as a server-only proxy (``rerun --serve-grpc --bind ADDR --port PORT``) on 127.0.0.1 unless
an address is given, and the recording streams to it. A viewer that is not there (nothing
listening, no display for ``--spawn``) is reported in the log and changes nothing else: the
``.tlog`` and the ``.rrd`` are still written.
"""

from __future__ import annotations

import logging
import shutil
import signal
import socket
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

from ground.alarms import AlarmTable, TuningSignals, link_signals, signals_from
from ground.decode import LIMITS, DecodeError, Limits, RangeError, check, decode, onboard_time_s
from ground.linkstats import LinkStats
from ground.receiver import LinkEvent, Packet, PacketKind
from ground.recorder import tlog_time_s

log = logging.getLogger("ground")

APP_ID = "cubesat-ads"
DEFAULT_SERVE = "127.0.0.1:9876"
# What the --serve proxy keeps for viewers that connect late (the oldest goes first): about
# 0.2 KB a packet, so some 5 hours at the nominal 61 packets/s. The .rrd keeps the whole pass.
SERVE_MEMORY_LIMIT = "256MiB"


@dataclass
class Pipeline:
    """Sinks for packets. Every sink is optional; none reads a clock (packet times only).

    ``link_report_s``: period (s of receive time) of link-statistics reports to the view, the
    export and the alarms.
    """

    recorder: object = None          # ground.recorder.TlogWriter
    view: object = None              # ground.view.TelemetryView
    alarms: AlarmTable | None = None
    exporter: object = None          # ground.export.PassExporter
    tuning: TuningSignals | None = field(default_factory=TuningSignals)   # windowed NIS test
    stats: LinkStats = field(default_factory=LinkStats)
    link_report_s: float = 1.0
    bad_report_s: float = 10.0
    limits: Limits = LIMITS
    decoded: int = 0                 # messages of the dialect received (OK packets)
    undecodable: int = 0
    refused: dict = field(default_factory=dict)   # "MESSAGE.field" -> messages refused
    sink_errors: int = 0                          # exceptions from a sink (a bug; logged)
    record_failed_s: float | None = None          # receive time the .tlog stopped being written
    alarm_events: list = field(default_factory=list)
    _next_report_s: float | None = None
    _bad_since_report: dict = field(default_factory=dict)
    _next_bad_report_s: float = 0.0
    _silent_since_start: bool = False

    def handle_packet(self, p: Packet) -> None:
        if self.recorder is not None and p.recordable:
            self.recorder.write(p.raw, p.recv_time_s)
            if self.recorder.failed is not None and self.record_failed_s is None:
                self._record_failed(p.recv_time_s)
        # Every other sink sees the receive time as the .tlog keeps it (4 us steps, pymavlink's
        # arithmetic), so replaying the .tlog gives them the very same times as live (a time
        # read from the .tlog is left as it is).
        p.recv_time_s = tlog_time_s(p.recv_time_s)
        try:
            self._to_sinks(p)
        except Exception:  # noqa: BLE001 - see below
            # A sink that fails on one packet is a bug in the station, and it must not end the
            # recording of the pass (the .tlog has the packet already): said loudly with its
            # traceback, counted (``sink_errors``; the fuzz harness counts it as a crash), and
            # the next packet goes on.
            self.sink_errors += 1
            if self.sink_errors <= 3:
                log.exception("sink error on a %s packet (%d bytes, %s); going on", p.kind.value,
                              len(p.raw), p.raw[:16].hex())

    def _to_sinks(self, p: Packet) -> None:
        self.stats.update(p)
        t = p.recv_time_s
        if p.kind is PacketKind.OK:
            self._handle_message(p.msg, t)
        else:
            self._bad_packet(p)
        if self._next_report_s is None:
            self._next_report_s = t
        if t >= self._next_report_s:
            self.report_link(t)
            self._next_report_s = t + self.link_report_s

    def _handle_message(self, msg, t: float) -> None:
        name = msg.get_type()
        try:
            d = decode(msg)
        except DecodeError as exc:
            self.undecodable += 1
            if self.undecodable == 1:
                log.warning("cannot decode %s", exc)
                if self.view is not None:
                    self.view.log_event("link", f"cannot decode: {exc}", "WARN", t)
            return
        t_on = onboard_time_s(msg)
        try:
            check(name, d, t_on, self.limits)
        except RangeError as exc:
            self._refuse(exc, t)
            return
        self.decoded += 1
        if d is None:
            return
        if self.view is not None:
            self.view.handle_decoded(name, d, t_on, t)
        if self.exporter is not None:
            self.exporter.handle_decoded(name, d, t_on, t)
        fit = self.tuning.update(name, d, t_on) if self.tuning is not None else None
        if fit is not None and self.view is not None:
            self.view.log_nis_window(fit, t_on, t)
        if self.alarms is not None:
            sig = signals_from(name, d)
            if fit is not None:
                sig.update(TuningSignals.signals(fit))
            if sig:
                self._alarm_events(self.alarms.evaluate(sig, t_on if t_on is not None else t, t, t_on))

    def _refuse(self, exc: RangeError, t: float) -> None:
        """A message with a field out of range: counted per field, the first of each field said
        at once (log and view), then in the 10 s bad-packet summary; never shown."""
        self.stats.refused += 1
        n = self.refused[exc.field] = self.refused.get(exc.field, 0) + 1
        if n == 1:
            text = f"refused: {exc}"[:300]
            log.warning(text)
            if self.view is not None:
                self.view.log_event("link", text, "WARN", t)
        else:
            self._bad_since_report["refused"] = self._bad_since_report.get("refused", 0) + 1

    def _record_failed(self, t: float) -> None:
        """The recorder could not write: say so everywhere, once (the station exits non-zero)."""
        self.record_failed_s = t
        rec = self.recorder
        err = rec.failed
        text = (f"tlog {rec.path} write failed ({getattr(err, 'strerror', None) or err}): "
                f"recording STOPPED, {rec.not_recorded} packets lost so far")
        log.critical(text)
        if self.view is not None:
            self.view.log_event("alarms", text, "CRITICAL", t)
        if self.alarms is not None:
            self._alarm_events(self.alarms.evaluate({"record.failed": 1.0}, t, t, None))

    def tick(self, t: float | None = None) -> None:
        """From the receive loop, also when idle: the recorder writes what has waited long
        enough, and a write that fails there is reported at once (``t``: now, UNIX s)."""
        if self.recorder is None:
            return
        self.recorder.tick()
        if self.recorder.failed is not None and self.record_failed_s is None:
            self._record_failed(self.stats.last_recv_s if t is None else t)

    def _bad_packet(self, p: Packet) -> None:
        """Say so, without flooding: the first of each kind at once, then a count every 10 s.

        Unknown messages are reported the same way (and still recorded)."""
        k = p.kind.value
        first = self.stats.counts[p.kind] == 1
        self._bad_since_report[k] = self._bad_since_report.get(k, 0) + 1
        if first:
            what = p.msg.get_type() if p.kind is PacketKind.UNKNOWN else getattr(p.msg, "reason", "")
            text = f"first {k} packet ({len(p.raw)} bytes, from {p.sysid}/{p.compid}): {what}"
            log.warning(text)
            if self.view is not None:
                self.view.log_event("link", text, "WARN", p.recv_time_s)
            self._bad_since_report[k] = 0
        elif p.recv_time_s >= self._next_bad_report_s:
            self._flush_bad(p.recv_time_s)

    def _flush_bad(self, t: float) -> None:
        parts = [f"{n} {k}" for k, n in self._bad_since_report.items() if n]
        if parts:
            text = "bad packets in the last interval: " + ", ".join(parts)
            log.warning(text)
            if self.view is not None:
                self.view.log_event("link", text, "WARN", t)
        self._bad_since_report.clear()
        self._next_bad_report_s = t + self.bad_report_s

    def _alarm_events(self, events) -> None:
        for ev in events:
            self.alarm_events.append(ev)
            (log.warning if ev.kind == "raise" else log.info)(ev.text)
            if self.view is not None:
                self.view.log_alarm(ev, self.alarms.active)

    def report_link(self, t: float) -> None:
        snap = self.stats.snapshot(t)
        if self.view is not None:
            self.view.log_link(snap)
        if self.exporter is not None:
            self.exporter.log_link(snap)
        if self.alarms is not None:
            sig = link_signals(snap)
            if self.recorder is not None:
                sig["record.failed"] = float(self.recorder.failed is not None)
            self._alarm_events(self.alarms.evaluate(sig, t, t, None))

    def handle_link_event(self, ev: LinkEvent) -> None:
        # A silence before the first packet (the station started before the spacecraft came
        # up) is no loss of a pass: the receiver logs it, the sinks do not get it, so the
        # recording starts with the first packet, as a replay of the .tlog does.
        if ev.kind == "lost" and not any(self.stats.counts.values()):
            self._silent_since_start = True
            return
        if ev.kind == "restored" and self._silent_since_start:
            self._silent_since_start = False
            return
        level = "INFO" if ev.kind in ("restored", "reopened") else "WARN"
        if self.view is not None:
            self.view.log_event("link", ev.text, level, ev.recv_time_s)
        if ev.kind == "lost":
            # Show the rate falling while nothing arrives (reports are otherwise driven by
            # packets; a replay shows the silence as the gap before the next report).
            self.report_link(ev.recv_time_s)

    def idle(self) -> None:
        """No packet in the last poll: bring a live viewer up to date (the file's chunks and
        every other sink are untouched: they follow packet times only)."""
        if self.view is not None:
            self.view.idle()

    def close(self) -> None:
        """End of the pass: the final link statistics at the last receive time (live and replay
        alike), then close the sinks."""
        try:
            if any(self.stats.counts.values()):
                self.report_link(self.stats.last_recv_s)
            if self.view is not None:
                self.view.close()
        except Exception:  # noqa: BLE001 - as in handle_packet: the recorder still closes
            self.sink_errors += 1
            log.exception("sink error at close; the .tlog is closed all the same")
        if self.recorder is not None:
            self.recorder.close()
            if self.recorder.failed is not None and self.record_failed_s is None:
                self.record_failed_s = self.stats.last_recv_s
                log.critical("tlog %s write failed at close (%s): the recording is incomplete",
                             self.recorder.path, self.recorder.failed)


# -- Rerun sinks -----------------------------------------------------------------------------
def _port_open(host: str, port: int, timeout_s: float = 0.2) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def _die_with_parent() -> None:
    """In the server child (Linux): SIGTERM when the ground process dies, even by SIGKILL, so a
    crashed station leaves no server holding the port. Elsewhere: nothing."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def rerun_executable() -> str:
    """The viewer binary itself. The ``rerun`` on PATH is a Python wrapper that runs it as a
    child: terminating the wrapper would leave the server running, so start the binary."""
    try:
        import rerun_cli
    except ImportError:
        rerun_cli = None
    if rerun_cli is not None:
        exe = Path(rerun_cli.__file__).parent / "rerun"
        if exe.exists():
            return str(exe)
    exe = shutil.which("rerun")
    if exe is None:
        raise RuntimeError("--serve needs the rerun CLI (it comes with rerun-sdk)")
    return exe


def parse_addr(addr: str | None) -> tuple[str, int]:
    """``HOST:PORT`` (or ``PORT``) -> (host, port); host defaults to loopback."""
    addr = addr or DEFAULT_SERVE
    host, _, port = addr.rpartition(":")
    try:
        return (host or "127.0.0.1"), int(port)
    except ValueError:
        raise ValueError(f"serve address {addr!r} is not HOST:PORT") from None


class PortWatch:
    """``watch()`` -> is anything listening on ``host:port`` (TCP)? Asked at most every
    ``period_s`` of wall time (a connect on loopback takes well under a millisecond); the view
    uses it to stop feeding a live stream that no viewer takes (:class:`ground.view.TelemetryView`)."""

    def __init__(self, host: str, port: int, period_s: float = 1.0) -> None:
        self.host, self.port, self.period_s = host, int(port), float(period_s)
        self._next = 0.0
        self._up = False

    def __call__(self) -> bool:
        now = time.monotonic()
        if now >= self._next:
            self._up = _port_open(self.host, self.port, timeout_s=0.05)
            self._next = now + self.period_s
        return self._up


@dataclass
class RerunSinks:
    """The recording streams and what they stream to; ``close`` tears down what was started
    here. ``recording`` writes the ``.rrd`` file (None without one), ``live`` streams to the
    viewers (None without one); ``live_watch`` says whether a viewer is there to take it;
    ``TelemetryView(sinks.recording, live=sinks.live, live_check=sinks.live_watch)``."""

    recording: object
    live: object = None
    server: subprocess.Popen | None = None
    url: str | None = None
    live_watch: PortWatch | None = None

    def close(self, timeout_s: float = 2.0) -> None:
        for stream in (self.recording, self.live):
            if stream is None:
                continue
            try:
                stream.flush(timeout_sec=timeout_s)
            except RuntimeError as exc:  # a viewer that is not there: the file is done anyway
                log.warning("rerun flush: %s", exc)
            try:
                stream.disconnect()
            except RuntimeError as exc:
                log.warning("rerun disconnect: %s", exc)
        if self.server is not None:
            self.server.terminate()
            try:
                self.server.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.server.kill()


def open_recording(*, rrd: str | Path | None = None, spawn: bool = False,
                   serve: str | None = None, recording_id: str | None = None) -> RerunSinks | None:
    """The recording streams for the requested sinks (None if none was requested).

    Both streams are made without Rerun's default recording properties (whose start time is the
    wall clock of this call): the view sends the first packet's receive time as the start time,
    so a replay of the ``.tlog`` makes the same recording as the live pass.
    """
    if rrd is None and not spawn and serve is None:
        return None
    import uuid

    import rerun as rr

    recording_id = recording_id or str(uuid.uuid4())

    def stream():
        return rr.RecordingStream(APP_ID, recording_id=recording_id, send_properties=False)

    rec = None
    sinks = []
    server = None
    url = None
    watch = None
    if rrd is not None:
        Path(rrd).parent.mkdir(parents=True, exist_ok=True)
        rec = stream()
        rec.set_sinks(rr.FileSink(str(rrd)))
    if serve is not None:
        host, port = parse_addr(serve)
        exe = rerun_executable()
        server = subprocess.Popen([exe, "--serve-grpc", "--bind", host, "--port", str(port),
                                   "--server-memory-limit", SERVE_MEMORY_LIMIT],
                                  stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL, preexec_fn=_die_with_parent)
        connect_host = "127.0.0.1" if host in ("0.0.0.0", "::") else host
        deadline = time.monotonic() + 10.0
        while not _port_open(connect_host, port) and time.monotonic() < deadline:
            if server.poll() is not None:
                raise RuntimeError(f"rerun server on {host}:{port} exited ({server.returncode})")
            time.sleep(0.1)
        url = f"rerun+http://{connect_host}:{port}/proxy"
        sinks.append(rr.GrpcSink(url))
        watch = PortWatch(connect_host, port)
        log.info("serving the Rerun stream at %s (bound to %s); view with: rerun %s", url, host, url)
    if spawn:
        port = 9876
        if not _port_open("127.0.0.1", port):
            # As rr.spawn does (a detached viewer that outlives the station), but with the
            # viewer's own gRPC server bound to loopback: rr.spawn leaves it on 0.0.0.0.
            try:
                subprocess.Popen([rerun_executable(), "--port", str(port), "--bind", "127.0.0.1",
                                  "--hide-welcome-screen"], stdin=subprocess.DEVNULL,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                 start_new_session=True)
            except (OSError, RuntimeError) as exc:     # no viewer is not fatal
                log.warning("could not spawn a Rerun viewer (%s); still recording", exc)
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        sinks.append(rr.GrpcSink(url))
        watch = PortWatch("127.0.0.1", port)
        deadline = time.monotonic() + 5.0
        while not _port_open("127.0.0.1", port) and time.monotonic() < deadline:
            time.sleep(0.2)
        if not _port_open("127.0.0.1", port):
            log.warning("no Rerun viewer is listening on 127.0.0.1:%d (no display?); "
                        "still recording to the tlog%s", port, " and the rrd" if rrd else "")
    live = None
    if sinks:
        live = stream()
        live.set_sinks(*sinks)
    return RerunSinks(rec, live, server, url, watch)


# -- the station ---------------------------------------------------------------------------
class GroundStation:
    """Receive loop: poll the link, feed the pipeline, flush the recorder on time."""

    def __init__(self, receiver, pipeline: Pipeline) -> None:
        self.receiver = receiver
        self.pipeline = pipeline
        self._stop = False

    def stop(self, *_args) -> None:
        self._stop = True

    def run(self, duration_s: float | None = None, poll_s: float = 0.1) -> None:
        """Run until ``duration_s`` of wall time has passed, SIGINT/SIGTERM, or :meth:`stop`."""
        end = None if duration_s is None else time.monotonic() + duration_s
        old = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                old[sig] = signal.signal(sig, self.stop)
            except ValueError:       # not the main thread
                pass
        try:
            rec = self.pipeline.recorder
            while not self._stop and (end is None or time.monotonic() < end):
                packets, events = self.receiver.poll(poll_s)
                if not packets:
                    self.pipeline.idle()
                for p in packets:
                    self.pipeline.handle_packet(p)
                for ev in events:
                    self.pipeline.handle_link_event(ev)
                if rec is not None:
                    self.pipeline.tick()
        finally:
            for sig, h in old.items():
                signal.signal(sig, h)
