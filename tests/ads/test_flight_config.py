"""Flight configuration: the shipped example loads; mistakes give errors that say where."""

from __future__ import annotations

import tomllib

import pytest

from ads.flight import config as fc


def _example_table() -> dict:
    return tomllib.loads(fc.example_path().read_text())


def test_shipped_example_is_what_loads_with_no_argument():
    cfg = fc.load()
    assert cfg.source == str(fc.example_path())
    assert cfg.sensors.gyro.rate_hz == 20.0 and cfg.sensors.mag.rate_hz == 10.0
    assert [h.id for h in cfg.sensors.sun.heads] == [0, 1, 2, 3, 4]
    assert cfg.link.url == "udpout:127.0.0.1:14550" and cfg.link.rates_hz.estimate == 10.0
    assert cfg.link.rates_hz.vectors == 10.0
    assert cfg.filter.name == "hybrid" and cfg.uses("can") and cfg.uses("serial")


def test_resolved_config_round_trips_through_toml():
    cfg = fc.load()
    again = fc.from_dict(tomllib.loads(fc.to_toml(cfg)))
    assert again == cfg


@pytest.mark.parametrize("mutate,message", [
    (lambda t: t["link"]["rates_hz"].update(estimat=5), r"\[link.rates_hz\] unknown key 'estimat'"),
    (lambda t: t.update(extra={}), r"\[top level\] unknown key 'extra'"),
    (lambda t: t["filter"].update(q_dy_rad2_s3=-1.0), r"\[filter\] q_dy_rad2_s3 = -1.0 out of range \(> 0\)"),
    (lambda t: t["filter"].update(name="kalman"), r"\[filter\] name = 'kalman' not one of"),
    (lambda t: t["link"].update(sysid=0), r"\[link\] sysid = 0 out of range \(>= 1\)"),
    (lambda t: t["link"].update(sysid="one"), r"\[link\] sysid must be an integer"),
    (lambda t: t["sensors"]["gyro"].update(rate_hz=True), r"\[sensors.gyro\] rate_hz must be a number"),
    (lambda t: t["sensors"]["gyro"].update(q_bs=[1, 0, 0]), r"q_bs must have 4 numbers"),
    (lambda t: t["sensors"]["gyro"].update(q_bs=[2, 0, 0, 0]), r"not a unit quaternion"),
    (lambda t: t["sensors"].pop("gyro"), r"no sensor of kind 'gyro'"),
    (lambda t: t["sensors"].pop("mag"), r"no sensor of kind 'mag'"),
    (lambda t: t["sensors"]["sun"]["heads"][1].update(idx=3), r"\[sensors.sun.heads\[1\]\] unknown key 'idx'"),
    (lambda t: t["sensors"]["sun"]["heads"][1].update(id=0), r"head ids repeat"),
    (lambda t: t["sensors"]["mag"].update(can_id=256), r"CAN id 0x100 used by gyro and mag"),
    (lambda t: t["log"].update(flush_interval_s=5.0), r"\[log\] flush_interval_s = 5.0 out of range"),
    (lambda t: t["link"]["rates_hz"].update(status=20.0), r"status = 20.0 faster than estimate"),
    (lambda t: t["link"]["rates_hz"].update(vectors=20.0), r"vectors = 20.0 faster than estimate"),
    (lambda t: t["link"]["rates_hz"].update(vectors=0.0), r"\[link.rates_hz\] vectors = 0.0 out of range \(> 0\)"),
])
def test_mistakes_name_table_and_key(mutate, message):
    table = _example_table()
    mutate(table)
    with pytest.raises(fc.ConfigError, match=message) as exc:
        fc.from_dict(table, source="flight.toml")
    assert str(exc.value).startswith("flight.toml: ")


def test_overrides_and_file_errors(tmp_path):
    cfg = fc.load(overrides=["link.url=udpout:127.0.0.1:15000", "link.sysid=7",
                             'filter.name="conventional"'])
    assert cfg.link.url == "udpout:127.0.0.1:15000" and cfg.link.sysid == 7
    assert cfg.filter.name == "conventional"
    bad = tmp_path / "bad.toml"
    bad.write_text("[link\nurl = 3\n")
    with pytest.raises(fc.ConfigError, match="bad.toml: not valid TOML"):
        fc.load(bad)
    with pytest.raises(fc.ConfigError, match="cannot read"):
        fc.load(tmp_path / "missing.toml")
    with pytest.raises(fc.ConfigError, match="expected KEY.PATH=VALUE"):
        fc.load(overrides=["novalue"])
    with pytest.raises(fc.ConfigError, match=r"\[link\] unknown key 'ur'"):
        fc.load(overrides=["link.ur=x"])


def test_config_is_frozen():
    cfg = fc.load()
    with pytest.raises(Exception):
        cfg.link.sysid = 3  # type: ignore[misc]
