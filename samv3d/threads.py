"""Worker threads for work that releases the GIL (numba ``nogil`` kernels, OpenCV, zlib in
pillow's PNG encoder): how many, and an in-order map over them. Ground floor: imports nothing
of samv3d.

``SAMV3D_THREADS`` sets the number of threads (1: everything on the calling thread); by default
the CPUs this process may use, at most 4. Results never depend on it: each task's result depends
on its own input alone and results come back in input order.
"""

from __future__ import annotations

import os
from collections import deque
from typing import Callable, Iterable, Iterator, TypeVar

__all__ = ["n_threads", "ordered_map"]

T = TypeVar("T")
R = TypeVar("R")


def n_threads() -> int:
    """Worker threads to use: ``SAMV3D_THREADS`` when set, else the usable CPUs, at most 4."""
    env = os.environ.get("SAMV3D_THREADS", "").strip()
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            raise ValueError(f"SAMV3D_THREADS must be a whole number, got {env!r}") from None
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        n = os.cpu_count() or 1
    return max(1, min(4, n))


def ordered_map(fn: Callable[[T], R], items: Iterable[T], workers: int | None = None, ahead: int | None = None) -> Iterator[R]:
    """``map(fn, items)`` on ``workers`` threads (default :func:`n_threads`), results yielded in
    input order, at most ``ahead`` (default ``workers``) tasks running or done but not yet
    taken, so memory holds a few results whatever the number of items. With one worker it is
    the plain ``map``. An exception is raised where its result would have been yielded; the
    tasks not started yet are dropped."""
    workers = n_threads() if workers is None else max(1, int(workers))
    if workers == 1:
        yield from map(fn, items)
        return
    from concurrent.futures import ThreadPoolExecutor

    ahead = workers if ahead is None else max(1, int(ahead))
    pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="samv3d")
    pending: deque = deque()
    try:
        for it in items:
            pending.append(pool.submit(fn, it))
            if len(pending) > ahead:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
    finally:
        for f in pending:
            f.cancel()
        pool.shutdown(wait=True)
