"""Work-group size and vector width of the hot kernels, chosen per device by a short measured sweep.

The first engine that launches a tuned kernel on a device times every candidate launch (one
warm-up, then the median of a few launches, ``timing.timed``) on its own buffers and keeps the
fastest. The choice and every candidate's time are cached per machine in ``kernel-tuning.json``
(focalsweep's cache), keyed by the device (``DeviceInfo.key``, not an index), the precision and
the work-group cap ``FOCALSWEEP_MAX_WORK_GROUP``; ``focalsweep devices --json`` shows them.
Candidates never change results beyond float rounding: every kernel swept here computes each
output pixel in one work-item whatever the group. Oclgrind is a simulator whose times mean
nothing: it is not swept, it runs the defaults (recorded as such).

Tuned: ``admm_shrink`` (solver.cl: pixels per work-item 1 or 8, and the work-group's extent along a
row; the runtime's own choice is a candidate) — ``solve.engine``; ``pupil_synth``, ``pupil_ideal``
and ``pixel_rows`` (propagate.cl: the work-group) — ``psf.propagate``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from ..config import config
from ..paths import read_cache, store_cache

log = logging.getLogger("focalsweep.tuning")

LOCAL_X = (8, 16, 32, 64, 128, 256)  # work-group extents tried along the first axis
_memo: dict = {}  # this process's choices, so a cache file is read once per (device, kernel)


CACHE_FILE = "kernel-tuning.json"


def _load() -> dict:
    return read_cache(CACHE_FILE)


def device_key(dev) -> str:
    """The cache key of *dev*'s choices: device, precision and the work-group cap."""
    cap = config().max_work_group or "none"
    return f"{dev.info.key}|{dev.precision}|cap={cap}"


def local_extents(global_x: int, limit: int) -> list[int]:
    """The candidate work-group extents along a first axis of *global_x* work-items: those of
    :data:`LOCAL_X` that divide it (OpenCL 1.2 needs whole groups) and fit *limit*."""
    return [lx for lx in LOCAL_X if lx <= limit and global_x % lx == 0]


def choose(dev, kernel: str, candidates: Callable[[], dict[str, Callable[[], None]]], *,
           finish: Callable[[], None], default: str, reps: int = 5, sweep: bool = True) -> dict:
    """The record of *kernel*'s choice on *dev*: ``{"choice", "times_ms", "source"}``. From this
    process's memo or the cache when they hold one (the caller applies it where its grid allows);
    else ``candidates()`` gives {name: a callable that enqueues one launch}, each is timed
    (``finish()`` waits for the queue) and the fastest is stored. On a simulator the *default* is
    used, untimed; so is it without *sweep* (a problem too small to time), and then not remembered."""
    key = (device_key(dev), kernel)
    rec = _memo.get(key)
    if rec is None:
        rec = _load().get(key[0], {}).get(kernel)
        if rec is not None:
            rec = {**rec, "source": "cache"}
    if rec is not None and rec.get("choice"):
        _memo[key] = rec
        return rec
    if not sweep:
        return {"choice": default, "times_ms": {}, "source": "default (too small a launch to time; not remembered)"}
    if dev.info.is_simulator:
        rec = {"choice": default, "times_ms": {}, "source": "default (a simulator: not timed)"}
        _memo[key] = rec
        return rec
    from ..timing import timed

    times = {}
    for name, launch in candidates().items():

        def once(launch=launch):
            launch()
            finish()

        try:
            times[name] = timed(once, reps, warmup=True, budget_s=0.5)[1] * 1e3
        except Exception as exc:  # noqa: BLE001 - a candidate that fails is reported and skipped
            log.warning("%s on %s: candidate %s failed (%s); skipped", kernel, dev.info.label, name, exc)
    if not times:
        rec = {"choice": default, "times_ms": {}, "source": "default (every candidate failed)"}
    else:
        best = min(times, key=lambda k: times[k])
        rec = {"choice": best, "times_ms": {k: round(v, 4) for k, v in times.items()}, "source": "measured"}
        store_cache(CACHE_FILE, key[0], {**_load().get(key[0], {}), kernel: {**rec, "device": dev.info.label}})
    log.info("%s on %s (%s): %s (%s%s)", kernel, dev.info.label, dev.precision, rec["choice"], rec["source"],
             "; " + ", ".join(f"{k} {v:.3f} ms" for k, v in sorted(times.items(), key=lambda kv: kv[1])[:3])
             if times else "")
    _memo[key] = rec
    return rec


def records(dev) -> dict:
    """Every kernel's cached choice on *dev* (this precision and cap): what ``devices --json`` shows."""
    out = dict(_load().get(device_key(dev), {}))
    for (k, kernel), rec in _memo.items():
        if k == device_key(dev):
            out[kernel] = rec
    return out


def forget() -> None:
    """Drop this process's memo (tests that change the cache or the cap)."""
    _memo.clear()


def _parse_local(choice: str, gshape) -> tuple[int, int] | None:
    if choice == "auto":
        return None
    lx, ly = (int(v) for v in choice.split("x"))
    return (lx, ly) if gshape[0] % lx == 0 and gshape[1] % ly == 0 else None


def local_2d(dev, name: str, kernel, gshape: tuple[int, int], launch: Callable[[tuple | None], None], *,
             min_items: int) -> tuple[int, int] | None:
    """The work-group of a 2D launch of *kernel* over *gshape* (None: the runtime's choice), by
    :func:`choose` among the runtime's choice, rows of :data:`LOCAL_X` and 8x8 / 16x16 squares
    within the work-group limit; ``launch(local)`` enqueues one launch. Swept only on a launch of
    at least *min_items* work-items; applied where it divides *gshape*."""
    from .device import max_work_group

    def candidates():
        limit = max_work_group(dev, kernel)
        out: dict = {"auto": lambda: launch(None)}
        for lx in local_extents(gshape[0], limit):
            out[f"{lx}x1"] = lambda lx=lx: launch((lx, 1))
        for sq in (8, 16):
            if sq * sq <= limit and gshape[0] % sq == 0 and gshape[1] % sq == 0:
                out[f"{sq}x{sq}"] = lambda sq=sq: launch((sq, sq))
        return out

    rec = choose(dev, name, candidates, finish=dev.queue.finish, default="auto",
                 sweep=gshape[0] * gshape[1] >= min_items)
    return _parse_local(rec["choice"], gshape)
