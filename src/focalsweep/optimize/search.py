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
from ..paths import write_text_atomic
from .runlog import RunLog, open_run, run_settings_of, write_output
from .space import SearchSpace

INFEASIBLE = -1000.0  # the score of a lens the fabrication cannot make (merits are tens of dB)
_DEVICES: dict = {}  # per process: the device of each pattern


def _device(pattern):
    if pattern not in _DEVICES:
        from ..runtime.device import select_device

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
    from ..optics.designs import design_from_dict
    from ..pipeline import table_builder
    from .merit import lens_merit

    t0 = time.perf_counter()
    design = design_from_dict(design_dict, source="candidate")
    reason = fabrication_problem(design)
    if reason is not None:
        return {"feasible": False, "reason": reason, "score": INFEASIBLE, "seconds": time.perf_counter() - t0}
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
            from ..batch.cluster import RESOURCE

            futs = self.client.map(evaluate, designs, [self.ctx] * len(designs), resources={RESOURCE: 1}, pure=False)
            return (f.result() for f in futs)
        if self.pool is not None:
            return self.pool.map(evaluate, designs, [self.ctx] * len(designs))
        return (evaluate(d, self.ctx, device=self.device) for d in designs)

    def close(self):
        if self.pool is not None:
            self.pool.shutdown()


@dataclass(frozen=True)
class SearchSettings:
    """How a search runs and scores (all but the space, the folder, the depths and the sweep).

    Parameters
    ----------
    budget : int
        Evaluations in all (the start design counts as the first).
    seed : int
        CMA-ES seed: the same seed and settings propose the same candidates.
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
    verify_k, verify_rows, verify_images : int
        Re-rank the *verify_k* best distinct candidates and the start by simulated captures of
        *verify_images* dead-leaves images of *verify_rows* rows (verify.py); the best of them is the
        result. 0: the result is the best by merit.
    """

    budget: int = 60
    seed: int = 0
    sigma0: float = 0.25
    popsize: int | None = None
    accuracy: str = "fast"
    sensor: str = "gs3"
    channels: str = "rgb"
    window_px: int = 96
    sigma: float = 0.005
    over: str = "mean"
    spread_weight: float = 0.0
    workers: int = 1
    verify_k: int = 6
    verify_rows: int = 96
    verify_images: int = 2

    def __post_init__(self):
        budget, sigma, k = self.budget, self.sigma, self.verify_k
        if int(budget) != budget or budget < 2:
            raise ConfigError(f"the budget must be a whole number of evaluations >= 2, got {budget}.")
        if self.over not in ("mean", "worst"):
            raise ConfigError(f"over must be 'mean' or 'worst', got {self.over!r}.")
        if not (self.spread_weight >= 0 and math.isfinite(self.spread_weight)):
            raise ConfigError(f"spread_weight must be >= 0, got {self.spread_weight}.")
        if not 0 < self.sigma0 <= 1:
            raise ConfigError(f"sigma0 is a step in the unit box: it must be in (0, 1], got {self.sigma0}.")
        if not (isinstance(sigma, (int, float)) and 0 < sigma < 1 and math.isfinite(sigma)):  # before run.json is written
            raise ConfigError(f"sigma (the merit's noise, of full scale) must be in (0, 1), got {sigma!r}: a noise-free "
                              "merit has no Wiener floor to rank lenses by.")
        if int(self.workers) != self.workers or self.workers < 1:
            raise ConfigError(f"workers must be a whole number >= 1, got {self.workers}.")
        if int(k) != k or k < 0 or self.verify_rows < 16 or self.verify_images < 1:
            raise ConfigError(f"verify_k must be a whole number >= 0 (got {k}), verify_rows >= 16 (got "
                              f"{self.verify_rows}) and verify_images >= 1 (got {self.verify_images}).")

    def context(self, depths_m, sensor_range_mm, pattern) -> dict:
        """What an evaluation needs (the ctx every worker gets)."""
        return {"depths_m": [float(d) for d in depths_m], "sensor_range_mm": [float(s) for s in sensor_range_mm],
                "sensor": str(self.sensor), "channels": str(self.channels), "accuracy": str(self.accuracy),
                "window_px": int(self.window_px), "sigma": float(self.sigma), "over": self.over,
                "spread_weight": float(self.spread_weight), "device": pattern}


