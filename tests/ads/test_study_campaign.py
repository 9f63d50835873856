"""Campaign machinery: seeds that re-run alone, chunking, and the same results on every executor."""

import argparse
import json

import numpy as np
import pytest

from ads.cli import main
from ads.commands.study import parse_float_list
from ads.study import campaign as c


def draw(seed_root: int, indices: tuple, n: int = 5) -> np.ndarray:
    """A stand-in task: each run draws from its own seed, nothing else."""
    return np.stack([c.RunSeed(seed_root, i).generator().normal(size=n) for i in indices])


def test_seed_of_one_run_equals_its_spawned_child():
    children = np.random.SeedSequence(77).spawn(10)
    seeds = c.spawn_seeds(77, 10)
    for i in (0, 3, 9):
        a = np.random.default_rng(children[i]).random(4)
        b = seeds[i].generator().random(4)
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(np.random.default_rng(c.run_seed(77, i)).random(4), a)
    rec = seeds[3].to_dict()
    again = np.random.SeedSequence(rec["entropy"], spawn_key=tuple(rec["spawn_key"]))
    np.testing.assert_array_equal(np.random.default_rng(again).random(4),
                                  np.random.default_rng(children[3]).random(4))
    # Different runs really differ.
    assert not np.allclose(seeds[0].generator().random(4), seeds[1].generator().random(4))


def test_bad_seed_configuration_raises():
    with pytest.raises(ValueError, match="seed root"):
        c.spawn_seeds(-1, 3)
    with pytest.raises(ValueError, match="workers"):
        c.run_tasks([], workers=0)


def test_chunks_cover_everything_once():
    items = tuple(range(11))
    parts = c.chunks(items, 4)
    assert len(parts) == 4 and sum(parts, ()) == items
    assert max(map(len, parts)) - min(map(len, parts)) <= 1
    assert c.chunks(items, 50) == [(i,) for i in items]
    assert c.chunks((), 3) == []


def _tasks():
    return [c.Task(draw, {"seed_root": 5, "indices": ix}, cost=len(ix))
            for ix in c.chunks(tuple(range(7)), 3)]


def test_process_pool_gives_the_in_process_results():
    here = np.concatenate(c.run_tasks(_tasks(), progress=False))
    pool = np.concatenate(c.run_tasks(_tasks(), workers=2, progress=False))
    np.testing.assert_array_equal(here, pool)
    np.testing.assert_array_equal(here, draw(5, tuple(range(7))))


def test_dask_local_cluster_gives_the_in_process_results():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  protocol="tcp", host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        remote = np.concatenate(c.run_tasks(_tasks(), dask_address=cluster.scheduler_address,
                                            progress=False))
    np.testing.assert_array_equal(remote, np.concatenate(c.run_tasks(_tasks(), progress=False)))


def test_progress_callback_is_offered_in_process(capsys):
    seen = []

    def counted(n, progress=None):
        for _ in range(n):
            progress(1)
            seen.append(1)
        return n

    assert c.run_tasks([c.Task(counted, {"n": 3}, cost=3)], progress=True) == [3]
    assert len(seen) == 3
    assert "study" in capsys.readouterr().err  # the bar is on stderr


def test_float_list_parsing():
    v = parse_float_list("1e-11:1e-1:11")
    assert len(v) == 11 and v[0] == pytest.approx(1e-11) and v[-1] == pytest.approx(1e-1)
    np.testing.assert_allclose(np.diff(np.log10(v)), 1.0)
    assert parse_float_list("1e-7,5e-7,1e-6") == [1e-7, 5e-7, 1e-6]
    for bad in ("", "a,b", "1:2", "-1:1:3", "1e-3:1:0"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_float_list(bad)


def test_table3_json(capsys):
    assert main(["study", "table3", "--json"]) == 0
    rec = json.loads(capsys.readouterr().out)
    assert set(rec) == {"gravity_gradient", "solar_pressure", "magnetic", "aerodynamic", "total"}
    for v in rec.values():
        assert v["computed"] > 0 and v["paper"] > 0 and v["note"]
    assert rec["magnetic"]["paper"] == pytest.approx(4.93e-7)
    assert rec["aerodynamic"]["computed"] == pytest.approx(rec["aerodynamic"]["paper"] / 2, rel=0.01)


