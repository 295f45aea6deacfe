"""A search's folder: ``run.json`` (what was asked; a resumed run must ask the same),
``evaluations.jsonl`` (one sealed record per candidate: a sha256 of its canonical JSON, so an
edited score is evaluated again, not believed) and ``best.toml``; ``RunLog`` keeps a running
search's records, takes a resumed run's from its log, and evaluates equal designs once."""

from __future__ import annotations

import dataclasses
import json
import time
import warnings
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ..jsonl import append_record, read_records
from ..paths import write_text_atomic
from .space import SearchSpace

SEAL = "sha256"  # each logged evaluation's checksum: an edited score is not taken as one


def seal_of(rec: dict) -> str:
    import hashlib

    from ..jsonl import json_default

    body = json.dumps({k: v for k, v in rec.items() if k != SEAL}, default=json_default, sort_keys=True)
    return hashlib.sha256(body.encode()).hexdigest()


def sealed(rec: dict) -> dict:
    """The record with its checksum (of its canonical JSON without it)."""
    return {**{k: v for k, v in rec.items() if k != SEAL}, SEAL: seal_of(rec)}


def seal_ok(rec: dict) -> bool:
    """Whether a logged record is as it was written (a record of a log written before checksums
    carries none and is taken as it is)."""
    return SEAL not in rec or rec[SEAL] == seal_of(rec)


def run_settings_of(space, ctx, seed, budget, sigma0, popsize, start_hash) -> dict:
    return {"space": space.to_dict(), "context": {k: v for k, v in ctx.items() if k != "device"}, "seed": seed,
            "budget": budget, "sigma0": sigma0, "popsize": popsize, "start": start_hash}


OUTPUTS = "outputs.json"  # the SHA-256 of each text output the run wrote: what it may replace
RUN_TEXTS = ("best.toml", "verify.json", "report.md", "report.json")


def write_output(out: Path, name: str, text: str) -> None:
    """Write one of the run's text outputs (atomically) and record its hash in outputs.json."""
    from ..paths import file_sha256

    write_text_atomic(out / name, text)
    rec = _outputs(out) or {}
    rec[name] = file_sha256(out / name)
    write_text_atomic(out / OUTPUTS, json.dumps(rec, indent=2, sort_keys=True) + "\n")


def _outputs(out: Path) -> dict | None:
    try:
        rec = json.loads((out / OUTPUTS).read_text())
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) else None


def check_run_outputs(out: Path) -> None:
    """Before a resumed search: each text output in the folder is the one this run wrote (its hash in
    outputs.json), else refused — a user's best.toml or notes in report.md are never replaced. A run
    folder written before outputs.json existed is taken as it is."""
    from ..paths import file_sha256

    rec = _outputs(out)
    if rec is None:
        return
    changed = [n for n in RUN_TEXTS if (out / n).is_file() and rec.get(n) != file_sha256(out / n)]
    if changed:
        raise ConfigError(f"{', '.join(str(out / n) for n in changed)}: changed since this search wrote it (or not its "
                          "own); the search would replace it: move it away, or pass a new --out (nothing was written).")


