"""The default device, measured: without a pattern, the fastest real device for a short solve.

This module keeps the record (no OpenCL, no solver: device.py reads it, so it imports neither);
``workloads.measure_default`` runs the measurement, which the command line does on first use.
Where only one real device is present (pip's PoCL beside Oclgrind, which is a simulator and never
a default) it is the default without a measurement. With several (PoCL and Intel's CPU runtime, a
GPU...), each runs the same short TV + cross-channel solve (the batch job's work: a 384 x 320 RGB
capture, disks of radius 3 / 4 / 5, 20 + 20 iterations) after one warm-up, and the fastest wins.
The result is cached per machine (``device-choice.json`` in focalsweep's cache, keyed by the set
of devices present, so installing or removing a runtime measures again) and the choice is logged
with every time. ``focalsweep devices`` shows it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time

log = logging.getLogger("focalsweep.device")

WORKLOAD = {"shape": (320, 384), "iterations": 20, "reps": 2}


def _cache_file():
    from ..paths import cache_dir

    return cache_dir() / "device-choice.json"


def _set_key(infos) -> str:
    return hashlib.sha256("|".join(sorted(i.key for i in infos)).encode()).hexdigest()[:16]


def _load() -> dict:
    path = _cache_file()
    try:
        return json.loads(path.read_text()) if path.is_file() else {}
    except (OSError, ValueError):
        return {}


def cached(candidates):
    """(the candidate the cache names for this set of devices, its record), or None."""
    rec = _load().get(_set_key([i for _, i in candidates]))
    if rec is not None:
        for cand in candidates:
            if cand[1].key == rec["key"]:
                return cand, {**rec, "source": "cached"}
    return None


def fastest(candidates, *, measure) -> tuple[object, dict]:
    """(the chosen (cl_device, info) of ``candidates``, the record: times per label, source);
    ``measure(cl_device) -> seconds`` runs the workload (workloads.time_choice_solve)."""
    infos = [i for _, i in candidates]
    key = _set_key(infos)
    hit = cached(candidates)
    if hit is not None:
        return hit
    cache = _load()
    times = {}
    failed: dict[str, str] = {}
    for cl_dev, info in candidates:
        try:
            times[info.label] = measure(cl_dev)
        except Exception as exc:  # noqa: BLE001 - a device that cannot run the solve is not the default
            log.warning("device %s could not run the choice workload (%s: %s); not a candidate", info.label,
                        type(exc).__name__, str(exc).split("\n--- compiler log ---")[0])
            failed[info.label] = str(exc).split("\n")[0].split(" failed; ", 1)[-1][:400]
    if not times:
        return candidates[0], {"key": infos[0].key, "label": infos[0].label, "seconds": {}, "source": "unmeasured"}
    label = min(times, key=lambda k: times[k])
    chosen = next(c for c in candidates if c[1].label == label)
    rec = {"key": chosen[1].key, "label": label, "seconds": times, "workload": WORKLOAD, "date": time.strftime("%Y-%m-%d")}
    if failed:
        rec["failed"] = failed  # the devices that could not run it (focalsweep devices shows why)
    cache[key] = rec
    try:
        from ..paths import write_text_atomic

        write_text_atomic(_cache_file(), json.dumps(cache, indent=1))
    except OSError as exc:
        log.warning("could not cache the device choice in %s (%s)", _cache_file(), exc)
    return chosen, {**rec, "source": "measured"}
