"""The fusion-scheme search: CMA-ES (``cma``) over a :class:`~.space.SearchSpace`, scored by the lens merit.

A run lives in one folder:

``run.json``
    what was asked (space, depths, sweep, sensor, merit settings, seed, budget): a resumed run must
    ask the same, or it is refused.
``evaluations.jsonl``
    one line per evaluated candidate, appended and fsynced as it finishes: the point, the design,
    its merit (or why it is infeasible), seconds. A killed run resumes from it: CMA-ES is replayed
    with the same seed, every candidate already in the log takes its logged score instead of being
    evaluated again, so the resumed run proposes exactly the candidates the uninterrupted one would.
``best.toml``
    the best design so far (loadable by every command), rewritten atomically when it improves.

The score of a candidate is its merit (optimize/merit.py: expected Wiener PSNR over the depths) minus
``spread_weight`` x its depth spread (best minus worst depth, dB: the depth-invariance term). A
candidate the fabrication cannot make (zones below twice ``min_feature_um``) is infeasible: it gets
a score far below every feasible one and the reason is logged. Candidates of equal physics (the
same content hash: e.g. two points that round to the same discrete choices and parameters) are
evaluated once; the PSF entry cache holds entries across runs.

Candidates of one CMA-ES generation are evaluated in parallel when ``workers > 1`` (processes, each
with its own OpenCL device chosen by the same pattern) or a dask ``client`` is given (each task takes
the ``opencl`` resource, as cluster.py's solves).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ConfigError, FabricationError
from ..jsonl import append_record, read_records
from ..paths import write_text_atomic
from .space import SearchSpace

INFEASIBLE = -1000.0  # the score of a lens the fabrication cannot make (merits are tens of dB)
_DEVICES: dict = {}  # per process: the device of each pattern


def _device(pattern):
    if pattern not in _DEVICES:
        from ..device import select_device

        _DEVICES[pattern] = select_device(pattern)
    return _DEVICES[pattern]


class _Notes(logging.Handler):
    def __init__(self):
        super().__init__(logging.WARNING)
        self.notes: list[str] = []

    def emit(self, record):
        msg = record.getMessage()
        if msg not in self.notes:
            self.notes.append(msg)


@contextlib.contextmanager
def _collected_notes():
    """The PSF engine's warnings about one candidate's table (window energy, sampling), kept for its
    log record instead of printed: a search of a hundred candidates would print hundreds."""
    log = logging.getLogger("focalsweep.psf")
    h, prop = _Notes(), log.propagate
    log.addHandler(h)
    log.propagate = False
    try:
        yield h.notes
    finally:
        log.removeHandler(h)
        log.propagate = prop


def evaluate(design_dict: dict, ctx: dict, device=None) -> dict:
    """Score one candidate (a top-level function, so that worker processes can run it).

    *ctx* holds ``depths_m``, ``sensor_range_mm``, ``sensor``, ``channels``, ``accuracy``,
    ``window_px``, ``sigma``, ``over``, ``spread_weight`` and ``device`` (a pattern)."""
    from ..optics.doe import design_from_dict
    from ..pipeline import table_builder
    from .merit import lens_merit

    t0 = time.perf_counter()
    design = design_from_dict(design_dict, source="candidate")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # levels below the minimum feature merge: the table models the design as drawn
            design.check_fabrication()
    except FabricationError as exc:
        return {"feasible": False, "reason": str(exc), "score": INFEASIBLE, "seconds": time.perf_counter() - t0}
    dev = device if device is not None else (_device(ctx["device"]) if not _symmetric(design) else None)
    b = table_builder(design, tuple(ctx["sensor_range_mm"]), sensor=ctx["sensor"], channels=ctx["channels"],
                      accuracy=ctx["accuracy"], window_px=ctx["window_px"], device=dev)
    with _collected_notes() as notes:
        table = b.table(list(ctx["depths_m"]))
    m = lens_merit(table, sigma=ctx["sigma"], over=ctx["over"])
    score = m["merit_db"] - ctx["spread_weight"] * m["depth_spread_db"]
    outside = float(table.energy().mean())  # misses the 96 px window (its light is rendered beyond it)
    missed = float(table.energy("energy_lost").mean())  # misses the sensor (the order model: optics.orders.missed_light)
    return {"feasible": True, "score": float(score), "merit_db": m["merit_db"], "per_channel_db": m["per_channel_db"],
            "depth_spread_db": m["depth_spread_db"], "light_outside_window": outside, "light_missed": missed,
            "notes": notes, "path": b.engine.method,
            "seconds": time.perf_counter() - t0}


SEAL = "sha256"  # each logged evaluation's checksum: an edited score is not taken as one


def _seal_of(rec: dict) -> str:
    import hashlib

    from ..jsonl import json_default

    body = json.dumps({k: v for k, v in rec.items() if k != SEAL}, default=json_default, sort_keys=True)
    return hashlib.sha256(body.encode()).hexdigest()


def _sealed(rec: dict) -> dict:
    """The record with its checksum (of its canonical JSON without it)."""
    return {**{k: v for k, v in rec.items() if k != SEAL}, SEAL: _seal_of(rec)}


def _seal_ok(rec: dict) -> bool:
    """Whether a logged record is as it was written (a record of a log written before checksums
    carries none and is taken as it is)."""
    return SEAL not in rec or rec[SEAL] == _seal_of(rec)


def _symmetric(design) -> bool:
    from ..psf.optic import DOEOptic

    return DOEOptic(design).rotationally_symmetric


@dataclass
class SearchResult:
    """What a search found: the best design (by simulated captures when verified, else by merit), its
    score, every evaluation in order, and the verification of the best candidates."""

    best: object
    best_score: float
    start_score: float
    history: list[dict] = field(default_factory=list)
    wall_s: float = 0.0
    evaluated: int = 0
    reused: int = 0
    out: Path | None = None
    merit_best: object = None
    verified: list[dict] = field(default_factory=list)

    @property
    def gain_db(self) -> float:
        return self.best_score - self.start_score


def _run_settings(space, ctx, seed, budget, sigma0, popsize, start_hash) -> dict:
    return {"space": space.to_dict(), "context": {k: v for k, v in ctx.items() if k != "device"}, "seed": seed,
            "budget": budget, "sigma0": sigma0, "popsize": popsize, "start": start_hash}


class _Evaluator:
    """Runs candidates serially, on worker processes, or on a dask cluster; equal designs once."""

    def __init__(self, ctx, *, workers: int, client, device):
        self.ctx, self.client, self.device = ctx, client, device
        self.pool = None
        if client is None and workers > 1:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            self.pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))

    def run(self, designs: list[dict]):
        """The candidates' results as an iterator, in order (all submitted at once when parallel)."""
        if not designs:
            return iter(())
        if self.client is not None:
            from ..cluster import RESOURCE

            futs = self.client.map(evaluate, designs, [self.ctx] * len(designs), resources={RESOURCE: 1}, pure=False)
            return (f.result() for f in futs)
        if self.pool is not None:
            return self.pool.map(evaluate, designs, [self.ctx] * len(designs))
        return (evaluate(d, self.ctx, device=self.device) for d in designs)

    def close(self):
        if self.pool is not None:
            self.pool.shutdown()


