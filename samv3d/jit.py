"""The one numba switch of samv3d's compiled kernels (``mapping.kernels``, ``viz.splat_kernels``).

``njit`` is ``numba.njit(cache=True, nogil=True)`` where numba imports (an optional extra) and the
identity otherwise, so a kernel module's functions stay plain Python, its numpy reference path is
what runs, and ``HAVE_NUMBA`` tells callers which one they got. Ground floor: imports nothing of
samv3d.
"""

from __future__ import annotations

__all__ = ["HAVE_NUMBA", "njit", "preload"]

try:  # pragma: no cover - exercised where numba is installed
    import numba as _nb

    njit = _nb.njit(cache=True, nogil=True)
    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    HAVE_NUMBA = False

    def njit(f):
        return f


def _names_used(code) -> set:
    """Global names a code object (and the functions, lambdas, comprehensions inside it) reads."""
    out = set(code.co_names)
    for c in code.co_consts:
        if hasattr(c, "co_names"):
            out |= _names_used(c)
    return out


def _entry_kernels(module) -> list:
    """The numba dispatchers of ``module`` that Python calls: those only other kernels of the
    module call are left out (their callers' cached machine code holds them)."""
    from numba.core.registry import CPUDispatcher

    kernels = {n: d for n, d in vars(module).items() if isinstance(d, CPUDispatcher) and getattr(d, "_cache", None) is not None}
    from_kernels, from_python = set(), set()
    for n, obj in vars(module).items():
        if n in kernels:
            from_kernels |= _names_used(kernels[n].py_func.__code__) - {n}
        elif getattr(obj, "__module__", None) == module.__name__ and hasattr(obj, "__code__"):
            from_python |= _names_used(obj.__code__)
        elif isinstance(obj, type) and obj.__module__ == module.__name__:
            for f in vars(obj).values():
                f = getattr(f, "__func__", f)
                if hasattr(f, "__code__"):
                    from_python |= _names_used(f.__code__)
    return [d for n, d in kernels.items() if n not in from_kernels or n in from_python]


def preload(modules, stop=None) -> int:
    """Load the kernels of ``modules`` (module names, imported here) from numba's on-disk cache,
    so that their first calls find them loaded: a fresh process spends ~10 ms per kernel doing
    so, plus numba's start, ~0.3 s. Only the signatures the cache holds are loaded, and nothing
    is compiled (a kernel not in the cache compiles at its first call, as always); the machine
    code is the cache's either way, so results do not depend on whether this ran. ``stop``: a
    ``threading.Event``; once set, no further kernel is loaded. Returns the number loaded.

    Meant for a worker thread while the caller works (``samv3d.pipeline`` runs it beside the
    load and segment stages); it takes numba's compiler lock one kernel at a time. It uses
    numba's cache internals: on any failure it loads nothing more and returns (it is only a head
    start)."""
    if not HAVE_NUMBA:
        return 0
    import importlib

    n = 0
    try:
        from numba.core import sigutils
        from numba.core.compiler_lock import global_compiler_lock

        for name in modules:
            if stop is not None and stop.is_set():
                break
            for d in _entry_kernels(importlib.import_module(name)):
                cache = d._cache
                codegen = d.targetctx.codegen()
                for key in cache._cache_file._load_index():
                    if stop is not None and stop.is_set():
                        return n
                    sig = key[0]
                    if cache._index_key(sig, codegen) != key:  # another architecture / bytecode
                        continue
                    with global_compiler_lock:  # as Dispatcher.compile's cache hit
                        args, _ = sigutils.normalize_signature(sig)
                        if d.overloads.get(tuple(args)) is not None:
                            continue
                        cres = cache.load_overload(sig, d.targetctx)
                        if cres is None:
                            continue
                        if not cres.objectmode:
                            d.targetctx.insert_user_function(cres.entry_point, cres.fndesc, [cres.library])
                        d.add_overload(cres)
                        n += 1
    except Exception:  # pragma: no cover - numba internals moved: the kernels load at first call
        return n
    return n
