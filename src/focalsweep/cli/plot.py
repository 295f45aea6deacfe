"""``focalsweep plot``: a figure from a file focalsweep wrote."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
import typer.core

from ..errors import FocalSweepError
from .common import app, console


# --------------------------------------------------------------------------------------------
@app.command()
def plot(
    kind: str = typer.Argument(..., metavar="KIND", help="psf-grid, mtf, sweep-log, measured-vs-simulated, convergence "
                                "or search."),
    files: list[Path] = typer.Argument(..., metavar="FILE...", help="What KIND draws from: a PSF table (psf-grid, mtf), "
                                       "a capture frame manifest (sweep-log), a measured and a simulated table "
                                       "(measured-vs-simulated), a reconstruction sidecar made with --tol (convergence), "
                                       "a search's evaluations.jsonl (search)."),
    out: Optional[Path] = typer.Option(None, "--out", help="PNG to write (default: FILE with -KIND.png)."),
    depth_m: Optional[float] = typer.Option(None, "--depth-m", help="measured-vs-simulated: the depth to compare."),
    as_json: bool = typer.Option(False, "--json", help="Print a JSON summary on stdout (the rest goes to stderr)."),
):
    """Draw a figure from a file focalsweep wrote (each KIND is also a function of focalsweep.plots)."""
    from ..figures import check_png_target, save_png
    from ..paths import check_not_input
    from ..plots import KINDS

    if kind not in KINDS:
        raise FocalSweepError(f"unknown figure {kind!r}; use one of: " + "; ".join(f"{k} ({v[1]})" for k, v in KINDS.items()))
    need = 2 if kind == "measured-vs-simulated" else 1
    if len(files) != need:
        raise FocalSweepError(f"plot {kind} takes {KINDS[kind][1]}; got {len(files)} file(s).")
    for f in files:
        if not f.is_file():
            raise FocalSweepError(f"{f} does not exist (plot {kind} takes {KINDS[kind][1]}).")
    target = out or files[0].with_name(f"{files[0].stem}-{kind}.png")
    check_not_input(target, files)
    check_png_target(target)
    fn = KINDS[kind][0]
    try:
        fig = fn(*files, depth_m=depth_m) if kind == "measured-vs-simulated" else fn(files[0])
    except (UnicodeDecodeError, ValueError, KeyError, TypeError, AttributeError) as exc:
        if isinstance(exc, FocalSweepError):
            raise
        raise FocalSweepError(f"{' and '.join(map(str, files))}: not {KINDS[kind][1]} "
                              f"({type(exc).__name__}: {exc}); pass the file that kind is drawn from.") from None
    from ..summary import json_summary

    with json_summary(as_json, console) as summary:
        save_png(fig, target)
        console.print(f"figure {target}", highlight=False)
        summary.update(kind=kind, inputs=[str(f) for f in files], figure=str(target))

