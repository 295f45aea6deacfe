"""``--json`` on the commands that do work (psf, simulate, reconstruct, capture): the human output
(progress, tables, notes) goes to stderr and one JSON object, the run's summary, to stdout, so
``focalsweep psf ... --json | jq .out`` works."""

from __future__ import annotations

import contextlib
import json
import sys

from .jsonl import json_default


@contextlib.contextmanager
def json_summary(on: bool, *consoles):
    """Yields a dict to fill; with *on*, the rich *consoles* write to stderr meanwhile and the dict
    is printed as JSON on stdout when the block ends without an error (or with typer.Exit, whose
    exit code stands: a batch with failures still says what it did)."""
    import typer

    summary: dict = {}
    if not on:
        yield summary
        return
    saved = [getattr(c, "_file", None) for c in consoles]
    for c in consoles:
        c.file = sys.stderr
    try:
        yield summary
    except typer.Exit:
        _emit(summary)
        raise
    finally:
        for c, f in zip(consoles, saved):
            c.file = f
    _emit(summary)


def _emit(summary: dict) -> None:
    print(json.dumps(_plain(summary), indent=2, default=json_default, allow_nan=False))


def _plain(obj):
    """JSON has no infinity: non-finite numbers become "inf" / "-inf" / "nan" (as `plan --json` writes them)."""
    import math

    import numpy as np

    if isinstance(obj, np.ndarray):
        obj = obj.tolist()
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else ("nan" if math.isnan(obj) else ("inf" if obj > 0 else "-inf"))
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj
