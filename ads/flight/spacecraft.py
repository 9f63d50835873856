"""The ``[spacecraft]`` table of the configuration, and the one description of a spacecraft and
its sensors that every command reads.

``ads fly``, ``ads estimate --config``, ``ads simulate --config``, ``ads sim --config``,
``ads replay sensors --config`` and ``ads study ... --config`` read the same TOML file
(:mod:`ads.flight.config`); each takes what it uses and accepts the rest. This module holds

* the ``[spacecraft]`` table (:class:`SpacecraftConfig`, parsed by :func:`parse_spacecraft`):
  the full inertia tensor in body axes (products of inertia allowed), mass, size and the
  residual magnetic dipole, checked physical (:func:`ads.config.check_inertia`: symmetric,
  positive definite, the triangle inequalities of a rigid body);
* the conversions of a loaded configuration to the core's vocabulary: :func:`spacecraft_spec`
  (:class:`ads.config.SpacecraftSpec`) and :func:`sensor_suite` (:class:`ads.config.SensorSuite`,
  what the simulator draws its sensors from);
* the description written into a sensor log's header by ``ads simulate`` and ``ads sim``
  (:func:`describe`: ``# config.spacecraft.inertia_kg_m2: [[...]]`` lines, one key a line, each
  value a TOML value), and its reading back (:func:`table_from_meta`), so that ``ads estimate``
  on that log tunes the filter for the sensors and the body that made it.

The table::

    [spacecraft]
    inertia_kg_m2 = [[0.0335, -0.0004, 0.0002],   # kg m^2, body axes; or 3 principal moments
                     [-0.0004, 0.0340, 0.0006],
                     [0.0002, 0.0006, 0.0062]]
    mass_kg = 4.0
    size_m = [0.10, 0.10, 0.34]
    residual_dipole_A_m2 = 0.02                   # simulator's |m|; filter prior per axis
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from ads import config as ads_config

__all__ = ["SpacecraftConfig", "parse_spacecraft", "spacecraft_spec", "sensor_suite",
           "describe", "table_from_meta", "estimator_setup", "META_PREFIX"]

#: prefix of the header lines that carry the description in a sensor log
META_PREFIX = "config."

_SNUSAT = ads_config.SNUSAT1


def _tensor(J) -> tuple:
    return tuple(tuple(float(x) for x in row) for row in ads_config.SpacecraftSpec(J).J)


@dataclass(frozen=True)
class SpacecraftConfig:
    """``[spacecraft]``: the rigid body the filters' dynamics model and the simulator use.

    ``inertia_kg_m2``: the 3x3 inertia tensor about the centre of mass in body axes (kg m^2),
    products of inertia allowed; the TOML may give three principal moments instead.
    ``mass_kg``, ``size_m`` (body x, y, z extents, m). ``residual_dipole_A_m2``: the residual
    magnetic dipole (A m^2): its magnitude in the simulator, the 1-sigma prior per axis of the
    filters that estimate it (``[filter] estimate_dipole``).
    """

    inertia_kg_m2: tuple = _tensor(_SNUSAT.J_kg_m2)
    mass_kg: float = _SNUSAT.mass_kg
    size_m: tuple = tuple(_SNUSAT.size_m)
    residual_dipole_A_m2: float = _SNUSAT.residual_dipole_A_m2


def _num(key: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"[spacecraft] {key} must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"[spacecraft] {key} must be finite, got {v!r}")
    return v


def parse_spacecraft(table: dict | None) -> SpacecraftConfig:
    """The ``[spacecraft]`` table checked and converted; ``ValueError`` naming the key.

    Missing keys keep SNUSAT-1's values (:data:`ads.config.SNUSAT1`); an unknown key, a value of
    the wrong shape or an unphysical inertia tensor is an error.
    """
    if table is None:
        return SpacecraftConfig()
    if not isinstance(table, dict):
        raise ValueError(f"[top level] spacecraft must be a table, got {table!r}")
    known = {f.name for f in fields(SpacecraftConfig)}
    for k in table:
        if k not in known:
            raise ValueError(f"[spacecraft] unknown key {k!r} (known: {', '.join(sorted(known))})")
    kw = {}
    if "inertia_kg_m2" in table:
        raw = table["inertia_kg_m2"]
        if not isinstance(raw, list) or not (
                len(raw) == 3 and (all(not isinstance(x, list) for x in raw)
                                   or all(isinstance(x, list) and len(x) == 3 for x in raw))):
            raise ValueError("[spacecraft] inertia_kg_m2 must be 3 principal moments "
                             "[Ixx, Iyy, Izz] or a 3x3 array [[Ixx, Ixy, Ixz], [Iyx, Iyy, Iyz], "
                             f"[Izx, Izy, Izz]] (kg m^2), got {raw!r}")
        nested = isinstance(raw[0], list)
        vals = ([[_num("inertia_kg_m2", x) for x in row] for row in raw] if nested
                else [_num("inertia_kg_m2", x) for x in raw])
        try:
            J = ads_config.check_inertia(vals)
        except ValueError as exc:
            raise ValueError(f"[spacecraft] inertia_kg_m2 {exc}") from None
        kw["inertia_kg_m2"] = tuple(tuple(float(x) for x in row) for row in J)
    if "mass_kg" in table:
        v = _num("mass_kg", table["mass_kg"])
        if not v > 0:
            raise ValueError(f"[spacecraft] mass_kg = {v!r} out of range (> 0)")
        kw["mass_kg"] = v
    if "size_m" in table:
        raw = table["size_m"]
        if not isinstance(raw, list) or len(raw) != 3:
            raise ValueError(f"[spacecraft] size_m must be 3 lengths [x, y, z] (m), got {raw!r}")
        vals = tuple(_num("size_m", x) for x in raw)
        if min(vals) <= 0:
            raise ValueError(f"[spacecraft] size_m = {list(vals)} out of range (each > 0)")
        kw["size_m"] = vals
    if "residual_dipole_A_m2" in table:
        v = _num("residual_dipole_A_m2", table["residual_dipole_A_m2"])
        if v < 0:
            raise ValueError(f"[spacecraft] residual_dipole_A_m2 = {v!r} out of range (>= 0)")
        kw["residual_dipole_A_m2"] = v
    return SpacecraftConfig(**kw)


def spacecraft_spec(cfg) -> ads_config.SpacecraftSpec:
    """The :class:`ads.config.SpacecraftSpec` of a loaded configuration (or its ``[spacecraft]``)."""
    sc = getattr(cfg, "spacecraft", cfg)
    return ads_config.SpacecraftSpec(J_kg_m2=sc.inertia_kg_m2, mass_kg=sc.mass_kg,
                                     size_m=sc.size_m,
                                     residual_dipole_A_m2=sc.residual_dipole_A_m2)


def sensor_suite(cfg) -> ads_config.SensorSuite:
    """The :class:`ads.config.SensorSuite` of a loaded configuration's ``[sensors.*]``: noise,
    rates, ranges, the sun heads' faces. The gyro's ``rrw_rad_s_sqrt_s`` is kept exactly
    (:func:`ads.config.bias_instability_from_rrw`). Mountings (``q_bs``) are the drivers'
    business: the simulated sensors are body-aligned."""
    s = cfg.sensors
    g = s.gyro
    gyro = ads_config.GyroSpec(
        name=f"{cfg.source} [sensors.gyro]", arw_rad_sqrt_s=g.arw_rad_sqrt_s,
        bias_instability_rad_s=ads_config.bias_instability_from_rrw(g.rrw_rad_s_sqrt_s),
        bias_init_sigma_rad_s=g.bias_init_sigma_rad_s, rate_hz=g.rate_hz, range_rad_s=g.range_rad_s)
    m = s.mag
    mag = ads_config.MagSpec(name=f"{cfg.source} [sensors.mag]", noise_T=m.noise_T,
                             bias_sigma_T=m.bias_sigma_T, rate_hz=m.rate_hz, range_T=m.range_T)
    if s.sun is None:
        sun = ads_config.SUN_DEFAULT
    else:
        sun = ads_config.SunSpec(name=f"{cfg.source} [sensors.sun]", noise_rad=s.sun.noise_rad,
                                 fov_half_angle_rad=s.sun.fov_half_angle_rad,
                                 faces_B=tuple(tuple(h.face_B) for h in s.sun.heads),
                                 rate_hz=s.sun.rate_hz)
    return ads_config.SensorSuite(gyro, mag, sun)


def _toml(v) -> str:
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return repr(float(v))


def describe(spacecraft: ads_config.SpacecraftSpec, suite: ads_config.SensorSuite) -> dict:
    """The description a simulator used, as header lines ``config.TABLE.KEY -> TOML value``.

    The keys are those of the configuration file (``[spacecraft]``, ``[sensors.gyro]``,
    ``[sensors.mag]``, ``[sensors.sun]``), so :func:`table_from_meta` gives back a table that
    the configuration loader reads like a file.
    """
    g, m, s = suite.gyro, suite.mag, suite.sun
    J = spacecraft.J
    items = {
        "spacecraft.inertia_kg_m2": [list(row) for row in J],
        "spacecraft.mass_kg": spacecraft.mass_kg,
        "spacecraft.size_m": list(spacecraft.size_m),
        "spacecraft.residual_dipole_A_m2": spacecraft.residual_dipole_A_m2,
        "sensors.gyro.rate_hz": g.rate_hz,
        "sensors.gyro.arw_rad_sqrt_s": g.arw_rad_sqrt_s,
        "sensors.gyro.rrw_rad_s_sqrt_s": g.rrw_rad_s_sqrt_s,
        "sensors.gyro.bias_init_sigma_rad_s": g.bias_init_sigma_rad_s,
        "sensors.gyro.range_rad_s": g.range_rad_s,
        "sensors.mag.rate_hz": m.rate_hz,
        "sensors.mag.noise_T": m.noise_T,
        "sensors.mag.bias_sigma_T": m.bias_sigma_T,
        "sensors.mag.range_T": m.range_T,
        "sensors.sun.rate_hz": s.rate_hz,
        "sensors.sun.noise_rad": s.noise_rad,
        "sensors.sun.fov_half_angle_rad": s.fov_half_angle_rad,
    }
    return {META_PREFIX + k: _toml(v) for k, v in items.items()}


def table_from_meta(meta: dict) -> dict | None:
    """The nested configuration table of a log header's ``config.*`` lines, or None if it has
    none. ``ValueError`` naming the line's key when a value is not a TOML value."""
    from ads.flight.config import tomllib

    table: dict = {}
    for key, text in meta.items():
        if not key.startswith(META_PREFIX):
            continue
        path = key[len(META_PREFIX):].split(".")
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            raise ValueError(f"header line '# {key}': not a TOML value: {text!r}") from None
        node = table
        for part in path[:-1]:
            node = node.setdefault(part, {})
        node[path[-1]] = value
    return table or None


