"""The end-to-end demo behind ``ads demo`` (its docstring says what runs): orchestration and summary.

Everything here calls the project's own tools: the three children are the ``ads sim``, ``ads
fly`` and ``ads ground`` commands (:mod:`replay.procs` supervises them), and the analysis is
``ads replay sensors`` (:func:`replay.session.replay_sensors`) and ``ads replay``
(:func:`replay.player.replay_tlog`). Nothing is simulated in-process that the children do.

Start-up order: the two pseudo-terminal pairs (held by this process), the ground, the flight loop;
the heads start only once the flight loop's first HEARTBEAT has reached the ground's tlog (its
ports are open then; a cold start spends seconds compiling the filter kernels). Timing (the
defaults, on the project's 2-core machine, shared): start-up ~3 s warm, 360 s of mission time at
12x is 30-45 s of flying, the analysis 15-25 s.

Each run replaces the previous demo's files in its directory (``pass.tlog``, ``pass.rrd``,
``truth.csv``, ``flight.toml``, ``rawlog/``, ``replay/``, ``replay_tlog.rrd``, ``logs/``,
``summary.json``); nothing else there is touched.
"""

from __future__ import annotations

import json
import logging
import math
import re
import shutil
import signal
import time
from pathlib import Path

from drivers.ptylink import PtyLink
from replay.procs import Child, Supervisor, ads_argv, free_udp_port

START_DELAY_S = 0.5        # heads wait this long after opening their ports before sending
READY_TIMEOUT_S = 600.0    # longest wait for the flight loop's first heartbeat (a cold kernel compile on a busy machine)
IDLE_EXIT_S = 3.0          # the flight loop stops this long (wall) after the last sample
GROUND_DRAIN_S = 1.0       # the ground keeps listening this long after the flight loop ends
# The ground's link timeout: longer than the silence between the flight loop's last packet and
# the ground's stop (idle exit, drain and a busy machine's scheduling: over 3 s at times), which
# is not in the tlog, so that the live recording and the tlog replayed hold the same events. A
# silence inside the pass is judged by the HEARTBEAT check (HEARTBEAT_GAP_MAX_S) instead.
GROUND_LINK_TIMEOUT_S = 10.0
SCENARIO = "pass"
# The re-run's Q_dy: the dynamics model trusted 280 times more than onboard (2.8e-8). On the
# demo pass it roughly doubles the eclipse error and leaves the sun error alone: what the
# paper's Q_dy sweep (Fig. 6) is about, shown on one pass. (x100 the other way changes little:
# the middle of the sweep is flat, docs/filters.md.)
REPLAY_Q_DY = 1e-10
# --- what a healthy pass is (``ok``; the bounds are in ``ads demo --help`` and the README) ------
#: onboard attitude error vs truth in eclipse, deg: the paper's requirement
ECLIPSE_MAX_DEG = 10.0
#: ... on the sun arc, deg: healthy default passes stay under 0.7 deg (README), a broken one
#: (a diverged filter, a sensor far noisier than configured) goes far beyond
SUN_MAX_DEG = 2.0
#: the longest step between consecutive onboard estimates, s of mission time (nominal 0.1);
#: every estimate's time also within the pass (0 .. duration + this)
ESTIMATE_GAP_MAX_S = 1.0
#: samples the flight loop received too late to use, as a fraction of all it received
LATE_FRACTION_MAX = 0.02
#: gyro periods missing in the processed gyro stream, as a fraction of the gyro steps
MISSED_FRACTION_MAX = 0.005
#: telemetry packets lost (by MAVLink sequence) as a fraction of those sent
LOSS_FRACTION_MAX = 0.001
#: the longest silence between two HEARTBEATs at the ground, s
HEARTBEAT_GAP_MAX_S = 2.0
#: the offline re-runs with the onboard settings (processed samples; decoded captures) against
#: the onboard estimates: every estimate matched, to float32 rounding of the telemetry
RERUN_DIFF_MAX_RAD = 1e-6

