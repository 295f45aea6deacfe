"""``focalsweep export``: lithography masks of a design."""

from __future__ import annotations

import json
import time
from pathlib import Path

import typer
import typer.core
from rich.markup import escape
from rich.table import Table

from ..choices import MaskFormat
from ..errors import FocalSweepError
from .common import app, console, err


# --------------------------------------------------------------------------------------------
@app.command()
def export(
    design_spec: str = typer.Argument(..., metavar="DESIGN", help="tri-focal, novem-focal, fresnel, a design TOML, or a "
                                      "PSF table that records its design."),
    out: Path = typer.Option(..., "--out", help="The mask file to write (e.g. lens.gds); its report goes beside it as .json."),
    fmt: MaskFormat = typer.Option("gds", "--format", help="gds: GDSII, one cell per binary mask (gdstk)."),
    tolerance_um: float = typer.Option(0.05, "--tolerance-um", help="Largest distance of a polygon edge from the true arc."),
    allow_small: bool = typer.Option(False, "--allow-small", help="Export zones narrower than the design's min_feature_um "
                                     "(listed in the report) instead of refusing."),
    as_json: bool = typer.Option(False, "--json", help="Print the report as JSON on stdout (the rest goes to stderr)."),
):
    """Lithography masks of a design: k binary masks for 2^k levels (mask j etches 2^j level heights),
    one set per level height, alignment crosses on every mask, and a report per mask."""
    from ..optics.designs import resolve_design
    from ..optics.masks import write_gds
    from ..paths import atomic_write, check_not_input, check_output_file, check_replaceable
    from ..summary import json_summary

    check_output_file(out)
    check_not_input([out], [design_spec])  # the design given is never replaced, whatever its name
    if out.suffix.lower() not in (".gds", ".gds2", ".gdsii"):  # lens.txt once received GDSII bytes
        raise FocalSweepError(f"--out {out}: the mask is a GDSII file (name it .gds, e.g. {out.with_suffix('.gds')}); its "
                              "report goes beside it as NAME.json (nothing was written).")
    report_path = out.with_suffix(".json")
    check_output_file(report_path)
    check_not_input([out, report_path], [design_spec])  # the report beside the mask is not the design either
    check_replaceable(out, "GDSII mask")  # a user's other file named as the mask is refused, never overwritten
    _check_report_is_ours(report_path)
    d = resolve_design(design_spec)
    with json_summary(as_json, console) as summary:
        t0 = time.perf_counter()
        with err.status(f"export {escape(d.name)}: {d.levels} levels as binary masks ({fmt})"):
            rep = write_gds(d, out, tolerance_um=tolerance_um, allow_small=allow_small)
        rep["seconds"] = time.perf_counter() - t0
        with atomic_write(report_path, "w") as fh:
            json.dump(rep, fh, indent=2)
        t = Table(title=f"{d.name} {escape(f'[{d.content_hash}]')}: {len(rep['masks'])} masks, {rep['file_bytes'] / 1e6:.1f} MB")
        for col in ("cell", "layer", "etch depth", "polygons", "smallest feature"):
            t.add_column(col)
        for m in rep["masks"]:
            t.add_row(m["cell"], str(m["layer"]), f"{m['etch_depth_um']:.4f} um", str(m["polygons"]),
                      f"{m['smallest_feature_um']:.3f} um")
        console.print(t)
        if rep["slivers_merged"]:
            console.print(f"{rep['slivers_merged']} partial zone(s) narrower than {d.min_feature_um:g} um at region boundaries "
                          f"given to their neighbours ({rep['sliver_area_mm2']:.4f} mm² in all)")
        for w in rep["below_min_feature"]:
            console.print(f"[yellow]below min_feature_um:[/yellow] {escape(w)}")
        console.print(f"wrote {out} and {report_path} in {rep['seconds']:.1f} s", highlight=False)
        summary.update(rep, report=str(report_path))


def _check_report_is_ours(report_path: Path) -> None:
    """The mask's report goes beside it as NAME.json: a file of that name that is not an export
    report (the user's own) is refused, never replaced."""
    if not report_path.exists():
        return
    try:
        doc = json.loads(report_path.read_text())
        ours = isinstance(doc, dict) and {"design_hash", "masks", "tolerance_um"} <= doc.keys()
    except (OSError, ValueError):
        ours = False
    if not ours:
        raise FocalSweepError(f"{report_path} exists and is not a mask report of `focalsweep export` (the report goes "
                              "beside the mask as NAME.json): move it, or choose another --out.")