def search(space: SearchSpace, out, *, depths_m, sensor_range_mm, budget: int = 60, seed: int = 0, start=None,
           sigma0: float = 0.25, popsize: int | None = None, accuracy: str = "fast", sensor: str = "gs3",
           channels: str = "rgb", window_px: int = 96, sigma: float = 0.005, over: str = "mean",
           spread_weight: float = 0.0, workers: int = 1, client=None, device=None, resume: bool = True,
           verify_k: int = 6, verify_rows: int = 96, verify_images: int = 2,
           progress: Callable[[dict], None] | None = None) -> SearchResult:
    """Search *space* for the lens of the highest merit; the run is written to (and resumed from) *out*.

    Parameters
    ----------
    space : SearchSpace
        What may change.
    out : str or Path
        The run's folder (``run.json``, ``evaluations.jsonl``, ``best.toml``).
    depths_m : sequence of float
        Depths the merit averages over.
    sensor_range_mm : (float, float)
        The sweep.
    budget : int
        Evaluations in all (the start design counts as the first).
    seed : int
        CMA-ES seed: the same seed and settings propose the same candidates.
    start : LensDesign, optional
        Where the search starts (its nearest point of the space); default the novem-focal layout.
    sigma0 : float
        Initial CMA-ES step in the unit box.
    popsize : int, optional
        Candidates per generation (default cma's 4 + 3 ln n).
    accuracy, sensor, channels, window_px : str, str, str, int
        How the candidates' PSF tables are computed.
    sigma, over, spread_weight : float, str, float
        The merit: noise level, ``"mean"`` or ``"worst"`` over depth, weight of the depth spread.
    workers : int
        Processes evaluating a generation's candidates in parallel (1: in this process).
    client : dask.distributed.Client, optional
        Evaluate on this cluster instead (workers offering the ``opencl`` resource).
    device : Device or str, optional
        The OpenCL device (this process) or pattern (worker processes).
    resume : bool
        Take every candidate already in ``out/evaluations.jsonl`` from there (the run's settings must match).
    verify_k, verify_rows, verify_images : int
        Re-rank the *verify_k* best distinct candidates and the start by simulated captures of
        *verify_images* dead-leaves images of *verify_rows* rows (verify.py); the best of them is the
        result. 0: the result is the best by merit.
    progress : callable, optional
        Called after each generation with ``evaluations``, ``budget``, ``best_score``, ``rate`` (evaluations/s).

    Returns
    -------
    SearchResult
    """
    try:
        import cma
    except ImportError:
        raise ConfigError("focalsweep optimize needs CMA-ES, a dependency of focalsweep: pip install 'cma>=3.2' (or "
                          "reinstall focalsweep).") from None
    from ..device import Device
    from ..optics.doe import design_from_dict, design_to_toml

    if int(budget) != budget or budget < 2:
        raise ConfigError(f"the budget must be a whole number of evaluations >= 2, got {budget}.")
    if over not in ("mean", "worst"):
        raise ConfigError(f"over must be 'mean' or 'worst', got {over!r}.")
    if not (spread_weight >= 0 and math.isfinite(spread_weight)):
        raise ConfigError(f"spread_weight must be >= 0, got {spread_weight}.")
    if not 0 < sigma0 <= 1:
        raise ConfigError(f"sigma0 is a step in the unit box: it must be in (0, 1], got {sigma0}.")
    if not (isinstance(sigma, (int, float)) and 0 < sigma < 1 and math.isfinite(sigma)):  # before run.json is written
        raise ConfigError(f"sigma (the merit's noise, of full scale) must be in (0, 1), got {sigma!r}: a noise-free merit "
                          "has no Wiener floor to rank lenses by.")
    if int(workers) != workers or workers < 1:
        raise ConfigError(f"workers must be a whole number >= 1, got {workers}.")
    if int(verify_k) != verify_k or verify_k < 0 or verify_rows < 16 or verify_images < 1:
        raise ConfigError(f"verify_k must be a whole number >= 0 (got {verify_k}), verify_rows >= 16 (got {verify_rows}) "
                          f"and verify_images >= 1 (got {verify_images}).")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pattern = device.info.label if isinstance(device, Device) else device  # worker processes select the same device
    ctx = {"depths_m": [float(d) for d in depths_m], "sensor_range_mm": [float(s) for s in sensor_range_mm],
           "sensor": str(sensor), "channels": str(channels), "accuracy": str(accuracy), "window_px": int(window_px),
           "sigma": float(sigma), "over": over, "spread_weight": float(spread_weight), "device": pattern}
    x0 = space.start_point(start)
    start_design = space.decode(x0, name="start")
    settings = _run_settings(space, ctx, seed, budget, sigma0, popsize, start_design.content_hash)
    run_file, log_file = out / "run.json", out / "evaluations.jsonl"
    logged: list[dict] = []
    foreign = [f.name for f in (out / "best.toml", out / "verify.json", out / "report.md") if f.exists()]
    if resume and foreign and not (run_file.exists() or log_file.exists()):
        raise ConfigError(f"{out} holds {', '.join(foreign)} but no run.json: not a search this can resume, and a search "
                          "would replace them; pass a new --out (or --no-resume to replace them; nothing was written).")
    if (run_file.exists() or log_file.exists()) and resume:
        if not run_file.exists():
            raise ConfigError(f"{out} holds an evaluations.jsonl but no run.json: not a search this can resume; pass a new "
                              "--out (or --no-resume to replace it).")
        old = json.loads(run_file.read_text())
        old.pop("verify", None)  # the re-ranking does not change the search: a resumed run may verify otherwise
        for f in dataclasses.fields(SearchSpace):  # a field added since that run was written: it ran with the default
            if isinstance(old.get("space"), dict) and f.name not in old["space"] and f.name != "names" \
                    and f.default is not dataclasses.MISSING:
                old["space"][f.name] = list(f.default) if isinstance(f.default, tuple) else f.default
        if old != json.loads(json.dumps(settings)):
            diff = sorted(k for k in settings if json.loads(json.dumps(settings[k])) != old.get(k))
            raise ConfigError(f"{out} holds a search with other settings ({', '.join(diff)} differ); pass a new --out, "
                              "the same settings to resume it, or --no-resume to start over there.")
        logged, torn = read_records(log_file)
        bad = next((k for k, r in enumerate(logged) if not _seal_ok(r)), None)
        if bad is not None:  # an edited or damaged record is not a score: it and the rest are evaluated again
            warnings.warn(f"{log_file}: evaluation {bad} does not match its checksum (edited or damaged); it and the "
                          f"{len(logged) - bad - 1} after it are evaluated again.", stacklevel=2)
            logged = logged[:bad]
        if torn:
            warnings.warn(f"{log_file}: {torn} incomplete line(s) skipped (a run killed mid-write); they are evaluated again.",
                          stacklevel=2)
        if torn or bad is not None:
            from ..jsonl import json_default

            # rewritten with the complete records only, so the next append starts on a line of its own
            write_text_atomic(log_file, "".join(json.dumps(r, default=json_default, sort_keys=True) + "\n" for r in logged))
    elif not resume:
        for f in (log_file, out / "best.toml", out / "verify.json"):
            f.unlink(missing_ok=True)
    vsettings = {"k": int(verify_k), "rows": int(verify_rows), "images": int(verify_images)}
    write_text_atomic(run_file, json.dumps({**settings, "verify": vsettings}, indent=2, sort_keys=True) + "\n")

    dev_here = device if isinstance(device, Device) else None
    if dev_here is None and client is None and workers == 1 and not _symmetric(start_design):
        dev_here = _device(pattern)
    ev = _Evaluator(ctx, workers=workers, client=client, device=dev_here)
    by_hash: dict[str, dict] = {}
    history: list[dict] = []
    reused = evaluated = 0
    t_start = time.perf_counter()
    best: dict | None = None

    def take(points: list[np.ndarray], designs) -> list[dict]:
        """Score a generation in order: from the log (a resumed run), as a duplicate of an equal
        design, or evaluated; each record is appended to the log as soon as it is known."""
        nonlocal reused, evaluated, best
        first_i = len(history)
        plan, todo, pending = [], [], set()
        for j, (x, d) in enumerate(zip(points, designs)):
            i = first_i + j
            old = logged[i] if i < len(logged) else None
            if old is not None and np.allclose(old["x"], x, rtol=0, atol=1e-12) and old["content_hash"] == d.content_hash:
                plan.append("log")
            elif d.content_hash in by_hash or d.content_hash in pending:
                plan.append("dup")
            else:
                plan.append("eval")
                pending.add(d.content_hash)
                todo.append(designs[j].to_dict())
        results = ev.run(todo)  # an iterator, in order: serial candidates are evaluated as it is read
        for j, kind in enumerate(plan):
            x, d, i = points[j], designs[j], first_i + j
            if kind == "log":
                rec = logged[i]
                reused += 1
            elif kind == "eval":
                rec = {**next(results), "x": list(map(float, x)), "content_hash": d.content_hash, "design": d.to_dict(), "i": i}
                evaluated += 1
            else:
                src = by_hash[d.content_hash]
                rec = {**src, "x": list(map(float, x)), "i": i, "duplicate_of": src["i"]}
            if rec.get("duplicate_of") is None:
                by_hash.setdefault(rec["content_hash"], rec)
            if kind != "log":
                rec = _sealed(rec)
                append_record(log_file, rec)
            history.append(rec)
            if rec["feasible"] and (best is None or rec["score"] > best["score"]):
                best = rec
                write_text_atomic(out / "best.toml", design_to_toml(design_from_dict({**rec["design"], "name": "optimized"})))
        return history[first_i:]

    try:
        first = take([x0], [start_design])[0]
        if not first["feasible"]:
            raise ConfigError(f"the start design cannot be fabricated: {first['reason']}")
        opts = {"bounds": [0, 1], "seed": int(seed) + 1, "verbose": -9, "verb_log": 0, "verb_disp": 0,
                "maxfevals": int(budget) - 1}
        if popsize:
            opts["popsize"] = int(popsize)
        es = cma.CMAEvolutionStrategy(x0.tolist(), sigma0, opts)
        while len(history) < budget:
            X = es.ask()
            X = X[: budget - len(history)]
            designs = [space.decode(x, name=f"candidate-{len(history) + j}") for j, x in enumerate(X)]
            recs = take(X, designs)
            if len(X) == es.popsize:
                es.tell(X, [-r["score"] for r in recs])
            if progress and best is not None:
                wall = time.perf_counter() - t_start
                progress({"evaluations": len(history), "budget": budget, "best_score": best["score"],
                          "start_score": first["score"], "rate": evaluated / wall if wall > 0 else 0.0,
                          "evaluated": evaluated, "reused": reused})
            if es.stop() and len(X) == es.popsize and "maxfevals" not in es.stop():
                break
    finally:
        ev.close()
    assert best is not None
    merit_best = design_from_dict({**best["design"], "name": "optimized"})
    verified = _verify(history, out, vsettings, ctx, dev_here if dev_here is not None else _device(pattern)) if verify_k else []
    pick = best
    if verified:
        pick = history[max(verified, key=lambda v: v["verified_db"])["i"]]
        write_text_atomic(out / "best.toml", design_to_toml(design_from_dict({**pick["design"], "name": "optimized"})))
    design = design_from_dict({**pick["design"], "name": "optimized"})
    return SearchResult(best=design, best_score=pick["score"], start_score=first["score"], history=history,
                        wall_s=time.perf_counter() - t_start, evaluated=evaluated, reused=reused, out=out,
                        merit_best=merit_best, verified=verified)