#: the ground's alarm table, the shipped one: live, and again on the tlog replay
ALARMS = Path(__file__).resolve().parents[1] / "ground" / "alarms.toml"

_OWN = ("pass.tlog", "pass.rrd", "truth.csv", "flight.toml", "rawlog", "replay",
        "replay_tlog.rrd", "logs", "summary.json", "params-overlay.toml")


class DemoError(RuntimeError):
    """The demo could not run (a child failed to start or died); the message says which."""


def _clean(out: Path) -> None:
    for name in _OWN:
        p = out / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def flight_overrides(scn, can_spec: str, serial_port: str, udp_port: int, log_dir: Path) -> list[str]:
    """``ads fly --set`` overrides that point the shipped configuration at the demo's transports
    and at the scenario's epoch, orbit and models (the onboard references must describe the
    same sky as the truth simulator)."""
    o = scn.orbit
    epoch = scn.epoch.strftime("%Y-%m-%dT%H:%M:%S.%fZ")
    return [
        f'can.spec="{can_spec}"',
        f'serial.port="{serial_port}"',
        f'link.url="udpout:127.0.0.1:{udp_port}"',
        f'log.dir="{log_dir}"',
        # the demo's own parameter overlay (cleaned with its other files): a flight loop run from
        # the user's working directory must not fly on parameters set in another session there
        f'params.overlay_file="{log_dir.parent / "params-overlay.toml"}"',
        f'mission.epoch_utc="{epoch}"',
        f'mission.field="{scn.field}"',
        f'mission.eclipse_model="{scn.eclipse_model}"',
        f"mission.a_m={o.a_m!r}", f"mission.e={o.e!r}", f"mission.inc_rad={o.inc_rad!r}",
        f"mission.raan_rad={o.raan_rad!r}", f"mission.argp_rad={o.argp_rad!r}",
        f"mission.nu0_rad={o.nu0_rad!r}",
    ]


