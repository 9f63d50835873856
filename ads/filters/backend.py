"""The two bindings of the one filter core: compiled (Numba) and numpy.

:func:`get` returns a :class:`Backend`: the functions of :mod:`ads.filters.core` bound to one
set of linear-algebra primitives, plus the containers they expect:

* ``"compiled"``: every core function and the loop primitives of :mod:`ads.filters.la_loops`
  jitted together (copies of the functions sharing one globals dict in which every name is its
  jitted version, so that jitted code calls jitted code). State containers are numpy arrays.
* ``"numpy"``: the core functions as they are (they import :mod:`ads.filters.la_numpy`), state
  in Python lists. What a board without Numba wheels runs.

``get()`` picks ``"compiled"`` when Numba imports, else ``"numpy"``; ``ADS_FILTER_BACKEND=numpy``
forces the numpy path (benchmarks, tests, or a board where Numba misbehaves).

Compile cache. Numba's on-disk cache is keyed by the file of each function, so a change in a
file a function only *uses* (the primitives, the layout's constants) would not invalidate it.
The cache therefore lives in a directory named by a fingerprint of every source file the
compiled core is built from: ``$NUMBA_CACHE_DIR/ads-core-<fingerprint>`` when that variable is
set, else the per-user cache directory (``$XDG_CACHE_HOME`` or ``~/.cache``, then
``cubesat-ads/numba``), which is writable even when the package is installed into a read-only
site-packages. :func:`ads.filters.warm_up` compiles (or loads) everything before a flight loop
opens its transports.

Numba's cache is not safe for processes that compile the same functions into it at the same
time (a corrupted entry, then a crash: numba issues #4807 and #10128; seen here as "double
free or corruption" when two studies started together on an empty cache). The first
:func:`get` of the compiled backend in a process therefore compiles or loads every entry point
(:mod:`ads.filters.exercise`) while holding an exclusive lock on ``<cache>/.lock``: one process
compiles and writes, the others wait and then load what it wrote.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import types
from pathlib import Path

__all__ = ["Backend", "get", "available", "cache_dir", "fingerprint"]

_CORE_FILES = ("core.py", "la_loops.py", "layout.py", "backend.py")
_cache: dict = {}
#: the core functions called from Python (the rest are called only by compiled code)
_ENTRY = ("step", "step1", "run_rows", "initialize", "reset_state", "write_row", "retune_fixup")


class Backend:
    """Core functions bound to one primitive set, and container factories for one run or a
    stack of runs."""

    def __init__(self, kind: str, funcs: dict):
        self.kind = kind
        self.compiled = kind == "compiled"
        self.__dict__.update(funcs)

    def __repr__(self) -> str:
        return f"<filter core backend {self.kind}>"


def fingerprint() -> str:
    """Hash of the source files the compiled core is built from (names the cache directory)."""
    h = hashlib.sha256()
    here = Path(__file__).parent
    for name in _CORE_FILES:
        h.update(name.encode())
        h.update((here / name).read_bytes())
    try:
        import numba
        h.update(numba.__version__.encode())
    except ImportError:
        pass
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    """Where the compiled core is cached (module docstring)."""
    base = os.environ.get("NUMBA_CACHE_DIR")
    if base:
        root = Path(base)
    else:
        xdg = os.environ.get("XDG_CACHE_HOME")
        root = (Path(xdg) if xdg else Path.home() / ".cache") / "cubesat-ads" / "numba"
    return root / f"ads-core-{fingerprint()}"


def _core_function_names(core) -> list[str]:
    return [n for n, v in vars(core).items()
            if isinstance(v, types.FunctionType) and v.__module__ == core.__name__]


def _numpy_backend() -> Backend:
    from ads.filters import core

    return Backend("numpy", {n: getattr(core, n) for n in _core_function_names(core)})


def _unliteral_calls(dispatcher):
    """Type calls to ``dispatcher`` from jitted code with plain types.

    By default a call with a constant argument (``la_gain(M, XI, 3)``, ``zero_block(M, XI,
    E_DOMEGA)``) compiles a specialisation for that literal value, and every caller of every
    specialisation again: the core compiled 86 functions instead of about 50 and took twice as
    long. The constants carry no information the generated code needs."""
    from numba.core import types

    orig = dispatcher.get_call_template

    def get_call_template(args, kws):
        return orig(tuple(types.unliteral(a) for a in args),
                    {k: types.unliteral(v) for k, v in kws.items()})

    dispatcher.get_call_template = get_call_template
    return dispatcher


def _compiled_backend() -> Backend:
    import numba

    from ads.filters import core, la_loops

    d = cache_dir()
    try:
        d.mkdir(parents=True, exist_ok=True)
        numba.config.CACHE_DIR = str(d)
        cache = os.access(d, os.W_OK)
    except OSError:
        cache = False       # no writable cache: compile in memory (every process pays it)
    # _nrt=False: no reference counting. The core allocates nothing and returns no array it was
    # not given, so the runtime has nothing to manage; with it, every view (``M[M_P]``) and
    # every call with an array costs an atomic increment and decrement (a fifth of a step).
    # Anything that would need the runtime (an allocation, a returned view) fails to compile.
    opts = dict(cache=cache, nogil=True, error_model="numpy", _nrt=False)
    jit = numba.njit(**opts)
    # functions only called from compiled code need no Python or C wrapper (a sixth less to
    # compile)
    jit_inner = numba.njit(**opts, no_cpython_wrapper=True, no_cfunc_wrapper=True)
    # la_loops.INLINE: helpers inlined into their callers before typing, so that a call with a
    # constant dimension compiles to loops with fixed bounds
    jit_inline = numba.njit(**opts, inline="always", no_cpython_wrapper=True,
                            no_cfunc_wrapper=True)
    g_la = dict(vars(la_loops))
    for name in _core_function_names(la_loops):
        f = getattr(la_loops, name)
        j = jit_inline if name in la_loops.INLINE else jit_inner
        g_la[name] = _unliteral_calls(j(types.FunctionType(f.__code__, g_la, name,
                                                           f.__defaults__)))
    g = dict(vars(core))
    for name in la_loops.__all__:
        g[name] = g_la[name]
    funcs = {}
    for name in _core_function_names(core):
        f = getattr(core, name)
        j = jit if name in _ENTRY else jit_inner
        funcs[name] = g[name] = _unliteral_calls(j(types.FunctionType(f.__code__, g, name,
                                                                      f.__defaults__)))
    return Backend("compiled", funcs)


@contextlib.contextmanager
def _exclusive(d: Path):
    """An exclusive inter-process lock on the cache directory ``d`` (a no-op where there is
    no fcntl or the directory cannot be written)."""
    try:
        import fcntl
        fh = open(d / ".lock", "a+b")
    except (ImportError, OSError):
        yield
        return
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
        fh.close()


def available() -> tuple[str, ...]:
    """The backends that can run here."""
    try:
        import numba  # noqa: F401
        return ("compiled", "numpy")
    except ImportError:
        return ("numpy",)


def get(kind: str | None = None) -> Backend:
    """The backend ``kind`` (``"compiled"`` or ``"numpy"``); None: compiled when Numba is
    installed (and ``ADS_FILTER_BACKEND`` does not say ``numpy``), else numpy."""
    if kind is None:
        kind = os.environ.get("ADS_FILTER_BACKEND") or ("compiled" if "compiled" in available()
                                                        else "numpy")
    if kind not in ("compiled", "numpy"):
        raise ValueError(f"unknown filter backend {kind!r}; known: compiled, numpy")
    b = _cache.get(kind)
    if b is None:
        if kind == "compiled" and "compiled" not in available():
            raise ValueError("the compiled filter backend needs Numba (pip install "
                             "'cubesat-ads[fast]')")
        if kind == "compiled":
            from ads.filters.exercise import exercise

            b = _cache[kind] = _compiled_backend()
            try:
                with _exclusive(cache_dir()):
                    exercise(b)     # every entry point compiled or loaded, under the lock
            except BaseException:
                del _cache[kind]
                raise
        else:
            b = _cache[kind] = _numpy_backend()
    return b