def estimator_setup(log, rates: dict, *, config=None, grade=None, q_dy=None,
                    consider_mag_bias=None, filter_name=None, options: dict | None = None) -> tuple:
    """How ``ads estimate`` (and replay of a sensor-log CSV) tunes the filter for a log:
    ``(tuning, spacecraft, filter name, grade label, where the description came from)``.

    The description is ``config`` (a configuration file: the flight's own tuning of it,
    :func:`ads.flight.app.filter_tuning`, its [filter] included), else the log header's
    ``config.*`` lines (the sensors and the body, tuned as for a grade by
    :meth:`FilterTuning.from_suite`; Q_dy is a tuning, not in the description: the filters'
    default unless given), else the named ``grade`` (or the log's ``# grade`` line)
    with SNUSAT-1. ``grade``, ``q_dy``, ``consider_mag_bias`` and ``filter_name`` override it
    (None: not given); ``options``: FilterTuning fields set on top (``{"gyro_fdir": True}``).
    ``rates``: the log's sensor rates (Hz), which replace the described ones.
    ``ValueError`` on a bad description, naming the file or the log.
    """
    from dataclasses import replace

    from ads.config import SNUSAT1, suite
    from ads.filters import FilterTuning

    from ads.flight import config as fc
    from ads.flight.app import filter_tuning

    rate_over = [f"sensors.{k}.rate_hz={v!r}" for k, v in rates.items()]
    consider = True if consider_mag_bias is None else consider_mag_bias
    if config:
        # the flight's own tuning of that file ([filter] too), as ads fly and replay build it
        cfg = fc.load(config, rate_over)
        cfg = replace(cfg, filter=replace(cfg.filter, consider_mag_bias=consider))
        tuning = filter_tuning(cfg)
        sun_hz = rates.get("sun")
        if sun_hz and tuning.sun_timeout_s < 1.5 / sun_hz:
            raise ValueError(f"{config}: [sensors.sun] valid_window_s = "
                             f"{tuning.sun_timeout_s:g} s is shorter than 1.5 sun sample "
                             f"intervals of {log.path} ({sun_hz:g} Hz): the filter would leave "
                             f"sun mode between samples; set it to at least {1.5 / sun_hz:g} s")
        described, name = config, cfg.filter.name
    else:
        table = table_from_meta(log.meta)
        if table is None:
            if not grade and log.meta.get("grade") == "custom":
                raise ValueError("the log's '# grade: custom' line says it was made with sensors "
                                 "of a configuration, but its header has no '# config.' lines: "
                                 "give that configuration (--config FILE) or a --grade")
            grade = grade or log.meta.get("grade", "default")
            tuning = FilterTuning.from_suite(suite(grade, **rates), q_dy=q_dy,
                                             consider_mag_bias=consider, **(options or {}))
            return tuning, SNUSAT1, filter_name or "hybrid", grade, f"grade {grade}, SNUSAT-1"
        # the sensors and the body the log was made with; the estimator's own defaults else
        for ov in rate_over:
            fc.apply_override(table, ov)
        cfg = fc.from_dict(table, source=f"{log.path} header")
        tuning = FilterTuning.from_suite(sensor_suite(cfg), q_dy=q_dy,
                                         consider_mag_bias=consider,
                                         dipole_sigma_A_m2=max(
                                             cfg.spacecraft.residual_dipole_A_m2, 1e-9))
        described, name = "the log's header", "hybrid"
    label = "custom"
    if grade:      # the grade's sensor noise replaces the described sensors'
        label = grade
        g = FilterTuning.from_suite(suite(grade, **rates), consider_mag_bias=consider)
        tuning = replace(tuning, **{k: getattr(g, k) for k in (
            "gyro_arw_rad_sqrt_s", "gyro_rrw_rad_s_sqrt_s", "gyro_dyn_sigma_rad_s",
            "sun_sigma_rad", "mag_sigma_T", "mag_bias_sigma_T", "p0_bias_rad_s")})
    if q_dy is not None:
        tuning = replace(tuning, q_dy_rad2_s3=float(q_dy))
    if options:
        tuning = replace(tuning, **options)
    return tuning, spacecraft_spec(cfg), filter_name or name, label, described