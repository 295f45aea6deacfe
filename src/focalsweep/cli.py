"""The ``focalsweep`` command line."""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Optional

import numpy as np
import typer
import typer.core
from rich.console import Console
from rich.logging import RichHandler
from rich.markup import escape
from rich.table import Table

from .choices import Accuracy, Boundary, Channels, FFTName, MaskFormat, Precision, PSFMethod, Sensor, Spectrum, Transform
from .errors import FocalSweepError
from .renames import old_option

EXIT_OK, EXIT_INTERNAL, EXIT_BAD_INPUT, EXIT_SOME_FAILED = 0, 1, 2, 3

VERBOSITY_FLAGS = ("-v", "-vv", "-vvv", "--verbose", "-q", "--quiet")


class _Group(typer.core.TyperGroup):
    """The top-level command group: -v / -q are accepted anywhere (``focalsweep psf ... -v``), as
    users type them; they are moved before the subcommand, where the callback reads them."""

    def parse_args(self, ctx, args):
        end = args.index("--") if "--" in args else len(args)
        flags = [a for a in args[:end] if a in VERBOSITY_FLAGS]
        rest = [a for a in args[:end] if a not in VERBOSITY_FLAGS] + args[end:]
        return super().parse_args(ctx, flags + rest)


app = typer.Typer(
    cls=_Group,
    add_completion=False,
    no_args_is_help=True,
    help="Focal sweep imaging with multi-focal diffractive optics, on OpenCL.",
)
console = Console(stderr=False)
err = Console(stderr=True)


def _setup_logging(verbose: int, quiet: bool = False) -> None:
    level = logging.ERROR if quiet else logging.WARNING - 10 * verbose
    handler = RichHandler(console=err, show_time=False, show_path=False, markup=False)
    root = logging.getLogger("focalsweep")
    root.handlers[:] = [handler]
    root.setLevel(max(level, logging.DEBUG))
    root.propagate = False


def _version(value: bool) -> None:
    if value:
        from . import __version__

        print(f"focalsweep {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    verbose: int = typer.Option(0, "--verbose", "-v", count=True, help="More log output (-vv: debug); anywhere on the line."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="Only errors in the log output; anywhere on the line."),
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version and exit."),
):
    _setup_logging(verbose, quiet)


# --------------------------------------------------------------------------------------------
DeviceOpt = typer.Option(None, "--device", help="A runtime's name (pocl, intel, oclgrind, nvidia, amd), gpu/cpu, or a "
                                               "platform/device name substring (or FOCALSWEEP_DEVICE).")


def _measure_default(pattern) -> None:
    """With no device asked for: measure which real device is fastest, once per machine (where
    several are present and none is recorded; workloads.measure_default), and say so."""
    import os

    if pattern or os.environ.get("FOCALSWEEP_DEVICE"):
        return
    from .device import candidates_for_default
    from .device_choice import cached
    from .workloads import measure_default

    cands = candidates_for_default()
    if len(cands) > 1 and cached(cands) is None:
        with err.status(f"measuring which of {len(cands)} OpenCL devices is fastest (once per machine)"):
            rec = measure_default()
        err.print("default device measured: " + ", ".join(f"{k} {v:.3f} s" for k, v in rec["seconds"].items())
                  + "".join(f"; {k} could not run it" for k in rec.get("failed", {})))
PrecisionOpt = typer.Option(None, "--precision", help="float32 (default) or float64.")
FFTOpt = typer.Option(None, "--fft", help="Force an FFT backend: host, vkfft or reikna (or FOCALSWEEP_FFT).")


def _parse_shape(text: str) -> tuple[int, int]:
    try:
        a, b = (int(t) for t in text.lower().split("x"))
    except ValueError:
        raise FocalSweepError(f"shape {text!r} must look like 1024x1024.") from None
    if not (1 <= a <= 65536 and 1 <= b <= 65536):
        raise FocalSweepError(f"shape {text!r}: both sides must be 1-65536 pixels (e.g. 1024x1024).")
    return a, b


