"""Host threads for numpy work that releases the GIL but runs on one core (numpy's element-wise
steps, its FFT): the cores this process may use, and one thread pool per purpose and process."""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

_pools: dict[str, tuple[int, ThreadPoolExecutor]] = {}


def cpu_workers() -> int:
    """The cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - non-Linux
        return os.cpu_count() or 1


def pool(name: str, workers: int) -> ThreadPoolExecutor:
    """The pool *name* of this process with *workers* threads (threads do not survive a fork: a
    child gets a new one)."""
    entry = _pools.get(name)
    if entry is None or entry[0] != os.getpid():
        entry = _pools[name] = (os.getpid(), ThreadPoolExecutor(workers, thread_name_prefix=f"focalsweep-{name}"))
    return entry[1]


def in_blocks(fn: Callable[[int, int], None], n: int, workers: int, name: str, per_worker: int = 2) -> None:
    """fn(a, b) over [0, n) in ``per_worker * workers`` contiguous blocks, on the pool *name*
    (inline when one worker is all there is); exceptions are raised here."""
    if workers <= 1 or n < 2:
        fn(0, n)
        return
    k = min(n, per_worker * workers)
    edges = [n * i // k for i in range(k + 1)]
    ex = pool(name, workers)
    for f in [ex.submit(fn, a, b) for a, b in zip(edges[:-1], edges[1:])]:
        f.result()
