"""Monte Carlo campaign machinery: per-run seeds, tasks, and where the tasks run.

A campaign is a list of :class:`Task` objects, each a picklable call of a module-level function
on plain arguments (numbers, tuples, dataclasses), returning plain results. The same list runs

* in this process (``workers=1``, the default and what the tests compare against),
* on ``N`` local processes (``workers=N``: :class:`concurrent.futures.ProcessPoolExecutor`, each
  worker started with single-threaded BLAS), or
* on an existing Dask distributed scheduler (``dask_address="tcp://host:8786"``),

and gives the same numbers every way, because every random draw of a run comes from that run's
own seed and nothing depends on which worker ran it or in what order (STYLE habit 14).

Seeds
-----
Run ``i`` of a campaign with root seed ``root`` uses ``numpy.random.SeedSequence(root).spawn(n)[i]``,
which is the same object as ``SeedSequence(root, spawn_key=(i,))``: archiving ``(root, i)`` (and
the parameters) is enough to re-run any single run alone (:func:`run_seed`). The archive written
by :func:`archive_record` stores entropy and spawn key explicitly so a reader needs no knowledge
of this module.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "RunSeed",
    "spawn_seeds",
    "run_seed",
    "Task",
    "run_tasks",
    "chunks",
    "archive_record",
    "BLAS_THREAD_VARS",
]

# Environment variables that pin the BLAS/OpenMP pools of numpy's backends to one thread.
BLAS_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                    "BLIS_NUM_THREADS", "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")


# --- seeds ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunSeed:
    """The seed of one Monte Carlo run: child ``index`` of ``SeedSequence(root)``."""

    root: int
    index: int

    def sequence(self) -> np.random.SeedSequence:
        return np.random.SeedSequence(self.root, spawn_key=(self.index,))

    def generator(self) -> np.random.Generator:
        return np.random.default_rng(self.sequence())

    def to_dict(self) -> dict:
        s = self.sequence()
        return {"index": self.index, "entropy": int(s.entropy), "spawn_key": list(s.spawn_key)}


def spawn_seeds(root: int, n: int) -> list[RunSeed]:
    """Seeds of runs ``0..n-1``: ``SeedSequence(root).spawn(n)``, as archivable :class:`RunSeed`.

    Raises ``ValueError`` for a negative root or count (bad configuration).
    """
    if root < 0 or n < 0:
        raise ValueError(f"seed root and run count must be >= 0 (got root={root}, n={n})")
    children = np.random.SeedSequence(root).spawn(n)
    seeds = [RunSeed(root, i) for i in range(n)]
    # The identity the archive relies on; cheap, so checked every time.
    for child, seed in zip(children[:1] + children[-1:], seeds[:1] + seeds[-1:]):
        assert child.spawn_key == seed.sequence().spawn_key and child.entropy == root
    return seeds


def run_seed(root: int, index: int) -> np.random.SeedSequence:
    """The seed sequence of run ``index`` of a campaign with root ``root`` (to re-run it alone)."""
    return RunSeed(root, index).sequence()


def chunks(items: Sequence, n_chunks: int) -> list[Sequence]:
    """Split ``items`` into ``n_chunks`` contiguous, nearly equal, non-empty slices."""
    n_chunks = max(1, min(int(n_chunks), len(items)))
    bounds = np.linspace(0, len(items), n_chunks + 1).round().astype(int)
    return [items[a:b] for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


# --- tasks ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Task:
    """One unit of work: ``fn(**kwargs)``, costing about ``cost`` filter-steps (for the progress bar).

    ``fn`` must be a module-level function (picklable by reference) and ``kwargs`` picklable.
    If ``fn`` accepts a ``progress`` keyword it is given a callable ``progress(n_steps)`` when it
    runs in this process, so a single long task still moves the bar.
    """

    fn: Callable[..., Any]
    kwargs: dict = field(default_factory=dict)
    cost: int = 1
    label: str = ""


def _call(task: Task, index: int = -1) -> Any:
    """Run a task in a worker; in a process pool its progress goes back through a queue."""
    q = _WORKER_QUEUE.get("q")
    if q is not None and _accepts_progress(task.fn):
        return task.fn(**task.kwargs, progress=lambda n: q.put((index, n)))
    return task.fn(**task.kwargs)


# The progress queue of a pool worker process (set by the pool initialiser; empty elsewhere).
_WORKER_QUEUE: dict = {}


def _accepts_progress(fn: Callable) -> bool:
    import inspect

    try:
        return "progress" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


def _worker_init(queue=None) -> None:
    """Process-pool initialiser: one BLAS/OpenMP thread per worker.

    The variables are also set in the environment the workers are spawned with (see
    :func:`_single_thread_env`), which is what takes effect for numpy's BLAS (it reads them when
    it is first imported); setting them here covers libraries imported later in the worker.
    """
    for var in BLAS_THREAD_VARS:
        os.environ[var] = "1"
    if queue is not None:
        _WORKER_QUEUE["q"] = queue


@contextlib.contextmanager
def _single_thread_env() -> Iterator[None]:
    """Temporarily set the BLAS thread variables to 1 in this process's environment.

    Workers are started with the ``spawn`` method inside this context, so they import numpy
    fresh with single-threaded BLAS (a forked worker would inherit the parent's already
    initialised thread pool). The parent's own numpy is unaffected: its BLAS read the variables
    at import.
    """
    saved = {var: os.environ.get(var) for var in BLAS_THREAD_VARS}
    try:
        for var in BLAS_THREAD_VARS:
            os.environ[var] = "1"
        yield
    finally:
        for var, value in saved.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value


class _Progress:
    """A tqdm bar on stderr counting filter-steps; a no-op when disabled or tqdm is missing."""

    def __init__(self, total: int, desc: str, enabled: bool):
        self.bar = None
        if enabled:
            try:
                from tqdm import tqdm
            except ImportError:  # the [study] extra is not installed: run without a bar
                tqdm = None
            if tqdm is not None:
                # A terminal gets a live bar; a log file a line every 15 s, not a flood.
                tty = hasattr(sys.stderr, "isatty") and sys.stderr.isatty()
                self.bar = tqdm(total=total, desc=desc, unit="step", unit_scale=True,
                                file=sys.stderr, dynamic_ncols=True, smoothing=0.1,
                                mininterval=0.5 if tty else 15.0, miniters=1)

    def update(self, n: int) -> None:
        if self.bar is not None and n > 0:
            self.bar.update(n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_tasks(tasks: Sequence[Task], *, workers: int = 1, dask_address: str | None = None,
              progress: bool = True, desc: str = "study") -> list[Any]:
    """Run ``tasks`` and return their results in task order.

    Parameters
    ----------
    tasks : sequence of :class:`Task`
    workers : int
        ``1``: in this process. ``N > 1``: a pool of ``N`` local processes (spawned, single-threaded
        BLAS). Ignored when ``dask_address`` is given.
    dask_address : str, optional
        Address of a running ``dask.distributed`` scheduler (``tcp://127.0.0.1:8786``); the tasks
        are submitted there and the results gathered back. The cluster's workers must be able to
        import :mod:`ads` (the same installed version).
    progress : bool
        Show a tqdm bar on stderr, in filter-steps.
    """
    tasks = list(tasks)
    if workers < 1:
        raise ValueError(f"workers must be >= 1 (got {workers})")
    if workers > 1 and len(tasks) > 1 and not dask_address:
        # compile (or load) the filter core once here, so that the spawned workers load it from
        # the cache instead of each compiling it
        from ads.filters import warm_up

        warm_up()
    bar = _Progress(sum(t.cost for t in tasks), desc, progress)
    try:
        if dask_address:
            return _run_dask(tasks, dask_address, bar)
        if workers == 1 or len(tasks) <= 1:
            return _run_here(tasks, bar)
        return _run_pool(tasks, workers, bar)
    finally:
        bar.close()


def _run_here(tasks: list[Task], bar: _Progress) -> list[Any]:
    results = []
    for task in tasks:
        done = [0]

        def step(n: int, done=done) -> None:
            done[0] += n
            bar.update(n)

        if _accepts_progress(task.fn):
            results.append(task.fn(**task.kwargs, progress=step))
        else:
            results.append(task.fn(**task.kwargs))
        bar.update(task.cost - done[0])
    return results


def _run_pool(tasks: list[Task], workers: int, bar: _Progress) -> list[Any]:
    import multiprocessing
    import queue as queue_mod
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    results: list[Any] = [None] * len(tasks)
    reported = [0] * len(tasks)
    ctx = multiprocessing.get_context("spawn")
    progress_q = ctx.Queue()

    def drain() -> None:
        while True:
            try:
                i, n = progress_q.get_nowait()
            except queue_mod.Empty:
                return
            reported[i] += n
            bar.update(n)

    with _single_thread_env(), ProcessPoolExecutor(
            max_workers=min(workers, len(tasks)), mp_context=ctx, initializer=_worker_init,
            initargs=(progress_q,)) as pool:
        futures = {pool.submit(_call, task, i): i for i, task in enumerate(tasks)}
        pending = set(futures)
        while pending:
            done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
            drain()
            for fut in done:
                i = futures[fut]
                results[i] = fut.result()
        drain()
    for i, task in enumerate(tasks):
        bar.update(task.cost - reported[i])
    return results


def _run_dask(tasks: list[Task], address: str, bar: _Progress) -> list[Any]:
    try:
        from distributed import Client, as_completed
    except ImportError as exc:  # pragma: no cover - the [study] extra declares it
        raise RuntimeError("--dask needs the 'distributed' package (pip install "
                           "'cubesat-ads[study]')") from exc
    results: list[Any] = [None] * len(tasks)
    with Client(address, set_as_default=False) as client:
        # pure=False: identical arguments are still separate runs as far as Dask is concerned;
        # reproducibility comes from the seeds inside the arguments, not from Dask's caching.
        futures = [client.submit(_call, task, pure=False, key=f"ads-study-{i}-{time.time_ns()}")
                   for i, task in enumerate(tasks)]
        index = {f.key: i for i, f in enumerate(futures)}
        for fut in as_completed(futures, loop=client.loop):
            i = index[fut.key]
            results[i] = fut.result()
            bar.update(tasks[i].cost)
    return results


# --- archive ----------------------------------------------------------------------------------
def archive_record(*, command: str, params: dict, root_seed: int, n_runs: int,
                   results: Any, timing_s: float | None = None) -> dict:
    """The JSON-able record of a campaign: parameters, seeds, configuration, results.

    Enough to re-run any single run alone: the scenario parameters, the filter tuning, and run
    ``i``'s seed ``SeedSequence(entropy, spawn_key=(i,))``.
    """
    import platform

    import ads

    seeds = spawn_seeds(root_seed, n_runs)
    return {
        "command": command,
        "ads_version": getattr(ads, "__version__", "?"),
        "numpy_version": np.__version__,
        "python": platform.python_version(),
        "params": params,
        "seeds": {"root": root_seed, "rule": "numpy.random.SeedSequence(root).spawn(n_runs)[i]",
                  "runs": [s.to_dict() for s in seeds]},
        "timing_s": timing_s,
        "results": results,
    }
