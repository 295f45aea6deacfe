"""The one timing helper of ``focalsweep bench`` and the scripts in bench/: a warm-up run
(kernel builds, FFT plans, caches), then ``repeat`` timed runs summarized by their median and
spread. ``interleaved`` alternates several contenders run by run, so a noisy neighbour on a
shared machine slows all of them alike."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any


def stats(times: list[float]) -> dict:
    """{median_s, min_s, max_s, runs, spread}; spread = (max - min) / median."""
    med = float(statistics.median(times))
    return {"median_s": med, "min_s": float(min(times)), "max_s": float(max(times)), "runs": len(times),
            "spread": (max(times) - min(times)) / med if med > 0 else 0.0}


def measure(f: Callable, repeat: int = 3, *, warmup: bool = True, budget_s: float | None = None) -> tuple[Any, dict]:
    """(the last result of ``f()``, ``stats`` of ``repeat`` timed calls), after one untimed call
    unless ``warmup`` is False (for work that is itself long and has nothing to warm). With
    ``budget_s``, stops early (after at least one timed call) once that many seconds are spent."""
    if warmup:
        f()
    out, times = None, []
    t_start = time.perf_counter()
    for _ in range(max(1, int(repeat))):
        t0 = time.perf_counter()
        out = f()
        times.append(time.perf_counter() - t0)
        if budget_s is not None and time.perf_counter() - t_start > budget_s:
            break
    return out, stats(times)


def interleaved(contenders: dict[str, Callable], repeat: int = 3, *, warmup: bool = True) -> dict[str, dict]:
    """{name: stats} for callables run in turn, ``repeat`` rounds (each warmed up once first)."""
    if warmup:
        for f in contenders.values():
            f()
    times: dict[str, list[float]] = {k: [] for k in contenders}
    for _ in range(max(1, int(repeat))):
        for k, f in contenders.items():
            t0 = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t0)
    return {k: stats(v) for k, v in times.items()}


def timed(f: Callable, repeat: int = 1, *, warmup: bool = False, budget_s: float | None = None) -> tuple[object, float]:
    """(last result, median seconds): ``measure`` for callers that need only the median."""
    out, st = measure(f, repeat, warmup=warmup, budget_s=budget_s)
    return out, st["median_s"]