@app.command()
def devices(
    as_json: bool = typer.Option(False, "--json", help="Machine-readable output."),
    measure: bool = typer.Option(True, "--measure/--no-measure", help="Measure the FFT backends."),
    fft_shape: str = typer.Option("1024x1024", "--fft-shape", help="Transform size used to choose the backend."),
    fft: Optional[FFTName] = FFTOpt,
    tune: bool = typer.Option(False, "--tune", help="Sweep the hot kernels' work-group / vector width on each "
                              "device where no choice is cached (seconds per device; Oclgrind is not timed)."),
):
    """List every OpenCL platform and device (every runtime the ICD loader sees, focalsweep/icd.py),
    the default device and how it was chosen, the FFT backend chosen for each, and the hot
    kernels' measured work-group / vector-width choices (focalsweep/tuning.py)."""
    from .device import Device, _all_cl_devices, last_choice, select_device
    from .fft import available_backends, choose_backend, fast_shape
    from .icd import vendors_state

    shape = _parse_shape(fft_shape)
    rows = []
    try:
        _measure_default(None)
        default = select_device().info.label
        chosen = last_choice()
    except FocalSweepError as exc:
        default, chosen = None, {"error": str(exc)}
    for cl_dev, info in _all_cl_devices():
        row = info.as_dict()
        row["default"] = info.label == default
        if measure:
            try:
                dev = Device(cl_dev)
                row["fft_backends"] = {k: (v or "available") for k, v in available_backends(dev).items()}
                choice = choose_backend(dev, shape, dev.complex_dtype, override=fft)
                row["fft"] = {
                    "backend": choice.name,
                    "source": choice.source,
                    "shape": list(shape),
                    "dtype": choice.dtype,
                    "padded_shapes": {k: list(fast_shape(shape, k)) for k in choice.times_ms},
                    "times_ms": choice.times_ms,
                }
                from .psf.propagate import device_rates
                from .psf.transforms import Gemm

                g = Gemm(dev, "auto")
                row["psf_transform_rates"] = {**device_rates(dev, g), "gemm_kind": g.kind, "gemm_tile": g.tile}
                from . import tuning
                from .workloads import tune_kernels

                row["kernel_tuning"] = tune_kernels(dev) if tune and not info.is_simulator else tuning.records(dev)
            except Exception as exc:  # report and continue with the next device
                row["fft"] = {"error": f"{type(exc).__name__}: {exc}"}
        rows.append(row)
    failed = [r["fft"]["error"] for r in rows if "error" in r.get("fft", {})]
    if fft is not None and rows and len(failed) == len(rows):  # the backend asked for runs nowhere: an error, not a cell
        raise FocalSweepError(f"--fft {getattr(fft, 'value', fft)}: {failed[0]}")
    vendors = vendors_state()
    from . import BLAS_THREAD_TIMEOUT

    if as_json:
        print(json.dumps({"vendors": vendors, "default": {**chosen, "label": default}, "devices": rows,
                          "blas_thread_timeout": BLAS_THREAD_TIMEOUT}, indent=2))
        return
    console.print(f"ICD vendors: {vendors.get('folder')} ({vendors.get('reason')})")
    console.print(f"host BLAS (the PSF engine's products on a CPU device): {BLAS_THREAD_TIMEOUT}")
    how = chosen.get("measured")
    console.print(f"default device: {default}" + (f" (fastest on a short solve, {how['source']}: " + ", ".join(
        f"{k} {v:.3f} s" for k, v in how.get("seconds", {}).items()) + ")" if how else
        (" (the only real device)" if default and not chosen.get("pattern") else "")))
    for label, why in ((how or {}).get("failed") or {}).items():
        console.print(f"not a candidate: {label}: {why}")
    table = Table(title="OpenCL devices")
    for col in ("platform", "device", "type", "CU", "memory", "fp64", "FFT backend (measured)", "kernels (tuned)"):
        table.add_column(col)
    for r in rows:
        fftd = r.get("fft", {})
        if "error" in fftd:
            ftxt = f"[red]{fftd['error']}[/red]"
        elif fftd:
            t = fftd.get("times_ms", {})
            ftxt = fftd["backend"] + (
                " (" + ", ".join(f"{k} {v:.1f} ms" for k, v in sorted(t.items(), key=lambda kv: kv[1])) + ")"
                if t else f" ({fftd['source']})"
            )
            ftxt += f" @ {fftd['shape'][0]}x{fftd['shape'][1]} {fftd['dtype']}"
        else:
            ftxt = "-"
        table.add_row(
            f"{r['platform_name']}\n{' '.join(r['platform_version'].split()[:4])}",
            r["device_name"] + (" (default)" if r["default"] else ""),
            r["device_type"],
            str(r["compute_units"]),
            f"{r['global_mem_bytes'] / 2**30:.1f} GiB",
            "yes" if r["fp64"] else "no",
            ftxt,
            "\n".join(f"{k} {v['choice']} ({v['source']})" for k, v in sorted(r.get("kernel_tuning", {}).items()))
            or ("-" if not measure else "none cached (--tune)"),
        )
    console.print(table)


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
    from .optics.thinlens import plan_sweep, plot_plan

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
):
    """Design a multi-focal diffractive lens: TOML, height map (NPY, 16-bit TIFF), preview PNG."""
    from .optics.doe import resolve_design
    from .optics.export import write_design
    from .paths import check_output_dir

    check_output_dir(out)
    d = resolve_design(spec)
    t0 = time.perf_counter()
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


# --------------------------------------------------------------------------------------------
@app.command()
def demo(
    out: Path = typer.Option(Path("focalsweep-demo"), "--out", help="Output folder."),
    device: Optional[str] = DeviceOpt,
    precision: Optional[Precision] = PrecisionOpt,
    fft: Optional[FFTName] = FFTOpt,
    accuracy: Accuracy = typer.Option("default", "--accuracy", help="fast (the fast PSF preset, 128-row images, 25 + 25 "
                                      "iterations, coarser render halos), default or high (the PSF accuracy preset)."),
    grid: Optional[int] = typer.Option(None, "--grid", help="Height-map pixels per side for the previews (default 512; "
                                       "256 with --accuracy fast)."),
    rows: Optional[int] = typer.Option(None, "--rows", help="Image height of the simulated captures (default 256; 128 "
                                       "with --accuracy fast)."),
):
    """The main job: plan the sweep, design both lenses, compute their swept PSFs, simulate
    captures of bundled images at 1.5-9 m, reconstruct (TV, TV + cross-channel), write figures,
    tables, captures and reconstructions (OUT/demo.log has the whole log)."""
    from .demo import run_demo
    from .device import select_device
    from .fft import choose_backend
    from .paths import check_output_dir

    check_output_dir(out)
    stages: list[tuple[str, float]] = []
    t_all = time.perf_counter()
    with _demo_log(out) as notes:
        t0 = time.perf_counter()
        _measure_default(device)
        dev = select_device(device, precision=precision)
        choice = choose_backend(dev, (3, 256 + 192, 384 + 192), dev.real_dtype, override=fft)
        stages.append(("device + FFT choice", time.perf_counter() - t0))
        console.print(f"[bold]device[/bold]  {dev.describe()}")
        console.print(f"[bold]FFT[/bold]     {choice.describe()}")
        with err.status("demo") as status:
            res = run_demo(out, device=dev, accuracy=accuracy, grid=grid, stages=stages, rows=rows, fft=fft,
                           progress=lambda text: status.update(f"demo: {escape(text)}"),
                           on_stage=lambda name, sec: err.print(f"  done: {escape(name)} ({sec:.1f} s)", highlight=False))
    t = Table(title=f"Reconstruction (PSNR dB / SSIM), {res['rows']}-row images, 0.5 % noise")
    for col in ("lens", "image", "depth", "degraded", "TV only", "TV + cross"):
        t.add_column(col)
    for r in res["results"]:
        t.add_row(r["lens"], r["image"], f"{r['depth_m']:g} m", f"{r['psnr_degraded']:.2f} / {r['ssim_degraded']:.3f}",
                  f"{r['psnr_tv']:.2f} / {r['ssim_tv']:.3f}", f"{r['psnr_cross']:.2f} / {r['ssim_cross']:.3f}")
    console.print(t)
    ts = Table(title=f"focalsweep demo → {out}")
    ts.add_column("stage")
    ts.add_column("wall time", justify="right")
    for name, sec in stages:
        ts.add_row(name, f"{sec:.2f} s")
    ts.add_row("[bold]total[/bold]", f"[bold]{time.perf_counter() - t_all:.2f} s[/bold]")
    console.print(ts)
    console.print(_demo_notes(res, notes), highlight=False)
    console.print(f"files in {out}/: tables/ (PSF tables), captures/ and reconstructions/ (TIFF + JSON sidecar), "
                  "fig*.png, results.md, designs/, demo.log", highlight=False)
    console.print(f"next: focalsweep reconstruct {out / 'captures' / 'tri-focal'} --psf {out / 'tables' / 'tri-focal.h5'} "
                  f"--out reconstructions;  focalsweep plot psf-grid {out / 'tables' / 'tri-focal.h5'}", highlight=False)


