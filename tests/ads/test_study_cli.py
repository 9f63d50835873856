"""The study's commands end to end on small grids: outputs, JSON shapes, archive, executors."""

import csv
import json

import numpy as np
import pytest

from ads.cli import main
from ads.rotations import attitude_error_angle
from ads.study import batched as B
from ads.study import orbit, regime, sweep
from ads.study.campaign import RunSeed

# Integration tests: each runs a small campaign end to end (about 40 s of CPU in all).
pytestmark = pytest.mark.slow

SMALL = dict(tau_Nm=[1e-7], q_dy=[1e-9, 1e-3], filters=("dynamics", "conventional", "bias-aided"),
             n_runs=2, seed_root=5, scenario={"name": "paper-1000s", "duration_s": 310.0},
             progress=False)


def test_sweep_cli_outputs_and_json(tmp_path, capsys):
    out = tmp_path / "sw"
    assert main(["study", "sweep", "--runs", "2", "--q-dy", "1e-9,1e-3", "--tau", "1e-7,1e-6",
                 "--duration", "310", "--out", str(out), "--json", "--no-progress"]) == 0
    rec = json.loads(capsys.readouterr().out)
    res = rec["results"]
    assert set(res) == {"dynamics", "conventional", "bias-aided"}
    assert set(res["dynamics"]) == {"1e-07", "1e-06"}
    assert set(res["dynamics"]["1e-07"]) == {"1e-09", "0.001"}
    assert set(res["conventional"]["1e-06"]) == {"none"}
    cell = res["dynamics"]["1e-06"]["0.001"]
    assert cell["n_runs"] == 2 and 0 < cell["rms_deg"] <= cell["max_deg"] < 180
    for name in ("fig6_max_error_vs_qdy.png", "fig7_max_error_vs_tau.png", "table4.md"):
        assert (out / name).stat().st_size > 1000 or name.endswith(".md")
    rows = [r for r in csv.reader(l for l in open(out / "table4.csv") if not l.startswith("#"))]
    assert rows[0] == ["filter", "q_dy", "rms_deg_tau_1e-07", "rms_deg_tau_1e-06"]
    assert len(rows) == 1 + 2 + 1 + 1


def test_any_run_reruns_alone_from_the_archive(tmp_path):
    res = sweep.run_sweep(**SMALL)
    sweep.write_outputs(res, tmp_path, "test")
    rec = json.load(open(tmp_path / "campaign.json"))
    run = rec["seeds"]["runs"][1]
    seq = np.random.SeedSequence(run["entropy"], spawn_key=tuple(run["spawn_key"]))
    scn = dict(rec["params"]["scenario"], tau_Nm=rec["params"]["tau_Nm"][0])
    from ads.sim.truth import simulate_batch
    sim = simulate_batch(B.make_scenario(scn), [seq])
    q_dy = rec["params"]["q_dy"][1]
    consider = rec["params"]["consider_mag_bias"]
    assert consider is True                     # the flight configuration is the default
    q, *_ = B.run_single("dynamics", B.tuning_for(scn, consider_mag_bias=consider,
                                                  q_dy_rad2_s3=q_dy), sim, 0)
    err = np.degrees(attitude_error_angle(sim.q_ib[0], q))
    archived = rec["results"]["per_run"]["dynamics"]["max_deg"][0][1][1]
    assert np.nanmax(err[sim.eclipse[0]]) == pytest.approx(archived, abs=1e-5)


def test_local_workers_and_dask_give_identical_results():
    distributed = pytest.importorskip("distributed")
    here = sweep.run_sweep(**SMALL)
    pool = sweep.run_sweep(**SMALL, workers=2)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  protocol="tcp", host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        remote = sweep.run_sweep(**SMALL, dask_address=cluster.scheduler_address)
    for name in SMALL["filters"]:
        np.testing.assert_array_equal(here.max_deg[name], pool.max_deg[name])
        np.testing.assert_array_equal(here.max_deg[name], remote.max_deg[name])
        np.testing.assert_array_equal(here.rms_deg[name], remote.rms_deg[name])


