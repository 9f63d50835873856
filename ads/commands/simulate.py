"""Simulate a scenario and write a sensor log (CSV contract, docs/conventions.md) with truth.

The log has one row per gyro sample; magnetometer and sun cells are empty on rows without a
sample of that sensor (and sun cells when no head sees the sun). Columns: the measurements, the
references ``sun_ref_*``/``mag_ref_*`` (ECI), the truth ``q_*``, ``w_*``, ``eclipse``, the known
control torque ``tau_*`` only when the scenario has one, and two extra truth groups that the
contract's readers ignore: ``bias_*`` (true gyro bias, rad/s) and ``tau_d_*`` (true disturbance
torque, N m). The resolved scenario (epoch, orbit, seed, grade, rates, models) is written as
``#`` comment lines at the top. Rows are written and flushed every 100 s of simulated time.

Scenarios: paper-1000s, orbit, pass (see ``ads.sim.scenarios``).

With --config FILE (the TOML of ``ads fly``, docs/your-spacecraft.md) the spacecraft
(``[spacecraft]``: inertia tensor with products of inertia, residual dipole) and the sensors
(``[sensors.*]``: noise, rates, sun heads) are that file's instead of SNUSAT-1 and --grade; the
other tables are accepted and unused. Flags override the file (--gyro-hz, --mag-hz, --sun-hz,
--grade). The description used is written into the log's header as ``# config.TABLE.KEY:
VALUE`` lines, which ``ads estimate`` reads when it is given no --config.
"""

from __future__ import annotations

HELP = "simulate a scenario and write a sensor log CSV with truth and reference columns"


def add_arguments(p) -> None:
    p.add_argument("--scenario", default="paper-1000s",
                   help="paper-1000s | orbit | pass (default paper-1000s)")
    p.add_argument("--tau", type=float, default=None,
                   help="disturbance sinusoid amplitude, N m (paper-1000s; default 5e-7)")
    p.add_argument("--seed", type=int, default=1, help="run seed (default 1)")
    p.add_argument("--duration", type=float, default=None, help="duration, s (scenario default)")
    p.add_argument("--grade", default=None, help="sensor grade from ads.config.GRADES "
                                                 "(default, low-cost, tactical)")
    p.add_argument("--gyro-hz", type=float, default=None, help="gyro rate, Hz (base grid)")
    p.add_argument("--mag-hz", type=float, default=None, help="magnetometer rate, Hz")
    p.add_argument("--sun-hz", type=float, default=None, help="sun sensor rate, Hz")
    p.add_argument("--epoch", default=None, help="UTC epoch, ISO 8601 (e.g. 2025-03-20T12:00:00Z)")
    p.add_argument("--tle", default=None, metavar="FILE",
                   help="propagate this two-line element set with SGP4 instead of the Keplerian "
                        "orbit (the file's lines starting '1 ' and '2 '; give --epoch near its epoch)")
    p.add_argument("--field", default=None, help="igrf | tilted-dipole | dipole")
    p.add_argument("--disturbance", default=None, help="sinusoid | physical | none")
    p.add_argument("--control", default=None, metavar="TX,TY,TZ",
                   help="known constant control torque, N m, body (written to the tau_* columns)")
    p.add_argument("--config", metavar="FILE", default=None,
                   help="configuration file (the TOML of ads fly): its [spacecraft] and "
                        "[sensors.*] replace SNUSAT-1 and the grade")
    p.add_argument("--out", required=True, help="output CSV path")
    p.add_argument("--quiet", action="store_true", help="print nothing on success")


def _read_tle(path: str) -> tuple[str, str]:
    with open(path, encoding="utf-8") as f:
        lines = [ln.rstrip() for ln in f]
    l1 = [ln for ln in lines if ln.startswith("1 ")]
    l2 = [ln for ln in lines if ln.startswith("2 ")]
    if not l1 or not l2:
        raise ValueError(f"{path}: no two-line element set (lines starting '1 ' and '2 ')")
    return l1[0], l2[0]