def open_run(out: Path, settings: dict, resume: bool) -> list[dict]:
    """The records a resumed run takes from its log (checked against *settings* and their
    checksums; the log rewritten without torn or edited lines); [] for a new run, whose old files
    are removed with --no-resume. ConfigError for a folder this cannot resume."""
    run_file, log_file = out / "run.json", out / "evaluations.jsonl"
    foreign = [f.name for f in (out / "best.toml", out / "verify.json", out / "report.md") if f.exists()]
    if resume and foreign and not (run_file.exists() or log_file.exists()):
        raise ConfigError(f"{out} holds {', '.join(foreign)} but no run.json: not a search this can resume, and a search "
                          "would replace them; pass a new --out (or --no-resume to replace them; nothing was written).")
    if not resume:
        for f in (log_file, out / "best.toml", out / "verify.json"):
            f.unlink(missing_ok=True)
        return []
    if not (run_file.exists() or log_file.exists()):
        return []
    check_run_outputs(out)
    if not run_file.exists():
        raise ConfigError(f"{out} holds an evaluations.jsonl but no run.json: not a search this can resume; pass a new "
                          "--out (or --no-resume to replace it).")
    try:
        old = json.loads(run_file.read_text())
    except (OSError, ValueError):
        old = None
    if not isinstance(old, dict) or not {"space", "budget"} <= old.keys():
        raise ConfigError(f"{run_file} is damaged or not a search's run.json (cut off, edited, or another program's); "
                          "pass a new --out, or --no-resume to start over there (nothing was written).")
    old.pop("verify", None)  # the re-ranking does not change the search: a resumed run may verify otherwise
    for fld in dataclasses.fields(SearchSpace):  # a field added since that run was written: it ran with the default
        if isinstance(old.get("space"), dict) and fld.name not in old["space"] and fld.name != "names" \
                and fld.default is not dataclasses.MISSING:
            old["space"][fld.name] = list(fld.default) if isinstance(fld.default, tuple) else fld.default
    if old != json.loads(json.dumps(settings)):
        diff = sorted(k for k in settings if json.loads(json.dumps(settings[k])) != old.get(k))
        raise ConfigError(f"{out} holds a search with other settings ({', '.join(diff)} differ); pass a new --out, "
                          "the same settings to resume it, or --no-resume to start over there.")
    logged, torn = read_records(log_file)
    bad = next((k for k, r in enumerate(logged) if not seal_ok(r)), None)
    if bad is not None:  # an edited or damaged record is not a score: it and the rest are evaluated again
        warnings.warn(f"{log_file}: evaluation {bad} does not match its checksum (edited or damaged); it and the "
                      f"{len(logged) - bad - 1} after it are evaluated again.", stacklevel=3)
        logged = logged[:bad]
    if torn:
        warnings.warn(f"{log_file}: {torn} incomplete line(s) skipped (a run killed mid-write); they are evaluated again.",
                      stacklevel=3)
    if torn or bad is not None:
        from ..jsonl import json_default

        # rewritten with the complete records only, so the next append starts on a line of its own
        write_text_atomic(log_file, "".join(json.dumps(r, default=json_default, sort_keys=True) + "\n" for r in logged))
    return logged


class RunLog:
    """A search's state: the log it resumes from, the records so far (by content hash too), the best;
    *ev* evaluates the candidates (``ev.run(designs)``: their results, in order)."""

    def __init__(self, out: Path, logged: list[dict], ev):
        self.out, self.logged, self.ev = out, logged, ev
        # by candidate index, not by line: a torn or dropped line loses its candidate only, and records
        # appended after a resume (out of order) are found on the next one
        self.logged_by_i: dict[int, dict] = {}
        for r in logged:
            if isinstance(r.get("i"), int):
                self.logged_by_i.setdefault(r["i"], r)
        self.log_file = out / "evaluations.jsonl"
        self.by_hash: dict[str, dict] = {}
        self.history: list[dict] = []
        self.reused = self.evaluated = 0
        self.best: dict | None = None
        self.t_start = time.perf_counter()

    def _plan(self, points, designs) -> tuple[list[str], list[dict]]:
        """Per candidate "log" (the resumed log has it), "dup" (an equal design is known) or "eval"."""
        plan, todo, pending = [], [], set()
        for j, (x, d) in enumerate(zip(points, designs)):
            i = len(self.history) + j
            old = self.logged_by_i.get(i)
            if old is not None and np.allclose(old["x"], x, rtol=0, atol=1e-12) and old["content_hash"] == d.content_hash:
                plan.append("log")
            elif d.content_hash in self.by_hash or d.content_hash in pending:
                plan.append("dup")
            else:
                plan.append("eval")
                pending.add(d.content_hash)
                todo.append(d.to_dict())
        return plan, todo

    def take(self, points: list[np.ndarray], designs) -> list[dict]:
        """Score a generation in order: from the log (a resumed run), as a duplicate of an equal
        design, or evaluated; each record is appended to the log as soon as it is known."""
        from ..optics.designs import design_from_dict, design_to_toml

        first_i = len(self.history)
        plan, todo = self._plan(points, designs)
        results = self.ev.run(todo)  # an iterator, in order: serial candidates are evaluated as it is read
        for j, kind in enumerate(plan):
            x, d, i = points[j], designs[j], first_i + j
            if kind == "log":
                rec = self.logged_by_i[i]
                self.reused += 1
            elif kind == "eval":
                rec = {**next(results), "x": list(map(float, x)), "content_hash": d.content_hash, "design": d.to_dict(), "i": i}
                self.evaluated += 1
            else:
                src = self.by_hash[d.content_hash]
                rec = {**src, "x": list(map(float, x)), "i": i, "duplicate_of": src["i"]}
            if rec.get("duplicate_of") is None:
                self.by_hash.setdefault(rec["content_hash"], rec)
            if kind != "log":
                rec = sealed(rec)
                append_record(self.log_file, rec)
            self.history.append(rec)
            if rec["feasible"] and (self.best is None or rec["score"] > self.best["score"]):
                self.best = rec
                write_output(self.out, "best.toml", design_to_toml(design_from_dict({**rec["design"], "name": "optimized"})))
        return self.history[first_i:]