def run_demo(out="out/demo", duration_s: float = 360.0, speed: float = 12.0, seed: int = 1,
             replay_q_dy: float | None = None, progress=None, key_file=None,
             sun_noise_scale: float = 1.0) -> dict:
    """Run the demo (module docstring); returns the summary dict (``ads demo --json``); its
    ``ok`` is True only when every check of :func:`checks` passed.

    ``key_file``: a signing key file (ads.telemetry.signing.load_key): the flight loop signs its
    telemetry and the ground verifies and records only correctly signed packets.
    ``sun_noise_scale``: the simulated sun heads' noise times this (``ads sim
    --sun-noise-scale``), a broken input the checks should catch."""
    from ads.flight import config as fc
    from ads.sim.scenarios import get_scenario

    say = progress or (lambda m: None)
    if key_file is not None:
        from ads.telemetry.signing import KeyFileError, load_key

        try:
            load_key(key_file)       # a bad key file is said here, not in a child's log
        except KeyFileError as exc:
            raise DemoError(str(exc)) from None
    t_start = time.monotonic()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _clean(out)
    logs = out / "logs"
    files = {"tlog": out / "pass.tlog", "rrd": out / "pass.rrd", "truth": out / "truth.csv",
             "flight_config": out / "flight.toml"}
    scn = get_scenario(SCENARIO, duration_s=duration_s)
    port = free_udp_port()
    sup = Supervisor()
    interrupted = []

    def on_signal(signum, frame):
        interrupted.append(signum)
        raise KeyboardInterrupt

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    fly = ground = sim = None
    links = []
    try:
        # The two "cables": pseudo-terminal pairs held by this process for the whole pass, so
        # the flight loop can open its ends before the heads start and nothing is lost when the
        # heads' process ends (drivers.ptylink; what socat would do).
        can_link, ser_link = PtyLink(), PtyLink()
        links += [can_link, ser_link]
        signing = [] if key_file is None else ["--key", str(Path(key_file).resolve())]
        ground = sup.start(Child("ground", ads_argv(
            "ground", "--link", f"udpin:127.0.0.1:{port}", "--tlog", str(files["tlog"]),
            "--rrd", str(files["rrd"]), "--link-timeout", f"{GROUND_LINK_TIMEOUT_S:g}",
            # the shipped alarm table, as an operator runs it: the alarms go into the view
            "--alarms", str(ALARMS),
            *signing), logs / "ground.log"))
        can_spec = f"can:slcan:{can_link.paths[1]}?sleep_after_open=0"
        overrides = flight_overrides(scn, can_spec, ser_link.paths[1], port, out / "rawlog")
        if key_file is not None:
            overrides.append(f'link.signing_key_file="{Path(key_file).resolve()}"')
        cfg = fc.load(None, overrides)
        files["flight_config"].write_text(fc.to_toml(cfg), encoding="utf-8")
        fly = sup.start(Child("fly", ads_argv(
            "fly", "--config", str(files["flight_config"]), "--idle-exit", f"{IDLE_EXIT_S:g}",
            "--speed", f"{speed:g}",
            "--start-timeout", f"{READY_TIMEOUT_S:g}"),      # the heads start after its heartbeat
            logs / "fly.log"))
        # The flight loop is up when its first HEARTBEAT is in the ground's tlog (it opens its
        # ports first; a cold start compiles the filter kernels, which can take many seconds).
        t_fly0 = time.monotonic()
        _wait_ready(fly, ground, files["tlog"], READY_TIMEOUT_S)
        t_ready = time.monotonic() - t_fly0
        broken = [] if sun_noise_scale == 1.0 else ["--sun-noise-scale", f"{sun_noise_scale:g}"]
        sim = sup.start(Child("sim", ads_argv(
            "sim", "--scenario", SCENARIO, "--seed", str(seed), "--duration", f"{duration_s:g}",
            "--speed", f"{speed:g}", "--can", f"slcan:{can_link.paths[0]}?sleep_after_open=0",
            "--serial", ser_link.paths[0], "--truth", str(files["truth"]),
            "--start-delay", f"{START_DELAY_S:g}", *broken), logs / "sim.log"))
        say(f"ads demo: sim (pid {sim.pid}) -> fly (pid {fly.pid}) -> ground (pid {ground.pid}); "
            f"{duration_s:g} s of the '{SCENARIO}' scenario at {speed:g}x over slcan and serial "
            f"ptys, MAVLink on udp 127.0.0.1:{port}")
        budget = START_DELAY_S + duration_s / speed * 2.0 + 60.0
        deadline = time.monotonic() + budget
        while fly.running:
            if time.monotonic() > deadline:
                raise DemoError(f"the flight loop did not finish within {budget:.0f} s: see {logs}")
            if not ground.running:
                raise DemoError(f"ads ground exited early ({ground.poll()}): see {ground.log}")
            if not sim.running and sim.poll() != 0:
                raise DemoError(f"ads sim failed ({sim.poll()}): see {sim.log}\n{sim.text()[-800:]}")
            time.sleep(0.2)
        if fly.poll() != 0:
            raise DemoError(f"ads fly failed ({fly.poll()}): see {fly.log}\n{fly.text()[-800:]}")
        time.sleep(GROUND_DRAIN_S)
        sup.stop_all([ground, sim])      # the ground first: a lingering sim must not make it
        #                                  see the silence after the pass as a lost link
        if ground.poll() not in (0, -signal.SIGINT, 130):
            raise DemoError(f"ads ground failed ({ground.poll()}): see {ground.log}")
    except BaseException as exc:
        # a second Ctrl-C must not cut the shutdown short and orphan a child
        for s in old:
            signal.signal(s, lambda *_: None)
        sup.stop_all([c for c in (sim, fly, ground) if c is not None])
        if isinstance(exc, KeyboardInterrupt):
            say(f"ads demo: stopped; files kept in {out}")
        raise
    finally:
        for link in links:
            link.close()
        for s, h in old.items():
            signal.signal(s, h)
    t_fly = time.monotonic() - t_start
    say(f"ads demo: pass flown in {t_fly:.0f} s; replaying")
    summary = analyse(out, files, fly, seed=seed, replay_q_dy=replay_q_dy, scenario=scn,
                      speed=speed)
    summary["sun_noise_scale"] = sun_noise_scale
    summary["wall_s"] = {"flight": round(t_fly, 1), "total": round(time.monotonic() - t_start, 1),
                         "first_heartbeat": round(t_ready, 1)}
    (out / "summary.json").write_text(json.dumps(summary, indent=1), encoding="utf-8")
    summary["files"]["summary"] = str(out / "summary.json")
    return summary


