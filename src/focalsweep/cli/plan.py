"""``focalsweep plan`` (Eq. 1) and ``focalsweep design`` (a lens's height map and preview)."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Optional

import typer
import typer.core
from rich.markup import escape
from rich.table import Table

from ..renames import old_option
from .common import app, console, err


# --------------------------------------------------------------------------------------------
@app.command()
def plan(
    focal_length_mm: float = typer.Option(50.0, "--focal-length-mm", help="Nominal focal length f."),
    near_m: float = typer.Option(1.5, "--near-m", help="Nearest object distance."),
    far_m: float = typer.Option(9.0, "--far-m", help="Farthest object distance (inf allowed)."),
    sweep_length_mm: float = typer.Option(0.5, "--sweep-length-mm", help="Sensor travel during the exposure, s of Eq. 1 (mm)."),
    _old: Optional[str] = old_option("--sweep-mm", "--sweep-length-mm", "the sensor's travel during the exposure, mm"),
    foci: Optional[int] = typer.Option(None, "--foci", help="Check this number of foci instead of the minimum."),
    delta_f_mm: Optional[float] = typer.Option(None, "--delta-f-mm", help="Check this focal span Δf."),
    as_json: bool = typer.Option(False, "--json", help="Print the plan as JSON."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Write Fig. 1 (image vs object distance) as PNG."),
):
    """Plan a multi-focal sweep with the thin-lens law (Eq. 1)."""
    from ..figures import check_png_target
    from ..optics.thinlens import plan_sweep, plot_plan

    if plot:
        check_png_target(plot, "--plot")
    p = plan_sweep(focal_length_mm, near_m, far_m, sweep_length_mm, foci=foci, delta_f_mm=delta_f_mm)
    if plot:
        plot_plan(p, plot)
    if as_json:
        print(json.dumps(p.to_json(), indent=2))
        return
    _print_plan(p)
    if plot:
        console.print(f"Fig. 1 written to {plot}")


def _print_plan(p) -> None:
    t = Table(title=f"Sweep plan (Eq. 1): f = {p.focal_length_mm:g} mm, objects {p.near_m:g}–{p.far_m:g} m, s = {p.sweep_length_mm:g} mm")
    t.add_column("quantity")
    t.add_column("value")
    t.add_row("image-side range l", f"{p.image_range_mm:.3f} mm ({p.image_far_mm:.3f}–{p.image_near_mm:.3f} mm)")
    t.add_row("minimum foci N ≥ l/s", f"{p.min_foci}")
    t.add_row("minimum focal span Δf ≥ (N−1)l/N", f"{p.min_delta_f_mm:.3f} mm")
    t.add_row("chosen foci / Δf", f"{p.foci} / {p.delta_f_mm:.3f} mm")
    t.add_row("focal lengths", " / ".join(f"{f:g}" for f in p.focal_lengths_mm) + " mm")
    t.add_row("sensor sweep", f"{p.sensor_range_mm[0]:.2f}–{p.sensor_range_mm[1]:.2f} mm")
    t.add_row("single focus would sweep", f"{p.single_focus_sensor_range_mm[0]:.2f}–{p.single_focus_sensor_range_mm[1]:.2f} mm")
    for c in p.coverage:
        far = "∞" if math.isinf(c.far_m) else f"{c.far_m:.2f}"
        t.add_row(f"  f = {c.focal_length_mm:g} mm in focus for", f"{c.near_m:.2f}–{far} m")
    console.print(t)
    for w in p.warnings:
        console.print(f"[yellow]note:[/yellow] {w}")


# --------------------------------------------------------------------------------------------
@app.command()
def design(
    spec: str = typer.Argument(..., help="tri-focal, novem-focal, fresnel, or a design TOML file."),
    out: Path = typer.Option(Path("designs"), "--out", help="Output folder."),
    grid: int = typer.Option(1024, "--grid", help="Height-map pixels per side."),
    supersample: int = typer.Option(4, "--supersample", help="Sub-samples per side for step/edge pixels."),
    as_json: bool = typer.Option(False, "--json", help="Print a JSON summary on stdout (the rest goes to stderr)."),
):
    """Design a multi-focal diffractive lens: TOML, height map (NPY, 16-bit TIFF), preview PNG."""
    from ..optics.designs import resolve_design
    from ..optics.export import design_paths, write_design
    from ..paths import check_not_input, check_output_dir
    from ..summary import json_summary

    check_output_dir(out)
    d = resolve_design(spec)
    check_not_input(list(design_paths(d, out).values()), [spec])  # design mine.toml --out . would rewrite mine.toml
    t0 = time.perf_counter()
    with json_summary(as_json, console) as summary:
        with err.status(f"design {escape(d.name)}: height map {grid} x {grid} ({supersample}² sub-samples at steps), "
                        "TIFF, preview"):
            paths = write_design(d, out, grid=grid, supersample=supersample)
        rep = d.fabrication_report()
        console.print(
            f"[bold]{escape(d.name)}[/bold] {escape(f'[{d.content_hash}]')}: {len(d.foci)} foci, {d.fusion.scheme}, "
            f"{d.levels} levels, {2 * d.phase_order}π; finest zone {rep['finest_zone_um']:.2f} µm, "
            f"finest level {rep['finest_level_um']:.2f} µm, etch depth {rep['max_etch_depth_um']:.2f} µm "
            f"({time.perf_counter() - t0:.1f} s)"
        )
        for kind, p in paths.items():
            console.print(f"  {kind:5s} {p}")
        summary.update(design=d.name, content_hash=d.content_hash, files={k: str(p) for k, p in paths.items()},
                       fabrication=rep, seconds=time.perf_counter() - t0)

