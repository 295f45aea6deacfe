"""``focalsweep bench``: the same workloads on every OpenCL device, side by side."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
import typer.core
from rich.table import Table

from ..errors import FocalSweepError
from .common import app, console, measure_default


# --------------------------------------------------------------------------------------------
@app.command()
def bench(
    device: Optional[list[str]] = typer.Option(None, "--device", help="Device pattern (repeatable)."),
    all_devices: bool = typer.Option(False, "--all-devices", help="Every real OpenCL device (simulators: --simulators)."),
    simulators: bool = typer.Option(False, "--simulators", help="With --all-devices: time Oclgrind too (very slow)."),
    workload: str = typer.Option("all", "--workload", help="fft, psf, solve, pipeline or all."),
    size: str = typer.Option("S", "--size", help="S, M or L (fixed, documented inputs)."),
    repeat: int = typer.Option(3, "--repeat", help="Timed repeats per case (after a warm-up)."),
    out: Path = typer.Option(Path("bench-results"), "--out", help="Output folder (JSON, markdown, PNG)."),
    compare_with: Optional[Path] = typer.Option(None, "--compare", help="An earlier bench JSON to compare against."),
):
    """The same workloads on every OpenCL device, side by side, with what accuracy costs in time."""
    from ..benchmark import SIZES, WORKLOADS, compare, run_bench, write_report
    from ..paths import check_output_dir
    from ..runtime.device import Device, opencl_devices, select_device

    check_output_dir(out)
    if size not in SIZES:
        raise FocalSweepError(f"--size must be one of {', '.join(SIZES)}, got {size!r}.")
    wls = list(WORKLOADS) if workload == "all" else [workload]
    if any(w not in WORKLOADS for w in wls):
        raise FocalSweepError(f"--workload must be one of {', '.join(WORKLOADS)} or all, got {workload!r}.")
    if repeat < 1:
        raise FocalSweepError("--repeat must be >= 1.")
    old = None
    if compare_with:
        try:
            old = json.loads(Path(compare_with).read_text())
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise FocalSweepError(f"cannot read {compare_with} as a bench JSON ({exc}).") from None
        from ..benchmark import SCHEMA_VERSION

        if not isinstance(old, dict) or old.get("schema_version") != SCHEMA_VERSION or not isinstance(old.get("devices"), list):
            raise FocalSweepError(f"{compare_with} is not a focalsweep bench result (schema_version {SCHEMA_VERSION} with a "
                                  "devices list); pass a JSON written by `focalsweep bench`.")
    if all_devices:
        devs = [(i.label, (lambda d=d: Device(d))) for d, i in opencl_devices() if simulators or not i.is_simulator]
    elif device:
        for pattern in device:  # a pattern no device matches is the user's error: said before any work, not in a table cell
            select_device(pattern)
        devs = [(p, (lambda p=p: select_device(p))) for p in device]
    else:
        measure_default(None)
        devs = [("default", select_device)]
    with console.status("benchmark") as status:
        result = run_bench(devs, wls, size, repeat, progress=lambda lab, w: status.update(f"{lab}: {w}"))
    paths = write_report(result, out)
    t = Table(title=f"focalsweep bench (size {size}, {repeat} repeats)" + (" — interrupted" if result["interrupted"] else ""))
    for col in ("device", "workload", "case", "ours [s]", "reference [s]", "ratio", "accuracy"):
        t.add_column(col)
    for d in result["devices"]:
        for e in d["errors"]:
            t.add_row(d["label"], e["workload"], f"[red]failed: {e['error'][:80]}[/red]", "", "", "", "")
        for c in d["cases"]:
            r = c.get("reference")
            t.add_row(d["label"][:28], c["workload"], c["name"], f"{c['ours']['median_s']:.4f}",
                      f"{r['median_s']:.4f}" if r else "–", f"{c['ratio_reference_over_ours']:.2f}x" if r else "–",
                      ", ".join(f"{k} {v:.1e}" for k, v in c["accuracy"].items()))
    console.print(t)
    for k, p in paths.items():
        console.print(f"  {k:4s} {p}")
    if old is not None:
        ct = Table(title=f"compared with {compare_with}")
        for col in ("device", "case", "old [s]", "new [s]", "speed-up", ""):
            ct.add_column(col)
        rows_cmp = compare(result, old)
        if not rows_cmp:
            console.print(f"[yellow]note:[/yellow] {compare_with} has no (device, workload, case) in common with this run.")
        for r in rows_cmp:
            ct.add_row(r["device"], f"{r['workload']}: {r['case']}", f"{r['old_s']:.4f}", f"{r['new_s']:.4f}",
                       f"{r['speedup']:.2f}x", "[bold]changed[/bold]" if r["significant"] else "within spread")
        console.print(ct)