def run(args) -> int:
    import numpy as np

    from ads.models.environment import parse_epoch
    from ads.sensorlog import LogWriter
    from ads.sim.scenarios import get_scenario
    from ads.sim.truth import iter_chunks

    try:
        tle = _read_tle(args.tle) if args.tle else None
        control = None
        if args.control:
            control = tuple(float(x) for x in args.control.split(","))
            if len(control) != 3:
                raise ValueError(f"--control needs three comma-separated values, got {args.control!r}")
        described = described_scenario(args)
        scn = get_scenario(args.scenario, tau_Nm=args.tau, duration_s=args.duration, tle=tle,
                           field=args.field, disturbance=args.disturbance, control_Nm=control,
                           epoch=parse_epoch(args.epoch) if args.epoch else None, **described)
    except (ValueError, OSError) as exc:
        print(f"ads simulate: {exc}")
        return 2
    control = any(c != 0.0 for c in scn.control_Nm)
    groups = ["sun_I", "mag_I", "q_ib", "omega_B", "eclipse"] + (["tau_B"] if control else [])
    extra = ["bias_x", "bias_y", "bias_z", "tau_d_x", "tau_d_y", "tau_d_z"]
    meta = {"generator": "ads simulate", **scn.meta(args.seed),
            "frame": "ECI = true equator/equinox of date (TEME-like); body; q_ib body->ECI",
            **description_meta(scn, args.config)}
    rows = 0
    ecl = 0
    with LogWriter(args.out, groups=groups, meta=meta, extra=extra) as w:
        for c in iter_chunks(scn, [args.seed], chunk_s=100.0):
            K = c["t"].shape[0]
            cols = {
                "gyro_B": c["gyro_B"][0], "mag_B": c["mag_B"][0], "sun_B": c["sun_B"][0],
                "sun_I": c["sun_I"], "mag_I": c["mag_I"], "q_ib": c["q_ib"][0],
                "omega_B": c["omega_B"][0], "eclipse": c["eclipse"].astype(float),
                "tau_B": np.broadcast_to(np.asarray(scn.control_Nm, dtype=float), (K, 3)),
            }
            for i, a in enumerate("xyz"):
                cols[f"bias_{a}"] = c["bias_B"][0][:, i]
                cols[f"tau_d_{a}"] = c["tau_B"][0][:, i]
            w.write(c["t"], **cols)
            rows += K
            ecl += int(c["eclipse"].sum())
    if not args.quiet:
        print(f"wrote {args.out}: scenario {scn.name}, seed {args.seed}, {rows} rows, "
              f"{scn.duration_s:g} s, sun invalid (eclipse) {100.0 * ecl / max(rows, 1):.1f} % of rows")
    return 0


def described_scenario(args) -> dict:
    """Scenario overrides from --config FILE (spacecraft, sensors, rates) and the flags
    (``--grade``, ``--gyro-hz``, ``--mag-hz``, ``--sun-hz``), flags winning; shared by
    ``ads simulate`` and ``ads sim``."""
    over = {"grade": getattr(args, "grade", None), "gyro_hz": getattr(args, "gyro_hz", None),
            "mag_hz": getattr(args, "mag_hz", None), "sun_hz": getattr(args, "sun_hz", None)}
    if getattr(args, "config", None):
        from ads.flight import config as fc
        from ads.flight.spacecraft import sensor_suite, spacecraft_spec

        cfg = fc.load(args.config)
        suite = sensor_suite(cfg)
        over["spacecraft"] = spacecraft_spec(cfg)
        if over["grade"] is None:       # --grade replaces the file's sensors
            over["sensors"] = suite
        for k in ("gyro", "mag", "sun"):
            if over[f"{k}_hz"] is None and (k != "sun" or cfg.sensors.sun is not None):
                over[f"{k}_hz"] = getattr(suite, k).rate_hz
    return over


def description_meta(scn, config_path=None) -> dict:
    """The header lines of the description a scenario used (``ads.flight.spacecraft.describe``)."""
    from ads.flight.spacecraft import describe

    from dataclasses import replace

    meta = {"config_source": config_path} if config_path else {}
    body = replace(scn.spacecraft, residual_dipole_A_m2=scn.dipole_A_m2)   # the one simulated
    meta.update(describe(body, scn.sensor_suite()))
    return meta