@contextlib.contextmanager
def _demo_log(out: Path):
    """OUT/demo.log gets the whole log (compiler output, every note, Python warnings); the terminal
    shows the warnings the demo did not cause by design. The demo's windows miss light on purpose
    and its presets sample coarsely on purpose (records the library marks ``note``): those are
    collected (yielded list) for one summary, shown on the terminal with -v."""
    root = logging.getLogger("focalsweep")
    notes: list[logging.LogRecord] = []
    level = root.level
    verbose = level < logging.WARNING

    def by_design(record: logging.LogRecord) -> bool:
        if getattr(record, "note", None) in ("energy", "sampling"):
            notes.append(record)
            return verbose  # -v: shown as well
        return True

    out.mkdir(parents=True, exist_ok=True)
    fh = logging.FileHandler(out / "demo.log", mode="w", encoding="utf-8")
    fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    terminal = [(h, h.level) for h in root.handlers]
    root.setLevel(logging.DEBUG)  # the file gets everything; the terminal handlers keep the chosen level
    for h, was in terminal:
        h.setLevel(max(level, was))
        h.addFilter(by_design)
    root.addHandler(fh)
    pyw = logging.getLogger("py.warnings")
    pyw.addHandler(fh)
    logging.captureWarnings(True)
    try:
        yield notes
    finally:
        logging.captureWarnings(False)
        pyw.removeHandler(fh)
        root.removeHandler(fh)
        for h, was in terminal:
            h.removeFilter(by_design)
            h.setLevel(was)
        root.setLevel(level)
        fh.close()


def _demo_notes(res: dict, notes: list) -> str:
    """The demo's expected physics, said once: how much light the solver's kernel and the render's
    window hold per lens and channel (the tables record it), and how many sampling notes the log has."""
    lines = ["[bold]by design[/bold] (fractions of the light entering the aperture; OUT/demo.log and results.md have "
             "the details): the captures are rendered with the 96 px kernel inside the light around it, and the "
             "reconstruction's model holds the same (its 256 px near kernels, the far light subtracted); the rest of the "
             "light lands farther out (far diffraction orders)."]
    for lens, table in res["tables"].items():
        core, wide = 1 - table.energy(), 1 - res["wide"][lens].energy()
        lines.append(f"  {lens}: in the 96 px kernel " + ", ".join(
            f"{c} {core[i].min():.0%}-{core[i].max():.0%}" for i, c in enumerate(table.channels))
            + f"; in the render's {res['wide'][lens].psf.shape[-1]} px window " + ", ".join(
            f"{c} {wide[i].min():.0%}-{wide[i].max():.0%}" for i, c in enumerate(table.channels)))
    sampling = {r.getMessage() for r in notes if getattr(r, "note", None) == "sampling"}
    if sampling:
        lines.append(f"  {len(sampling)} PSF sampling note(s) of the accuracy preset (its error is measured in "
                     "docs/accuracy.md) are in demo.log.")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