def test_regime_small_map(tmp_path):
    res = regime.run_regime(n_runs=2, seed_root=3, grades=("default",), taus=(1e-8, 1e-6),
                            eclipses_s=(5.0, 20.0), q_grid=(1e-7, 1e-3), progress=False)
    rows = regime.decide(res)
    assert len(rows) == 4
    for r in rows:
        assert r["winner"] in regime.FILTERS
        assert r["winner_deg"] == min(r[f + "_deg"] for f in regime.FILTERS)
        assert r["dynamics_q_dy"] in (1e-7, 1e-3)
    # A longer eclipse window contains the shorter: its max error cannot be smaller.
    e = res["errors"]["default"]["conventional"]
    assert np.all(e[:, :, 1] >= e[:, :, 0])
    paths = regime.write_outputs(res, rows, tmp_path, "test")
    assert paths["map"].stat().st_size > 5000
    assert "winner" in (tmp_path / "regime.md").read_text()


def test_regime_small_map_with_the_physical_torques(tmp_path):
    """--torques physical: the dipole's strength as the level, the hybrid's options as the
    filters, the residual dipole actually in the truth (a stronger dipole, a larger torque)."""
    res = regime.run_regime(n_runs=2, seed_root=3, grades=("default",), taus=(1e-3, 1e-1),
                            eclipses_s=(5.0, 20.0), q_grid=(1e-9, 2.8e-8), progress=False,
                            torques="physical")
    assert res["filters"] == list(regime.PHYS_FILTERS)
    rows = regime.decide(res)
    assert len(rows) == 4 and all("dipole_A_m2" in r for r in rows)
    for r in rows:
        assert r["winner_deg"] == min(r[f + "_deg"] for f in regime.PHYS_FILTERS)
        assert r["hybrid+dipole_q_dy"] in (1e-9, 2.8e-8)
    paths = regime.write_outputs(res, rows, tmp_path, "test")
    assert "dipole_A_m2 (A m^2)" in (tmp_path / "regime.md").read_text()
    again = regime.decide(regime.from_archive(paths["campaign"]))
    assert [r["winner"] for r in again] == [r["winner"] for r in rows]


def test_the_physical_torques_scale_with_the_dipole_strength():
    from ads.sim.scenarios import get_scenario
    from ads.sim.truth import simulate

    tau = {}
    for d in (1e-3, 1e-1):
        sim = simulate(get_scenario("paper-1000s", disturbance="physical", dipole_A_m2=d,
                                    duration_s=20.0), seed=4, keep_heads=False)
        tau[d] = float(np.median(np.linalg.norm(sim.tau_B, axis=-1)))
    assert 30.0 < tau[1e-1] / tau[1e-3] < 100.0, tau      # dipole dominated at 1e-1


def test_orbit_short(tmp_path):
    out = orbit.orbit_task(seed_root=1, run=0, filters=("conventional", "hybrid"), q_dy=None,
                           grade="default", duration_s=60.0)
    for name in ("conventional", "hybrid"):
        r = out["filters"][name]
        assert r["steps"] == 1200 and 0 <= r["max_deg_sun"] < 30
        assert r["err_deg"].shape == (1200,)
    paths = orbit.write_figures(out, tmp_path)
    assert paths["fig8"].stat().st_size > 5000 and paths["fig9"].stat().st_size > 5000


def test_fused_single_run_equals_batched():
    scn = {"name": "paper-1000s", "tau_Nm": 1e-7, "duration_s": 320.0}
    from ads.sim.truth import simulate_batch
    sim = simulate_batch(B.make_scenario(scn), [RunSeed(4, i).sequence() for i in range(2)])
    out = B.evaluate(scn, 4, range(2), [("fused", (1e-7, 1e2)), ("conventional", (None,))],
                     record=True, sim=sim)
    tu = B.tuning_for(scn, q_dy_rad2_s3=1e-7)
    q1, *_ = B.run_single("fused", tu, sim, 1)
    ok = np.isfinite(q1[:, 0])
    np.testing.assert_allclose(out["fused"]["q_ib"][0, 1][ok], q1[ok], atol=1e-9, rtol=0)
    # With an enormous Q_dy the rate state is free: the fused filter is the conventional MEKF.
    np.testing.assert_allclose(out["fused"]["max_deg"][1], out["conventional"]["max_deg"][0],
                               rtol=1e-6)