def fabrication_problem(design) -> str | None:
    """Why *design* cannot be fabricated (zones below twice the minimum feature...), or None."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # levels below the minimum feature merge: the table models the design as drawn
            design.check_fabrication()
    except FabricationError as exc:
        return str(exc)
    return None


def search(space: SearchSpace, out, *, depths_m, sensor_range_mm, start=None, settings: SearchSettings | None = None,
           client=None, device=None, resume: bool = True, progress: Callable[[dict], None] | None = None,
           **kw) -> SearchResult:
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
    start : LensDesign, optional
        Where the search starts (its nearest point of the space); default the novem-focal layout.
    settings : SearchSettings, optional
        Budget, seed, merit and verification; ``**kw`` are its fields (``budget=8, seed=3``) instead.
    client : dask.distributed.Client, optional
        Evaluate on this cluster instead (workers offering the ``opencl`` resource).
    device : Device or str, optional
        The OpenCL device (this process) or pattern (worker processes).
    resume : bool
        Take every candidate already in ``out/evaluations.jsonl`` from there (the run's settings must match).
    progress : callable, optional
        Called after each generation with ``evaluations``, ``budget``, ``best_score``, ``rate`` (evaluations/s).

    Returns
    -------
    SearchResult
    """
    from ..runtime.device import Device

    st = dataclasses.replace(settings, **kw) if settings is not None else SearchSettings(**kw)
    cma = _cma()
    space.check_edges()  # before the run folder holds anything
    pattern = device.info.label if isinstance(device, Device) else device  # worker processes select the same device
    ctx = st.context(depths_m, sensor_range_mm, pattern)
    x0 = space.start_point(start)
    start_design = space.decode(x0, name="start")
    reason = fabrication_problem(start_design)
    if reason is not None:  # refused before the run folder holds anything (it once kept run.json)
        raise ConfigError(f"the start design cannot be fabricated: {reason} (nothing was written; pass another --start "
                          "or widen the search space)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run_settings = run_settings_of(space, ctx, st.seed, st.budget, st.sigma0, st.popsize, start_design.content_hash)
    logged = open_run(out, run_settings, resume)
    vsettings = {"k": int(st.verify_k), "rows": int(st.verify_rows), "images": int(st.verify_images)}
    write_text_atomic(out / "run.json", json.dumps({**run_settings, "verify": vsettings}, indent=2, sort_keys=True) + "\n")
    dev_here = device if isinstance(device, Device) else None
    if dev_here is None and client is None and st.workers == 1 and not _symmetric(start_design):
        dev_here = _device(pattern)
    run = RunLog(out, logged, _Evaluator(ctx, workers=st.workers, client=client, device=dev_here))
    try:
        first = run.take([x0], [start_design])[0]
        _cma_loop(cma, run, space, x0, st, first, progress)
    finally:
        run.ev.close()
    return _result(run, first, vsettings, ctx, st.verify_k,
                   (lambda: dev_here if dev_here is not None else _device(pattern)))


def _cma():
    try:
        import cma
    except ImportError:
        raise ConfigError("focalsweep optimize needs CMA-ES, a dependency of focalsweep: pip install 'cma>=3.2' (or "
                          "reinstall focalsweep).") from None
    return cma


def _cma_loop(cma, run: RunLog, space: SearchSpace, x0: np.ndarray, st: SearchSettings, first: dict, progress) -> None:
    """Ask CMA-ES for generations until the budget is spent (or it stops), scoring each by run.take."""
    opts = {"bounds": [0, 1], "seed": int(st.seed) + 1, "verbose": -9, "verb_log": 0, "verb_disp": 0,
            "maxfevals": int(st.budget) - 1}
    if st.popsize:
        opts["popsize"] = int(st.popsize)
    es = cma.CMAEvolutionStrategy(x0.tolist(), st.sigma0, opts)
    while len(run.history) < st.budget:
        X = es.ask()[: st.budget - len(run.history)]
        designs = [space.decode(x, name=f"candidate-{len(run.history) + j}") for j, x in enumerate(X)]
        recs = run.take(X, designs)
        if len(X) == es.popsize:
            es.tell(X, [-r["score"] for r in recs])
        if progress and run.best is not None:
            wall = time.perf_counter() - run.t_start
            progress({"evaluations": len(run.history), "budget": st.budget, "best_score": run.best["score"],
                      "start_score": first["score"], "rate": run.evaluated / wall if wall > 0 else 0.0,
                      "evaluated": run.evaluated, "reused": run.reused})
        if es.stop() and len(X) == es.popsize and "maxfevals" not in es.stop():
            break


def _result(self: RunLog, first: dict, vsettings: dict, ctx: dict, verify_k: int, device) -> SearchResult:
    """The SearchResult: the best by merit, re-ranked by simulated captures with *verify_k*
    (``device()`` gives the device for that)."""
    from ..optics.designs import design_from_dict, design_to_toml

    best = self.best
    assert best is not None
    merit_best = design_from_dict({**best["design"], "name": "optimized"})
    verified = _verify(self.history, self.out, vsettings, ctx, device()) if verify_k else []
    pick = best
    if verified:
        pick = self.history[max(verified, key=lambda v: v["verified_db"])["i"]]
        write_output(self.out, "best.toml", design_to_toml(design_from_dict({**pick["design"], "name": "optimized"})))
    return SearchResult(best=design_from_dict({**pick["design"], "name": "optimized"}), best_score=pick["score"],
                        start_score=first["score"], history=self.history, wall_s=time.perf_counter() - self.t_start,
                        evaluated=self.evaluated, reused=self.reused, out=self.out, merit_best=merit_best,
                        verified=verified)


def _verify(history, out: Path, vsettings: dict, ctx: dict, device) -> list[dict]:
    """Simulated-capture PSNR of the best distinct candidates and the start (verify.json: reused when
    the same candidates were verified with the same settings)."""
    from ..optics.designs import design_from_dict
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
    write_output(out, "verify.json", json.dumps({**key, "verified": verified}, indent=2) + "\n")
    return verified
