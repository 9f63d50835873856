"""One description of the spacecraft and its sensors: the [spacecraft] table, its checks, and the
same file read by `ads simulate`, `ads estimate` (and a log header that carries it)."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from ads.cli import main
from ads.flight import config as fc
from ads.flight.spacecraft import (describe, parse_spacecraft, sensor_suite, spacecraft_spec,
                                   table_from_meta)
from ads.sensorlog import LogWriter, read_log

REPO = Path(__file__).resolve().parents[2]
EXAMPLE_3U = REPO / "docs" / "examples" / "cubesat-3u.toml"


def load_text(tmp_path, text, name="c.toml"):
    p = tmp_path / name
    p.write_text(text)
    return fc.load(p)


def test_the_3u_example_loads_with_its_products_of_inertia():
    cfg = fc.load(EXAMPLE_3U)
    J = spacecraft_spec(cfg).J
    assert J[1, 2] == pytest.approx(0.005405) and J[2, 1] == pytest.approx(0.005405)
    assert cfg.spacecraft.mass_kg == 4.0 and cfg.spacecraft.residual_dipole_A_m2 == 0.02
    s = sensor_suite(cfg)
    assert s.gyro.rrw_rad_s_sqrt_s == pytest.approx(1.3295e-06, rel=1e-12)
    assert s.gyro.rate_hz == 10.0 and s.mag.rate_hz == 5.0
    assert len(s.sun.faces_B) == 5 and (0.0, 0.0, -1.0) not in s.sun.faces_B
    # the other tables keep the shipped defaults
    assert cfg.link == fc.load().link


def test_principal_moments_are_accepted_and_the_default_is_snusat(tmp_path):
    from ads.config import SNUSAT1

    assert np.array_equal(spacecraft_spec(fc.load()).J, SNUSAT1.J)
    base = fc.tomllib.loads(fc.example_path().read_text())
    base["spacecraft"] = {"inertia_kg_m2": [0.03, 0.03, 0.01]}
    cfg = fc.from_dict(base)
    assert cfg.spacecraft.mass_kg == SNUSAT1.mass_kg
    assert np.array_equal(spacecraft_spec(cfg).J, np.diag([0.03, 0.03, 0.01]))


@pytest.mark.parametrize("table, message", [
    ({"inertia_kg_m2": [[0.04, 0.001, 0], [0.0, 0.04, 0], [0, 0, 0.007]]},
     "[spacecraft] inertia_kg_m2 is not symmetric: J[0][1] = 0.001 but J[1][0] = 0"),
    ({"inertia_kg_m2": [[0.01, 0.02, 0], [0.02, 0.01, 0], [0, 0, 0.01]]},
     "[spacecraft] inertia_kg_m2 is not positive definite"),
    ({"inertia_kg_m2": [0.001, 0.002, 0.004]},
     "[spacecraft] inertia_kg_m2 breaks the triangle inequality of a rigid body"),
    ({"inertia_kg_m2": [[0.01, 0.0], [0.0, 0.01]]}, "[spacecraft] inertia_kg_m2 must be 3"),
    ({"inertia_kg_m2": [0.01, "a", 0.01]}, "[spacecraft] inertia_kg_m2 must be a number"),
    ({"mass_kg": 0}, "[spacecraft] mass_kg = 0.0 out of range (> 0)"),
    ({"size_m": [0.1, 0.1]}, "[spacecraft] size_m must be 3 lengths"),
    ({"residual_dipole_A_m2": -1e-3}, "[spacecraft] residual_dipole_A_m2 = -0.001 out of range"),
    ({"inertia": [0.01, 0.01, 0.01]}, "[spacecraft] unknown key 'inertia' (known: inertia_kg_m2,"),
])
def test_bad_spacecraft_tables_name_the_key(table, message):
    with pytest.raises(ValueError) as exc:
        parse_spacecraft(table)
    assert message in str(exc.value)
    # and through the loader, with the file's name in front
    base = fc.tomllib.loads(fc.example_path().read_text())
    base["spacecraft"] = table
    with pytest.raises(fc.ConfigError) as exc:
        fc.from_dict(base, source="mine.toml")
    assert str(exc.value).startswith("mine.toml: " + message[:20])


def test_set_override_and_to_toml_round_trip(tmp_path):
    cfg = fc.load(EXAMPLE_3U, ["spacecraft.mass_kg=5.5", "filter.estimate_dipole=true"])
    assert cfg.spacecraft.mass_kg == 5.5 and cfg.filter.estimate_dipole
    again = load_text(tmp_path, fc.to_toml(cfg))
    assert again.spacecraft == cfg.spacecraft
    assert again.sensors == cfg.sensors and again.filter == cfg.filter


def test_the_flight_tuning_carries_the_dipole_prior():
    from ads.flight.app import filter_tuning

    t = filter_tuning(fc.load(EXAMPLE_3U, ["filter.estimate_dipole=true"]))
    assert t.estimate_dipole and t.dipole_sigma_A_m2 == 0.02


def test_description_round_trips_through_a_log_header(tmp_path):
    cfg = fc.load(EXAMPLE_3U)
    meta = describe(spacecraft_spec(cfg), sensor_suite(cfg))
    with LogWriter(tmp_path / "x.csv", meta={"generator": "test", **meta}) as w:
        w.write(np.zeros(1), gyro_B=np.zeros((1, 3)))
    back = fc.from_dict(table_from_meta(read_log(tmp_path / "x.csv").meta), source="header")
    np.testing.assert_array_equal(spacecraft_spec(back).J, spacecraft_spec(cfg).J)
    a, b = sensor_suite(back), sensor_suite(cfg)
    for k in ("arw_rad_sqrt_s", "rrw_rad_s_sqrt_s", "bias_init_sigma_rad_s", "rate_hz"):
        assert getattr(a.gyro, k) == pytest.approx(getattr(b.gyro, k), rel=1e-12)
    assert a.mag.noise_T == b.mag.noise_T and a.sun.noise_rad == b.sun.noise_rad
    with pytest.raises(ValueError, match="config.spacecraft.mass_kg"):
        table_from_meta({"config.spacecraft.mass_kg": "4 kg"})


@pytest.fixture(scope="module")
def log_3u(tmp_path_factory):
    """A 3U orbit log from `ads simulate --config`, past the first eclipse entry."""
    d = tmp_path_factory.mktemp("own")
    out = d / "3u.csv"
    assert main(["simulate", "--scenario", "pass", "--config", str(EXAMPLE_3U), "--duration", "420",
                 "--seed", "3", "--out", str(out), "--quiet"]) == 0
    return out


def test_simulate_writes_the_description_it_used(log_3u):
    log = read_log(log_3u)
    assert log.meta["grade"] == "custom"
    assert log.meta["rates_hz"] == "gyro=10 mag=5 sun=5"
    J = json.loads(log.meta["config.spacecraft.inertia_kg_m2"])
    assert J[1][2] == 0.005405
    assert float(log.meta["config.sensors.mag.noise_T"]) == 1.5e-07


def run_json(capsys, *argv):
    assert main(["estimate", *map(str, argv), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_estimate_uses_the_header_then_the_config_then_the_flags(log_3u, tmp_path, capsys):
    own = run_json(capsys, log_3u)
    assert own["described_by"] == "the log's header"
    assert own["inertia_kg_m2"][1][2] == 0.005405
    assert own["tuning_check"]["fits"], own["tuning_check"]
    # --config wins over the header: SNUSAT-1 and the shipped sensors from flight.toml
    shipped = run_json(capsys, log_3u, "--config", fc.example_path())
    assert shipped["described_by"] == str(fc.example_path())
    assert shipped["inertia_kg_m2"] == [[0.003, 0, 0], [0, 0.007, 0], [0, 0, 0.008]]
    # flags win over the file
    flagged = run_json(capsys, log_3u, "--config", EXAMPLE_3U, "--q-dy", "3e-9", "--filter",
                       "dynamics")
    assert flagged["q_dy"] == 3e-9 and flagged["filter"] == "dynamics"
    assert run_json(capsys, log_3u, "--config", EXAMPLE_3U)["q_dy"] == 8.1e-9


def test_estimate_warns_when_the_tuning_does_not_fit(log_3u, tmp_path, capsys):
    """Specs 3x too small (the other simulator's sensors are noisier than the config says):
    the NIS stays above its band and the output says so; the right specs do not warn."""
    text = EXAMPLE_3U.read_text()
    small = (text.replace("arw_rad_sqrt_s = 7.2722e-05", "arw_rad_sqrt_s = 2.4241e-05")
             .replace("noise_T = 1.5e-07", "noise_T = 5.0e-08")
             .replace("noise_rad = 8.7266e-03", "noise_rad = 2.9089e-03"))
    assert small != text
    (tmp_path / "small.toml").write_text(small)
    assert main(["estimate", str(log_3u), "--config", str(tmp_path / "small.toml")]) == 0
    out = capsys.readouterr().out
    assert "WARNING: the tuning does not fit the data" in out
    assert "too small for this data" in out and "ads tune allan" in out
    assert main(["estimate", str(log_3u), "--config", str(EXAMPLE_3U)]) == 0
    assert "WARNING" not in capsys.readouterr().out


def test_estimate_adaptive_reports_the_levels_to_put_in_the_configuration(log_3u, tmp_path,
                                                                          capsys):
    """The same specs 3x too small with ``--adaptive``: the tuning check fits, and the noise
    levels in use at the end are the file's own (the sun's below it: two heads seeing the sun
    at once are averaged), printed as the configuration's keys. On 420 s the rate random walk
    is not measured yet (from 900 s on), so it stays as configured."""
    text = EXAMPLE_3U.read_text()
    small = (text.replace("arw_rad_sqrt_s = 7.2722e-05", "arw_rad_sqrt_s = 2.4241e-05")
             .replace("noise_T = 1.5e-07", "noise_T = 5.0e-08")
             .replace("noise_rad = 8.7266e-03", "noise_rad = 2.9089e-03"))
    (tmp_path / "small.toml").write_text(small)
    args = ["estimate", str(log_3u), "--config", str(tmp_path / "small.toml"), "--adaptive",
            "--estimate-mag-bias"]
    assert main(args + ["--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    got = res["adapted"]
    assert got["sensors.mag.noise_T"] == pytest.approx(1.5e-07, rel=0.1)
    assert got["sensors.gyro.arw_rad_sqrt_s"] == pytest.approx(7.2722e-05, rel=0.1)
    assert 0.7 * 8.7266e-03 < got["sensors.sun.noise_rad"] < 1.05 * 8.7266e-03
    assert got["sensors.gyro.rrw_rad_s_sqrt_s"] == pytest.approx(1.3295e-06, rel=1e-9)
    assert res["tuning_check"] is not None
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "WARNING" not in out and "magnetometer bias estimated, noise adaptive" in out
    assert "sensors.mag.noise_T = 1." in out


def test_estimate_config_errors_name_the_key(log_3u, tmp_path, capsys):
    bad = EXAMPLE_3U.read_text().replace("rate_hz = 10.0", "rate_hz = 10.0\narw = 1e-4")
    (tmp_path / "bad.toml").write_text(bad)
    assert main(["estimate", str(log_3u), "--config", str(tmp_path / "bad.toml")]) == 2
    out = capsys.readouterr().err
    assert "[sensors.gyro] unknown key 'arw'" in out and str(tmp_path / "bad.toml") in out
    # keys estimate does not use are accepted: the whole flight file (link, loop, log ...)
    assert main(["estimate", str(log_3u), "--config", str(fc.example_path())]) == 0


def test_estimate_refuses_a_sun_window_shorter_than_the_log_s_sun_interval(tmp_path, capsys):
    out = tmp_path / "p.csv"
    assert main(["simulate", "--scenario", "paper-1000s", "--duration", "60", "--out", str(out),
                 "--quiet"]) == 0
    assert main(["estimate", str(out), "--config", str(fc.example_path())]) == 2
    assert "[sensors.sun] valid_window_s = 0.5 s is shorter than 1.5 sun sample intervals" in \
        capsys.readouterr().err
    fixed = fc.example_path().read_text().replace("valid_window_s = 0.5", "valid_window_s = 2.0")
    (tmp_path / "f.toml").write_text(fixed)
    assert main(["estimate", str(out), "--config", str(tmp_path / "f.toml")]) == 0


def test_sim_heads_of_the_configuration_and_its_description_in_the_truth_log(tmp_path, capsys):
    """`ads sim --config`: the heads are the file's (rates, five sun heads), and the truth log
    (a sensor log of the contract) carries the description `ads estimate` then uses."""
    truth = tmp_path / "truth.csv"
    assert main(["sim", "--scenario", "orbit", "--config", str(EXAMPLE_3U), "--duration", "30",
                 "--speed", "max", "--can", "virtual:t12_cfg", "--truth", str(truth),
                 "--quiet"]) == 0
    log = read_log(truth)
    assert log.meta["layout"] == "gyro0@10Hz mag0@5Hz sun0@5Hz sun1@5Hz sun2@5Hz sun3@5Hz sun4@5Hz"
    assert json.loads(log.meta["config.spacecraft.inertia_kg_m2"])[0][2] == 0.001224
    res = run_json(capsys, truth)
    assert res["described_by"] == "the log's header" and res["inertia_kg_m2"][0][2] == 0.001224


def test_study_takes_the_configuration_as_plain_scenario_data():
    """`ads study orbit|sweep --config`: the description rides in the campaign's (JSON)
    parameters and makes the same Scenario."""
    import argparse
    import dataclasses

    from ads.commands.study import _scenario_extra
    from ads.study import batched
    from ads.study.orbit import orbit_task

    args = argparse.Namespace(config=str(EXAMPLE_3U), study="orbit", q_dy=None)
    _scenario_extra(args)
    assert args.q_dy == 8.1e-9
    extra = json.loads(json.dumps(args.scenario_extra))          # through the archive
    scn = batched.make_scenario({"name": "orbit", **extra})
    cfg = fc.load(EXAMPLE_3U)
    assert scn.spacecraft == spacecraft_spec(cfg)
    assert dataclasses.asdict(scn.sensor_suite()) == dataclasses.asdict(sensor_suite(cfg))
    assert batched.tuning_for({"name": "orbit", **extra}).mag_sigma_T == pytest.approx(
        float(np.hypot(1.5e-7, 3e-7)))
    out = orbit_task(2016, 0, ("hybrid",), args.q_dy, "default", keep_series=False,
                     duration_s=60.0, scenario_extra=extra)
    assert out["filters"]["hybrid"]["steps"] == 600                # 10 Hz: the file's gyro


def test_the_configured_tensor_is_the_filters_dynamics_model(log_3u, tmp_path, capsys):
    """Through the eclipse of the 3U's pass the hybrid runs on its rate model: with the 3U's
    tensor it holds the attitude, with SNUSAT-1's diagonal J (same sensors) it is lost."""
    text = EXAMPLE_3U.read_text()
    i, j = text.index("inertia_kg_m2"), text.index("mass_kg")
    (tmp_path / "wrong_j.toml").write_text(text[:i] + "inertia_kg_m2 = [0.003, 0.007, 0.008]\n"
                                           + text[j:])
    right = run_json(capsys, log_3u, "--config", EXAMPLE_3U)
    wrong = run_json(capsys, log_3u, "--config", tmp_path / "wrong_j.toml")
    assert right["inertia_kg_m2"][1][2] == 0.005405 and wrong["inertia_kg_m2"][1][2] == 0
    assert right["max_deg_sun_invalid"] < 3.0                 # 0.82 deg when written
    assert wrong["max_deg_sun_invalid"] > 10 * right["max_deg_sun_invalid"]   # 179 deg