def _verify(history, out: Path, vsettings: dict, ctx: dict, device) -> list[dict]:
    """Simulated-capture PSNR of the best distinct candidates and the start (verify.json: reused when
    the same candidates were verified with the same settings)."""
    from ..optics.doe import design_from_dict
    from .verify import verify

    feasible = [h for h in history if h["feasible"] and h.get("duplicate_of") is None]
    top = sorted(feasible, key=lambda h: -h["score"])[: vsettings["k"]]
    if history[0] not in top:
        top.append(history[0])
    key = {"settings": vsettings, "hashes": [h["content_hash"] for h in top]}
    vfile = out / "verify.json"
    if vfile.exists():
        old = json.loads(vfile.read_text())
        if {k: old.get(k) for k in key} == key:
            return old["verified"]
    psnr = verify([design_from_dict(h["design"]) for h in top], sensor_range_mm=ctx["sensor_range_mm"],
                  depths_m=ctx["depths_m"], device=device, rows=vsettings["rows"], n_images=vsettings["images"],
                  accuracy=ctx["accuracy"])
    verified = [{"i": h["i"], "content_hash": h["content_hash"], "score": h["score"], "verified_db": float(p)}
                for h, p in zip(top, psnr)]
    write_text_atomic(vfile, json.dumps({**key, "verified": verified}, indent=2) + "\n")
    return verified