@app.command()
def psf(
    design_spec: str = typer.Argument(..., metavar="DESIGN", help="tri-focal, novem-focal, fresnel, ideal, or a design TOML."),
    sensor: Sensor = typer.Option("gs3", "--sensor", help="gs3 (6.45 um pixels) or synthetic (5 um)."),
    depths_m: str = typer.Option("1.5:9:11", "--depths-m", help="NEAR:FAR:COUNT (even in 1/u) or a list (inf allowed)."),
    sensor_range_mm: str = typer.Option("50.75:51.25", "--sensor-range-mm",
                                        help="Sensor distances behind the lens during the sweep, START:END in mm (or one "
                                             "distance: a static sensor); `plan` prints them as 'sensor sweep'."),
    _old: Optional[str] = old_option("--sweep-mm", "--sensor-range-mm START:END",
                                     "the sensor's distances behind the lens, e.g. 50.75:51.25; the travel length of "
                                     "plan and capture is --sweep-length-mm"),
    channels: Channels = typer.Option("rgb", "--channels", help="rgb or mono (green)."),
    spectrum: Spectrum = typer.Option("narrowband", "--spectrum", help="narrowband (10 nm FWHM) or broadband (Bayer-like)."),
    out: Path = typer.Option(Path("psf.h5"), "--out", help="Output HDF5 table."),
    accuracy: Accuracy = typer.Option("default", "--accuracy", help="fast, default or high."),
    window: str = typer.Option("64", "--window", help="PSF window in sensor pixels, or auto: the smallest that holds "
                                                      "--energy-target of the light reaching any window (computed at "
                                                      "--max-window, then cropped)."),
    max_window: int = typer.Option(512, "--max-window", help="With --window auto: the widest window considered."),
    energy_target: float = typer.Option(0.995, "--energy-target", help="With --window auto: the share of the light to hold."),
    wavelength_samples: Optional[int] = typer.Option(None, "--wavelength-samples", min=1,
                                                     help="Propagated wavelengths per channel (bins of its spectrum; "
                                                          "preset: fast 1, default 3, high 5)."),
    sweep_samples: Optional[int] = typer.Option(None, "--sweep-samples", min=1,
                                                help="Sensor positions integrated over the sweep (default: from the "
                                                     "preset's sweep factor and the defocus the sweep spans)."),
    pupil_n: Optional[int] = typer.Option(None, "--pupil-n", min=16,
                                          help="2D path: pupil samples per side (preset: fast 512, default 1024, high 2048)."),
    oversample: Optional[int] = typer.Option(None, "--oversample", min=0,
                                             help="Pixel-integration nodes per pixel side (Gauss-Legendre; 0 = the fewest "
                                                  "that meet the preset's tolerance)."),
    method: Optional[PSFMethod] = typer.Option(None, "--method", help="auto, radial or 2d."),
    transform: Optional[Transform] = typer.Option(None, "--transform",
                                            help="2D path: auto (by cost), mft (matrix DFT) or fft (zero-padded FFT)."),
    share: Optional[bool] = typer.Option(None, "--share/--no-share",
                                         help="Share propagations between (depth, sensor position) pairs of equal 1/u + 1/d "
                                              "(default on; off = one exact propagation per pair)."),
    fold_spectrum: Optional[bool] = typer.Option(None, "--fold-spectrum/--no-fold-spectrum",
                                                 help="Shared path: integrate each channel's fine spectrum through its "
                                                      "chromatic focal shift (default on; off = the wavelength samples as lines)."),
    plot: Optional[Path] = typer.Option(None, "--plot",
                                        help="Write a Fig. 2-like PNG: Fresnel vs tri-focal at 0.8 / 0.5 mm sweeps, "
                                             "plus this table (green)."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Compute the shared batch's wavelength groups on a "
                                            "dask cluster: local[:N] or tcp://HOST:PORT (one OpenCL device per worker)."),
    halo: bool = typer.Option(True, "--halo/--no-halo", help="Also compute the light around the window (radial lenses: "
                              "coarse, out to the sensor's diagonal; 2D lenses: a 256 px window), stored in the table: "
                              "reconstruct's halo-aware model uses it."),
    as_json: bool = typer.Option(False, "--json", help="Print a JSON summary on stdout (the rest goes to stderr)."),
    device: Optional[str] = DeviceOpt,
    precision: Optional[Precision] = PrecisionOpt,
):
    """Compute a table of swept, pixel-integrated PSFs (Eq. 3) per channel and depth."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from .paths import check_not_input, check_output_file
    from .pipeline import build_table, table_builder
    from .psf.metrics import depth_variation
    from .psf.ranges import parse_depths, parse_sweep
    from .psf.table import content_sha256, write_table
    from .summary import json_summary

    check_output_file(out)
    check_not_input(out, [design_spec])
    auto = window.strip().lower() == "auto"
    try:
        window_px = int(max_window if auto else window)
    except ValueError:
        raise FocalSweepError(f"--window must be a whole number of pixels or auto, got {window!r}.") from None
    if not 1 <= window_px <= 4096:
        raise FocalSweepError(f"the window must be 1-4096 px, got {window_px}.")
    depths = parse_depths(depths_m)
    sweep = parse_sweep(sensor_range_mm)
    with json_summary(as_json, console) as summary:
        from .psf.optic import resolve_optic

        optic = resolve_optic(design_spec)  # read once: the builder takes the optic
        if not optic.rotationally_symmetric or method == "2d":
            _measure_default(device)  # the 2D path runs on a device
        builder = table_builder(optic, sweep, sensor=sensor, channels=channels, spectrum=spectrum, accuracy=accuracy,
                                window_px=window_px, device=device, wavelength_samples=wavelength_samples,
                                sweep_samples=sweep_samples, pupil_n=pupil_n, oversample=oversample, method=method,
                                precision=precision, share=share, transform=transform, fold_spectrum=fold_spectrum)
        spectra, dev, settings = builder.spectra, builder.device, builder.settings
        # the sampling checks run in the engine itself (refusals before any propagation, warnings logged)
        console.print(
            f"[bold]{escape(optic.name)}[/bold] {escape(f'[{optic.content_hash}]')}: {builder.engine.method} path, "
            f"{len(spectra)} channel(s) x {len(depths)} depth(s), {settings.wavelength_samples} wavelengths, sensor "
            f"{sweep[0]:g}-{sweep[1]:g} mm" + (f"; device {dev.describe()}" if dev else "; host (radial path)"))
        t0 = time.perf_counter()
        client = batch = None
        if scheduler is not None:
            from .cluster import client_for, device_workers, psf_batch_on

            if not builder.engine.shares(sweep):
                raise FocalSweepError("--scheduler distributes the shared batch's wavelengths; this table has no shared "
                                      "batch (a single sensor distance, or --no-share): run it without --scheduler.")
            client = client_for(scheduler)
            batch = psf_batch_on(builder, client)
            console.print(f"[bold]cluster[/bold] {client.scheduler.address}: {len(device_workers(client))} device worker(s); "
                          f"dashboard {client.dashboard_link}", highlight=False)
        made: dict = {}
        try:
            with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                          TimeRemainingColumn(), console=console) as prog:
                task = prog.add_task("PSF entries", total=len(spectra) * len(depths))
                table = build_table(builder, depths, energy_target=energy_target if auto else None, batch=batch,
                                    info=made, progress=lambda n, tot, info: prog.update(
                                        task, completed=n, total=tot, description=f"{info['label']} ({info['source']})"))
        finally:
            if client is not None:
                _close_client(client)
        if auto:
            w, frac = made["window"]["px"], made["window"]["held"]
            if frac < energy_target:
                console.print(f"[yellow]warning:[/yellow] even {w} px hold only {frac:.2%} of the light that reaches any "
                              f"window (target {energy_target:.2%}): raise --max-window (a 2D optic may need a larger --pupil-n).")
            else:
                console.print(f"window auto: {w} px hold {frac:.2%} of the light that reaches any window (computed at "
                              f"{window_px} px)")
        if halo:  # the light around the window, as the render holds it: what reconstruct's halo-aware model uses
            from .pipeline import attach_halo

            with err.status("halo: the light around the window (the render's builder)"):
                hb = attach_halo(table, builder, spectrum=spectrum)
            if hb is not None and table.halo is not None:
                held, core = 1 - table.halo.energy(), 1 - table.energy()
                console.print(f"halo: {hb.window_px} px at {hb.pitch_um:g} um holds " + ", ".join(
                    f"{s.channel} {held[c].min():.0%}-{held[c].max():.0%}" for c, s in enumerate(spectra))
                    + " of the light entering the aperture (the window itself: " + ", ".join(
                    f"{s.channel} {core[c].min():.0%}-{core[c].max():.0%}" for c, s in enumerate(spectra)) + ")")
        write_table(out, table)
        wall = time.perf_counter() - t0
        console.print(f"wrote {out}: psf{list(table.psf.shape)} in {wall:.1f} s ({builder.computed} computed, "
                      f"{len(spectra) * len(depths) - builder.computed} from the cache)")
        if builder.last_stats:
            st = builder.last_stats
            console.print(f"  shared propagations: {st['wavelengths']} wavelengths x {st['nodes']} psi nodes = "
                          f"{st['propagations']} (unshared: {st['pairs_unshared']})")
        var = {s.channel: depth_variation(table.psf[c]) for c, s in enumerate(spectra)}
        for c, s in enumerate(spectra):
            eo = table.energy()[c]
            console.print(f"  {s.channel}: depth variation {var[s.channel]:.3f}, energy outside window "
                          f"{eo.min():.3%}–{eo.max():.3%}")
        summary.update(out=str(out), shape=list(table.psf.shape), channels=table.channels, depths_m=list(table.depth_m),
                       sensor_range_mm=list(sweep), sensor=builder.sensor, optic=optic.name, optic_hash=optic.content_hash,
                       method=builder.engine.method, device=dev.describe() if dev else None, seconds=wall,
                       computed=builder.computed, from_cache=len(spectra) * len(depths) - builder.computed,
                       depth_variation=var, energy_outside=table.energy().tolist(), content_sha256=content_sha256(table),
                       settings=settings.as_dict())
        if plot:
            from .psf.fig2 import fig2_panels
            from .psf.metrics import plot_cross_sections

            g = next((c for c, s in enumerate(spectra) if s.channel == "g"), 0)
            finite = [d for d in depths if np.isfinite(d)] or [2.0]
            pitch = builder.pitch_um
            with err.status("figure: the Fresnel and tri-focal references of Fig. 2 (radial path)"):
                panels = [*fig2_panels(depths_m=finite, pitch_um=pitch),
                          (f"{optic.name} ({spectra[g].channel}, this table)", depths, table.psf[g])]
                plot_cross_sections(panels, plot, pitch)
            pvar = {t: depth_variation(p) for t, _, p in panels}
            console.print(f"figure {plot}: depth variation " + "; ".join(f"{k} {v:.3f}" for k, v in pvar.items()))
            summary["figure"] = str(plot)


# --------------------------------------------------------------------------------------------
@app.command()
def simulate(
    scene_path: Path = typer.Argument(..., metavar="SCENE", help="Scene TOML (see focalsweep.scene.scene)."),
    out: Path = typer.Option(Path("captures"), "--out", help="Output folder."),
    explain: bool = typer.Option(False, "--explain", help="Print the plan of stages (and do nothing else)."),
    psf_table: Optional[Path] = typer.Option(None, "--psf", help="A PSF table whose entries may be reused."),
    as_json: bool = typer.Option(False, "--json", help="Print a JSON summary on stdout (the rest goes to stderr)."),
    device: Optional[str] = DeviceOpt,
):
    """Simulate a capture of a scene (Eq. 2), running only the stages the scene calls for."""
    from .io import write_image
    from .paths import check_output_dir
    from .pipeline import simulate as run_scene
    from .psf.table import read_table
    from .scene.scene import load_scene
    from .scene.simulate import Simulator
    from .summary import json_summary

    if not explain:
        check_output_dir(out)
    sc = load_scene(scene_path)
    table = read_table(psf_table) if psf_table else None
    if explain:
        console.print(Simulator(sc, table=table).planned().explain())
        return
    with json_summary(as_json, console) as summary:
        if device:
            _measure_default(device)
        t0 = time.perf_counter()
        info: dict = {}
        with err.status(f"simulating {scene_path.name}: PSFs for the scene's depths, then blur, noise and sensor"):
            img, meta = run_scene(sc, table=table, device=device, info=info)
        paths = write_image(out / f"{scene_path.stem}.tif", img, meta)
        console.print(info["plan"].explain())
        console.print(f"render: {escape(meta['render'])}", highlight=False)
        for w in meta.get("warnings", []):
            console.print(f"[yellow]warning:[/yellow] {escape(w)}")
        wall = time.perf_counter() - t0
        console.print(f"wrote {paths[0]} ({img.dtype}, {img.shape}) in {wall:.1f} s; "
                      f"{info['propagated']} PSF entries propagated, {info['random_draws']} random numbers drawn")
        summary.update(out=str(paths[0]), files=[str(p) for p in paths], shape=list(img.shape), dtype=str(img.dtype),
                       seconds=wall, propagated=info["propagated"], random_draws=info["random_draws"],
                       stages=[list(x) for x in info["plan"].stages], warnings=meta.get("warnings", []))


def _close_client(client) -> None:
    """Close a dask client and, for --scheduler local[:N], the cluster it started."""
    cluster = getattr(client, "cluster", None)
    client.close()
    if cluster is not None:
        cluster.close()


# --------------------------------------------------------------------------------------------
@app.command()
def reconstruct(
    captures: list[Path] = typer.Argument(..., help="Capture images (TIFF/PNG/NPY + JSON sidecar) or folders."),
    psf: Path = typer.Option(..., "--psf", help="PSF table (.h5) or PSF array (.npy/.tif, 2D or C x h x w)."),
    out: Path = typer.Option(Path("reconstructions"), "--out", help="Output folder."),
    depth_m: Optional[float] = typer.Option(None, "--depth-m", help="Table depth to use (default: depth-averaged PSF)."),
    no_cross: bool = typer.Option(False, "--no-cross", help="Eq. 4 (TV) only, no cross-channel step."),
    reference: Optional[str] = typer.Option(None, "--reference", help="Cross-channel references: all, g (or r/b/index), "
                                            "refresh, none (default: the table's tuned setting for its lens, else all)."),
    iterations_tv: int = typer.Option(50, "--iterations-tv", help="Eq. 4 iterations."),
    iterations_cross: int = typer.Option(50, "--iterations-cross", help="Eq. 5 iterations."),
    mu: float = typer.Option(8000.0, "--mu", help="Data weight (mu = alpha)."),
    gamma: Optional[float] = typer.Option(None, "--gamma", help="Cross-channel weight (default: the table's tuned "
                                          "setting for its lens, else 0.75)."),
    tol: Optional[float] = typer.Option(None, "--tol", help="Stop when the relative change is below this."),
    boundary: Boundary = typer.Option("unknown", "--boundary", help="unknown (default) or mirror."),
    tile: Optional[int] = typer.Option(None, "--tile", help="Tile size in pixels (default: only when memory needs it)."),
    accept_mismatch: bool = typer.Option(False, "--accept-mismatch", help="Reconstruct even when a capture's sidecar "
                                         "records another lens, pixel pitch or channels than the PSF table (warns)."),
    halo: bool = typer.Option(True, "--halo/--no-halo", help="With a table that carries its halo (focalsweep psf): the "
                              "near kernels in the model and the far light subtracted (--no-halo: the window alone)."),
    resume: bool = typer.Option(False, "--resume", help="Skip captures whose output and sidecar record the same input, "
                                "PSF table and parameters (by SHA-256)."),
    log: Optional[Path] = typer.Option(None, "--log", help="Run log, one JSON line per capture, appended "
                                       "(default OUT/reconstruct-log.jsonl)."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Run on a dask cluster: local[:N] (N worker "
                                            "processes here) or tcp://HOST:PORT; one OpenCL device per worker."),
    as_json: bool = typer.Option(False, "--json", help="Print a JSON summary on stdout (each capture's run-log record; "
                                 "the rest goes to stderr)."),
    device: Optional[str] = DeviceOpt,
    precision: Optional[Precision] = PrecisionOpt,
    fft: Optional[FFTName] = FFTOpt,
):
    """Reconstruct captures with TV (Eq. 4) and TV + cross-channel (Eq. 5) deconvolution.

    Exit code 0: every capture reconstructed; 2: bad input or usage (nothing computed); 3: some
    captures failed (each reported; the others were written)."""
    from .jsonl import read_records
    from .reconstruct import LOG_NAME, run_batch
    from .summary import json_summary

    log_path = Path(log) if log is not None else Path(out) / LOG_NAME
    before = len(read_records(log_path)[0]) if log_path.is_file() else 0
    with json_summary(as_json, console) as summary:
        client = None
        if scheduler is not None:
            from .cluster import client_for, reconstruct_batch

            client = client_for(scheduler)
            run: Callable[..., list] = functools.partial(reconstruct_batch, client=client)
        else:
            _measure_default(device)
            run = run_batch
        try:
            failures = run(
                captures, psf_path=psf, out=out, depth_m=depth_m,
                params=dict(
                    cross=not no_cross, reference=reference, iterations_tv=iterations_tv,
                    iterations_cross=iterations_cross, mu=mu, gamma=gamma, tol=tol, boundary=boundary,
                ),
                tile=tile, device_pattern=device, precision=precision, fft=fft, console=console,
                accept_mismatch=accept_mismatch, resume=resume, log_path=log, halo=halo,
            )
        finally:
            if client is not None:
                _close_client(client)
        records = read_records(log_path)[0][before:] if log_path.is_file() else []
        summary.update(out=str(out), log=str(log_path), psf=str(psf), captures=records,
                       counts={k: sum(r.get("status") == k for r in records) for k in ("ok", "failed", "skipped")})
        if failures:
            raise typer.Exit(code=EXIT_SOME_FAILED)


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
    from .benchmark import SIZES, WORKLOADS, compare, run_bench, write_report
    from .device import Device, _all_cl_devices, select_device
    from .paths import check_output_dir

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
        from .benchmark import SCHEMA_VERSION

        if not isinstance(old, dict) or old.get("schema_version") != SCHEMA_VERSION or not isinstance(old.get("devices"), list):
            raise FocalSweepError(f"{compare_with} is not a focalsweep bench result (schema_version {SCHEMA_VERSION} with a "
                                  "devices list); pass a JSON written by `focalsweep bench`.")
    if all_devices:
        devs = [(i.label, (lambda d=d: Device(d))) for d, i in _all_cl_devices() if simulators or not i.is_simulator]
    elif device:
        for pattern in device:  # a pattern no device matches is the user's error: said before any work, not in a table cell
            select_device(pattern)
        devs = [(p, (lambda p=p: select_device(p))) for p in device]
    else:
        _measure_default(None)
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
    from .optics.doe import resolve_design
    from .optics.masks import write_gds
    from .paths import atomic_write, check_not_input, check_output_file
    from .summary import json_summary

    check_output_file(out)
    report_path = out.with_suffix(".json")
    check_output_file(report_path)
    check_not_input([out, report_path], [design_spec])  # the report beside the mask, neither the design given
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


def _int_list(text: str, what: str) -> tuple[int, ...]:
    try:
        vals = tuple(int(t) for t in text.split(","))
    except ValueError:
        raise FocalSweepError(f"{what} {text!r}: use whole numbers separated by commas, e.g. 1,2,3.") from None
    if not vals or min(vals) < 1:
        raise FocalSweepError(f"{what} {text!r}: every choice must be >= 1.")
    return vals


def _optimize_depths(text: str) -> list[float]:
    from .psf.ranges import parse_depths

    parts = text.split(":")
    return parse_depths(f"{text}:3" if len(parts) == 2 else text)


@app.command()
def optimize(
    depths_m: str = typer.Option("1.5,3,9", "--depths-m", help="Depths the merit averages over: NEAR:FAR (3 depths even in "
                                 "1/u), NEAR:FAR:COUNT or a list; the nearest and farthest set the sweep plan (Eq. 1)."),
    sweep_length_mm: float = typer.Option(0.5, "--sweep-length-mm", help="Sensor travel during the exposure (mm)."),
    focal_length_mm: float = typer.Option(50.0, "--focal-length-mm", help="Nominal focal length f (mm)."),
    sensor: Sensor = typer.Option("gs3", "--sensor", help="gs3 (6.45 um pixels) or synthetic (5 um)."),
    channels: Channels = typer.Option("rgb", "--channels", help="rgb (a design wavelength per channel) or mono (550 nm)."),
    budget: int = typer.Option(60, "--budget", min=2, help="Candidates evaluated in all (the start design is the first)."),
    seed: int = typer.Option(0, "--seed", help="CMA-ES seed: the same seed and settings give the same run."),
    start: Optional[str] = typer.Option(None, "--start", help="Start design (a name or TOML; default novem-focal on the "
                                        "plan's foci)."),
    out: Path = typer.Option(..., "--out", help="The run's folder: best.toml, evaluations.jsonl, report.md, figures."),
    accuracy: Accuracy = typer.Option("fast", "--accuracy", help="PSF preset of the candidates' tables (the merit)."),
    over: str = typer.Option("mean", "--over", help="How the merit combines depths: mean or worst."),
    spread_weight: float = typer.Option(0.0, "--spread-weight", help="Subtract this times the depth spread (best minus "
                                        "worst depth, dB) from the merit: the depth-invariance term."),
    sigma: float = typer.Option(0.005, "--sigma", help="Noise standard deviation the merit assumes (images in [0, 1])."),
    phase_orders: str = typer.Option("1,2,3,4,5,6", "--phase-orders", help="Phase orders to choose among (2: 4 pi)."),
    ring_repeats: str = typer.Option("1,2", "--ring-repeats", help="Times the focal-length rings may repeat."),
    sector_repeats: str = typer.Option("1,2", "--sector-repeats", help="Times the wavelength sectors may repeat per ring."),
    wave_kinds: str = typer.Option("3,1", "--wave-kinds", help="Design wavelengths per lens to choose among: 3 (a sector "
                                   "per colour channel, novem-like) and/or 1 (550 nm everywhere: rings only, tri-like)."),
    free_edges: bool = typer.Option(True, "--free-edges/--equal-area", help="Search the ring edges, or keep equal areas."),
    twist: bool = typer.Option(True, "--twist/--no-twist", help="Search the ring-to-ring rotation of the sectors."),
    permute_rings: bool = typer.Option(False, "--permute-rings", help="Also search the order of the focal lengths over "
                                       "the rings (default: inner to outer, short to long)."),
    permute_sectors: bool = typer.Option(False, "--permute-sectors", help="Also search the order of the design "
                                         "wavelengths over the sectors."),
    wave_span_nm: float = typer.Option(30.0, "--wave-span-nm", help="Design wavelengths may move this far either way (0: fixed)."),
    shift_mm: float = typer.Option(0.3, "--shift-mm", help="The foci's centre may move this far either way (0: fixed)."),
    levels: int = typer.Option(16, "--levels", min=2, help="Height levels of the fabricated profile."),
    min_feature_um: float = typer.Option(0.5, "--min-feature-um", help="Smallest feature the fabrication makes."),
    workers: int = typer.Option(1, "--workers", min=1, help="Processes evaluating a generation in parallel."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Evaluate on a dask cluster: local[:N] or "
                                            "tcp://HOST:PORT (one OpenCL device per worker)."),
    resume: bool = typer.Option(True, "--resume/--no-resume", help="Continue the run in --out from its log."),
    verify_k: int = typer.Option(6, "--verify-k", min=0, help="Re-rank the K best candidates and the start by simulated "
                                 "captures of synthetic dead-leaves images; the best of them is the result (0: best by merit)."),
    verify_rows: int = typer.Option(96, "--verify-rows", min=16, help="Rows of the dead-leaves images of --verify-k."),
    evaluate: bool = typer.Option(True, "--evaluate/--no-evaluate", help="Compare the best design with tri- and "
                                  "novem-focal on the Table 1 protocol (minutes)."),
    eval_rows: int = typer.Option(256, "--eval-rows", min=16, help="Image rows of the Table 1 protocol."),
    as_json: bool = typer.Option(False, "--json", help="Print the report as JSON on stdout (the rest goes to stderr)."),
    device: Optional[str] = DeviceOpt,
):
    """Search fusion schemes (rings, sectors, twist, foci, design wavelengths, phase order) by CMA-ES for
    the lens of the best merit over a depth range; write the best design as TOML and a report."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from .device import select_device
    from .optimize.run import optimize_lens
    from .paths import check_output_dir
    from .summary import json_summary

    check_output_dir(out)
    if over not in ("mean", "worst"):
        raise FocalSweepError(f"--over must be mean or worst, got {over!r}.")
    depths = _optimize_depths(depths_m)
    space = {"phase_orders": _int_list(phase_orders, "--phase-orders"), "ring_repeats": _int_list(ring_repeats, "--ring-repeats"),
             "sector_repeats": _int_list(sector_repeats, "--sector-repeats"), "free_edges": free_edges, "twist": twist,
             "wave_kinds": _int_list(wave_kinds, "--wave-kinds") if channels == "rgb" else (1,),
             "permute_rings": permute_rings, "permute_sectors": permute_sectors,
             "wave_span_nm": wave_span_nm, "shift_mm": shift_mm, "levels": levels, "min_feature_um": min_feature_um}
    with json_summary(as_json, console) as summary:
        _measure_default(device)
        dev = select_device(device)
        console.print(f"[bold]device[/bold]  {dev.describe()}")
        client = None
        if scheduler is not None:
            from .cluster import client_for, device_workers

            client = client_for(scheduler)
            console.print(f"[bold]cluster[/bold] {client.scheduler.address}: {len(device_workers(client))} device worker(s); "
                          f"dashboard {client.dashboard_link}", highlight=False)
        with Progress(TextColumn("search"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                      TimeElapsedColumn(), console=err, transient=False) as bar:
            task = bar.add_task("search", total=budget, info="")

            def progress(p):
                info = f"best {p['best_score']:.3f} dB (start {p['start_score']:.3f}), {p['rate']:.2f} evaluations/s"
                bar.update(task, completed=p["evaluations"], info=info)
                if not err.is_terminal:  # a log file or CI: the bar does not redraw there, so a line per generation
                    err.print(f"search {p['evaluations']}/{p['budget']}: {info}", highlight=False)

            def say(text):
                bar.update(task, info=f"report: {text}")
                if not err.is_terminal:
                    err.print(f"report: {text}", highlight=False)

            try:
                result, rep = optimize_lens(depths, out, sweep_length_mm=sweep_length_mm, focal_length_mm=focal_length_mm,
                                            sensor=sensor, channels=channels, budget=budget, seed=seed, start=start,
                                            space=space, accuracy=accuracy, over=over, spread_weight=spread_weight,
                                            sigma=sigma, workers=workers, client=client, device=dev, resume=resume,
                                            verify_k=verify_k, verify_rows=verify_rows, evaluate=evaluate,
                                            eval_rows=eval_rows, progress=progress, say=say,
                                            command="focalsweep " + " ".join(sys.argv[1:]))
            finally:
                if client is not None:
                    client.close()
        s = rep["search"]
        console.print(f"best score {s['best_score_db']:.3f} dB (start {s['start_score_db']:.3f} dB, "
                      f"{s['best_score_db'] - s['start_score_db']:+.3f}) after {s['evaluations']} candidates "
                      f"({s['evaluated']} evaluated here, {s['from_log']} from the log) in {s['wall_s']:.0f} s", highlight=False)
        for label, res in rep["protocol"].items():
            if "optimized" in res:
                console.print(f"Table 1 protocol, {label}: optimized {res['optimized']['cross_db']:.2f} dB, novem-focal "
                              f"{res['novem-focal']['cross_db']:.2f} dB, tri-focal {res['tri-focal']['cross_db']:.2f} dB "
                              "(TV + cross-channel)", highlight=False)
        for f in ("best.toml", "report.md", "search.png", "lenses.png", "evaluations.jsonl"):
            console.print(f"  {out / f}", highlight=False)
        summary.update(rep, out=str(out), best_toml=str(out / "best.toml"))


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
):
    """Draw a figure from a file focalsweep wrote (each KIND is also a function of focalsweep.plots)."""
    from .figures import save_png
    from .paths import check_output_file
    from .plots import KINDS

    if kind not in KINDS:
        raise FocalSweepError(f"unknown figure {kind!r}; use one of: " + "; ".join(f"{k} ({v[1]})" for k, v in KINDS.items()))
    need = 2 if kind == "measured-vs-simulated" else 1
    if len(files) != need:
        raise FocalSweepError(f"plot {kind} takes {KINDS[kind][1]}; got {len(files)} file(s).")
    for f in files:
        if not f.is_file():
            raise FocalSweepError(f"{f} does not exist (plot {kind} takes {KINDS[kind][1]}).")
    target = out or files[0].with_name(f"{files[0].stem}-{kind}.png")
    check_output_file(target)
    fn = KINDS[kind][0]
    fig = fn(*files, depth_m=depth_m) if kind == "measured-vs-simulated" else fn(files[0])
    save_png(fig, target)
    console.print(f"figure {target}", highlight=False)