def _wait_ready(fly: Child, ground: Child, tlog: Path, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not (tlog.exists() and tlog.stat().st_size > 0):
        for c in (fly, ground):
            if not c.running:
                raise DemoError(f"ads {c.name} exited ({c.poll()}) before the pass: see {c.log}"
                                f"\n{c.text()[-800:]}")
        if time.monotonic() > deadline:
            raise DemoError(f"no telemetry from the flight loop in {timeout_s:.0f} s: see "
                            f"{fly.log} and {ground.log}")
        time.sleep(0.1)


def _session(out: Path) -> Path:
    sessions = sorted(p for p in (out / "rawlog").glob("*") if p.is_dir())
    if not sessions:
        raise DemoError(f"the flight loop wrote no raw log under {out / 'rawlog'}")
    return sessions[-1]


def _sent(fly_log: str, received: int, lost: int) -> tuple[int, str]:
    m = re.search(r"(\d+) (?:messages|packets) sent", fly_log)
    if m:
        return int(m.group(1)), "flight loop"
    return received + lost, "sequence numbers"


def analyse(out: Path, files: dict, fly: Child, *, seed: int, replay_q_dy, scenario,
            speed: float) -> dict:
    """Everything after the pass: the table's numbers and the files (module docstring)."""
    from replay import readers
    from replay.player import replay_tlog
    from replay.session import replay_sensors

    session = _session(out)
    files["rawlog"] = session
    cfg_q = None
    onboard_run = replay_sensors(session, tlog=files["tlog"], truth=files["truth"], out=None,
                                 plot=False, rrd=False)
    cfg_q = onboard_run.run.q_dy
    q2 = replay_q_dy if replay_q_dy is not None else REPLAY_Q_DY
    other = replay_sensors(session, q_dy=q2, tlog=files["tlog"], truth=files["truth"],
                           out=out / "replay", label="replay")
    for k, v in other.files.items():
        files[k] = v
    from ground.alarms import AlarmTable

    alarm_table = AlarmTable.from_file(ALARMS)
    # the live ground told its alarms in logs/ground.log; the replay's, the same ones, are
    # counted in the summary, not printed again line by line
    glog = logging.getLogger("ground")
    level = glog.level
    glog.setLevel(logging.ERROR)
    try:
        tl = replay_tlog(files["tlog"], rrd=out / "replay_tlog.rrd",
                         link_timeout_s=GROUND_LINK_TIMEOUT_S, alarms=alarm_table)
    finally:
        glog.setLevel(level)
    files["replay_tlog_rrd"] = out / "replay_tlog.rrd"
    live = readers.rrd_entities(files["rrd"])
    again = readers.rrd_entities(files["replay_tlog_rrd"])
    equal, why = readers.rrd_compare(files["rrd"], files["replay_tlog_rrd"])
    raw_run = replay_sensors(session, source="raw", tlog=files["tlog"], truth=files["truth"],
                             out=None, plot=False, rrd=False)
    est = readers.tlog_estimates(files["tlog"])
    health = readers.tlog_health(files["tlog"])
    sent, sent_from = _sent(fly.text(), est.received, est.lost)
    v = onboard_run.vs_onboard or {}
    vr = raw_run.vs_onboard or {}
    lp = health.loop
    summary = {
        "ok": False,
        "scenario": SCENARIO, "seed": seed, "duration_s": scenario.duration_s, "speed": speed,
        "onboard": _stats(onboard_run.onboard_stats, onboard_run.run.filter, cfg_q),
        "replay": _stats(other.stats, other.run.filter, q2),
        "replay_onboard_settings": {
            "q_dy": cfg_q, "matched": v.get("matched", 0), "of": v.get("onboard", 0),
            "max_diff_rad": v.get("max_rad"), "rms_diff_rad": v.get("rms_rad"),
            "replay_truth": _stats(onboard_run.stats, onboard_run.run.filter, cfg_q)},
        "raw_replay": {"matched": vr.get("matched", 0), "of": vr.get("onboard", 0),
                       "max_diff_rad": vr.get("max_rad"), "steps": int(len(raw_run.run.t_s)),
                       "selection": raw_run.run.decode_health.get("selection", {})},
        "estimate_times": _time_line(est.t_s),
        "flight": {"samples": health.samples, "late": lp.get("late"),
                   "gyro_steps": lp.get("steps"), "missed_samples": lp.get("missed_samples"),
                   "heartbeats": int(health.heartbeat_s.size),
                   "heartbeat_gap_max_s": _round(health.heartbeat_gap_max_s, 3),
                   "packets_1s_max": health.window_max(1.0),
                   "packets_1s_configured": round(configured_packets_per_s(
                       files["flight_config"], speed), 1)},
        "sent": sent, "sent_counted_by": sent_from, "received": est.received, "lost": est.lost,
        "estimates_received": len(est),
        "tlog_replay": {"packets": tl.packets, "live_entities": len(live),
                        "replay_entities": len(again),
                        "same_entities": sorted(live) == sorted(again),
                        "rrd_compare_equal": equal, "rrd_compare": why,
                        "live_chunks": readers.rrd_chunks(files["rrd"]),
                        "only_live": sorted(set(live) - set(again)),
                        "only_replay": sorted(set(again) - set(live))},
        # what the ground's shipped alarm table raised (evaluated again on the tlog, as live):
        # told, not judged (a simulation's end silences every sensor; a tuning alarm says the
        # noise specs do not fit the data, which the accuracy checks judge on their own)
        "alarms_raised": dict(sorted(alarm_table.raised.items())),
        "files": {k: str(p) for k, p in files.items()},
    }
    summary["checks"] = checks(summary)
    summary["ok"] = all(c["ok"] for c in summary["checks"])
    return summary


def configured_packets_per_s(cfg_file, speed: float) -> float:
    """Telemetry packets per wall second that the configured rates ask for at ``speed``: per
    second of sensor time an estimate is 4 messages, ADS_VECTORS 1, a status 4 (ADS_FILTER_STATUS,
    ADS_LOOP_STATUS, SYS_STATUS, ESTIMATOR_STATUS) plus one per sensor; HEARTBEAT counts wall
    time."""
    from ads.flight import config as fc

    cfg = fc.load(str(cfg_file), [])
    r = cfg.link.rates_hz
    n_sensors = 2 + (len(cfg.sensors.sun.heads) if cfg.sensors.sun is not None else 0)
    per_sensor_s = 4 * r.estimate + r.vectors + (4 + n_sensors) * r.status
    return per_sensor_s * speed + r.heartbeat


def _round(v, n):
    return None if v is None or not math.isfinite(v) else round(float(v), n)


def _time_line(t) -> dict:
    """The onboard estimate times: first, last, the smallest and largest step (s)."""
    import numpy as np

    t = np.asarray(t, dtype=float)
    if t.size < 2:
        return {"n": int(t.size), "first_s": None, "last_s": None, "step_min_s": None,
                "step_max_s": None}
    d = np.diff(t)
    return {"n": int(t.size), "first_s": float(t[0]), "last_s": float(t[-1]),
            "step_min_s": float(d.min()), "step_max_s": float(d.max())}


def _frac(n, of):
    return None if n is None or not of else n / of


def checks(s: dict) -> list[dict]:
    """The health checks of a demo summary: ``[{"name", "ok", "value", "bound", "what"}]``.
    The pass is healthy (``ok``) only when every one holds (module constants: the bounds)."""
    out = []

    def check(name, value, bound, ok, what):
        out.append({"name": name, "ok": bool(ok), "value": value, "bound": bound, "what": what})

    def below(name, value, bound, what):
        check(name, value, bound, value is not None and value < bound, what)

    o = s["onboard"]
    if o.get("rows_eclipse", 1) == 0:
        # a pass too short to reach the eclipse: nothing to judge there, and said so
        check("eclipse_max_deg", None, ECLIPSE_MAX_DEG, True,
              "onboard attitude error vs truth in eclipse, max (deg): no eclipse in this pass")
    else:
        below("eclipse_max_deg", o["eclipse_max_deg"], ECLIPSE_MAX_DEG,
              "onboard attitude error vs truth in eclipse, max (deg)")
    below("sun_max_deg", o["sun_max_deg"], SUN_MAX_DEG,
          "onboard attitude error vs truth on the sun arc, max (deg)")
    tl = s["estimate_times"]
    dur = s["duration_s"]
    in_pass = (tl["first_s"] is not None and tl["first_s"] >= 0.0
               and tl["last_s"] <= dur + ESTIMATE_GAP_MAX_S)
    check("estimate_times_in_pass", tl["last_s"], dur + ESTIMATE_GAP_MAX_S, in_pass,
          "onboard estimate times within the pass (last, s)")
    step_ok = tl["step_min_s"] is not None and tl["step_min_s"] > 0.0 \
        and tl["step_max_s"] <= ESTIMATE_GAP_MAX_S
    check("estimate_step_max_s", tl["step_max_s"], ESTIMATE_GAP_MAX_S, step_ok,
          "largest step between onboard estimates, increasing (s)")
    f = s["flight"]
    below("late_fraction", _frac(f["late"], f["samples"]), LATE_FRACTION_MAX,
          "samples received too late to use / received")
    below("missed_fraction", _frac(f["missed_samples"], f["gyro_steps"]), MISSED_FRACTION_MAX,
          "gyro samples missed / gyro steps")
    below("loss_fraction", _frac(s["lost"], s["received"] + s["lost"]), LOSS_FRACTION_MAX,
          "telemetry packets lost / sent")
    hb = f["heartbeat_gap_max_s"]
    check("heartbeat_gap_max_s", hb, HEARTBEAT_GAP_MAX_S,
          hb is not None and hb <= HEARTBEAT_GAP_MAX_S, "longest HEARTBEAT silence (s)")
    for name, r, what in (("rerun_matched", s["replay_onboard_settings"], "processed samples"),
                          ("raw_replay_matched", s["raw_replay"], "decoded captures")):
        d = r["max_diff_rad"]
        check(name, f"{r['matched']}/{r['of']}", RERUN_DIFF_MAX_RAD,
              r["of"] > 0 and r["matched"] == r["of"] and d is not None
              and d < RERUN_DIFF_MAX_RAD,
              f"re-run ({what}, onboard settings) vs onboard estimates: all matched, max diff "
              f"(rad) {d if d is None else f'{d:.2g}'}")
    t = s["tlog_replay"]
    check("tlog_replay_equal", t["rrd_compare_equal"], True,
          t["same_entities"] and t["rrd_compare_equal"],
          "the tlog replayed into Rerun equals the live recording")
    return out


def failed_checks(s: dict) -> list[str]:
    """One line per failed check of a summary (what ``ads demo`` prints on stderr)."""
    return [f"check failed: {c['name']} = {c['value']!r} (bound {c['bound']!r}): {c['what']}"
            for c in s.get("checks", []) if not c["ok"]]


def _stats(s, filt: str, q_dy) -> dict:
    d = {"filter": filt, "q_dy": q_dy}
    keys = ("sun_max_deg", "sun_rms_deg", "eclipse_max_deg", "eclipse_rms_deg")
    if s is None:
        d.update({k: None for k in keys})
    else:
        sd = s.as_dict()
        d.update({k: sd[k] for k in keys})
        d["rows_sun"], d["rows_eclipse"] = s.sun_n, s.eclipse_n
    return d


def _f(v, fmt="{:8.3f}"):
    return "     n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else fmt.format(v)


def format_summary(s: dict) -> str:
    """The table ``ads demo`` prints."""
    lines = [f"ads demo: '{s['scenario']}' pass, {s['duration_s']:g} s of mission time "
             f"(seed {s['seed']}), flown in {s['wall_s']['flight']:.0f} s, "
             f"analysed in {s['wall_s']['total'] - s['wall_s']['flight']:.0f} s", ""]
    lines.append(f"{'attitude error vs truth (deg)':38s} {'sun max':>8s} {'sun rms':>8s} "
                 f"{'ecl max':>8s} {'ecl rms':>8s}")
    for name, key in (("onboard", "onboard"), ("replay", "replay")):
        d = s[key]
        label = f"{name} ({d['filter']}, Q_dy {d['q_dy']:.2g})"
        lines.append(f"  {label:36s} {_f(d['sun_max_deg'])} {_f(d['sun_rms_deg'])} "
                     f"{_f(d['eclipse_max_deg'])} {_f(d['eclipse_rms_deg'])}")
    r = s["replay_onboard_settings"]
    lines.append("")
    if r["matched"]:
        lines.append(f"re-run with the onboard settings vs onboard estimates: {r['matched']} of "
                     f"{r['of']} matched, max {r['max_diff_rad']:.2g} rad")
    rr = s["raw_replay"]
    if rr["of"]:
        lines.append(f"re-run of the decoded CAN/serial captures vs onboard: {rr['matched']} of "
                     f"{rr['of']} matched, max {rr['max_diff_rad']:.2g} rad")
    lines.append(f"telemetry: {s['sent']} messages sent (by {s['sent_counted_by']}), "
                 f"{s['received']} received, {s['lost']} lost")
    f = s["flight"]
    lines.append(f"flight loop: {f['samples']} samples received, {f['late']} late, "
                 f"{f['missed_samples']} gyro samples missed; first HEARTBEAT "
                 f"{s['wall_s']['first_heartbeat']:.1f} s after start, longest HEARTBEAT gap "
                 f"{_f(f['heartbeat_gap_max_s'], '{:.2f}')} s")
    lines.append(f"telemetry at the ground: at most {f['packets_1s_max']} packets in any 1 s "
                 f"(receive time, the ground's own scheduling included), "
                 f"{f['packets_1s_configured']:g} configured at {s['speed']:g}x")
    t = s["tlog_replay"]
    lines.append(f"tlog replayed into Rerun: {t['replay_entities']} entities, "
                 f"{'the same as' if t['same_entities'] else 'NOT the same as'} the live "
                 f"recording's {t['live_entities']}"
                 + ("" if t["same_entities"] else f" (only live: {t['only_live']}, only replay: "
                                                  f"{t['only_replay']})"))
    lines.append(f"rerun rrd compare live vs replayed: "
                 + ("equal" if t["rrd_compare_equal"] else f"DIFFERENT ({t['rrd_compare']})")
                 + f"; the live .rrd in {t['live_chunks']} chunks")
    ar = s.get("alarms_raised", {})
    lines.append("ground alarms raised (the shipped table): "
                 + (", ".join(f"{k} x{n}" for k, n in ar.items()) if ar else "none"))
    lines.append("")
    bad = [c for c in s.get("checks", []) if not c["ok"]]
    lines.append(f"checks: {len(s.get('checks', [])) - len(bad)} of {len(s.get('checks', []))} "
                 f"passed: " + ("the pass is healthy (ok)" if s["ok"] else "NOT OK"))
    for c in bad:
        lines.append(f"  FAILED {c['name']} = {c['value']!r} (bound {c['bound']!r}): {c['what']}")
    lines.append("")
    for k in ("tlog", "rrd", "rawlog", "truth", "estimates_csv", "replay_rrd", "errors_png",
              "replay_tlog_rrd", "flight_config", "summary"):
        if k in s["files"]:
            lines.append(f"  {k:16s} {s['files'][k]}")
    return "\n".join(lines)