# --------------------------------------------------------------------------------------------
stage_app = typer.Typer(help="Motorized stage: the Zaber ASCII simulator.", no_args_is_help=True)
app.add_typer(stage_app, name="stage")
from .capture.commands import capture_app  # noqa: E402

app.add_typer(capture_app, name="capture")


@stage_app.command("simulate")
def stage_simulate(
    checksums: bool = typer.Option(False, "--checksums", help="Append checksums to replies."),
    homed: bool = typer.Option(False, "--homed", help="Start homed (no WR warning)."),
    seconds: Optional[float] = typer.Option(None, "--seconds", help="Stop after this long (default: until Ctrl-C)."),
):
    """Serve a simulated Zaber stage on a pty; prints the path to open, runs until stopped."""
    from .capture.simulator import PtyServer, StageModel, ZaberSimulator

    srv = PtyServer(ZaberSimulator(StageModel(homed=homed), checksums=checksums))
    print(srv.path, flush=True)
    t0 = time.monotonic()
    try:
        while seconds is None or time.monotonic() - t0 < seconds:
            time.sleep(0.1)
    except KeyboardInterrupt:
        pass
    finally:
        srv.close()


def _os_error_line(exc: OSError) -> str | None:
    """One line for the file-system conditions a user fixes (a full disk, a read-only or forbidden
    folder, too many open files): what happened, where, and what to do. None for anything else."""
    import errno

    where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
    fixes = {
        errno.ENOSPC: "no space left on the device" + where + ": free space or write elsewhere (--out); files already "
                      "written are whole (every write is atomic)",
        errno.EDQUOT: "disk quota exceeded" + where + ": free space or write elsewhere (--out)",
        errno.EROFS: "the file system is read-only" + where + ": write elsewhere (--out; the cache: FOCALSWEEP_CACHE_DIR)",
        errno.EACCES: "permission denied" + where + ": write elsewhere (--out; the cache: FOCALSWEEP_CACHE_DIR) or fix "
                      "the folder's permissions",
        errno.EMFILE: "too many open files: raise the limit (ulimit -n) or run fewer workers",
    }
    return fixes.get(exc.errno) if exc.errno is not None else None


def main() -> None:
    """Exit codes: 0 success, 2 bad input or usage, 3 a batch where some items failed, 1 an
    internal error (a bug: the message says to report it)."""

    try:
        app()  # click's own usage errors exit 2 and Ctrl-C exits 1 ("Aborted!") inside
    except FocalSweepError as exc:
        err.print(f"[red]error:[/red] {escape(str(exc))}", highlight=False)
        sys.exit(EXIT_BAD_INPUT)
    except Exception as exc:  # noqa: BLE001 - the last line of defence: a bug, said as one
        said = _os_error_line(exc) if isinstance(exc, OSError) else None
        if said is not None:  # a full disk, a read-only folder: the user's to fix, said in one line
            err.print(f"[red]error:[/red] {escape(said)}", highlight=False)
            sys.exit(EXIT_BAD_INPUT)
        import traceback

        err.print(traceback.format_exc(), markup=False, highlight=False)
        err.print(f"[red]internal error[/red] ({escape(type(exc).__name__)}: {escape(str(exc))}): this is a bug in "
                  "focalsweep; please report it with the command and the traceback above.", highlight=False)
        sys.exit(EXIT_INTERNAL)
