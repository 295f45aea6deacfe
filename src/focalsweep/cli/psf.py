"""``focalsweep psf``: a table of swept, pixel-integrated PSFs."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import numpy as np
import typer
import typer.core
from rich.markup import escape

from ..choices import Accuracy, Channels, Precision, PSFMethod, Sensor, Spectrum, Transform
from ..errors import FocalSweepError
from ..renames import old_option
from .common import DeviceOpt, PrecisionOpt, app, close_client, console, err, measure_default

# --------------------------------------------------------------------------------------------
SENSOR_RANGE_MM_OPT = typer.Option("50.75:51.25", "--sensor-range-mm",
                                   help="Sensor distances behind the lens during the sweep, START:END in mm (or one "
                                   "distance: a static sensor); `plan` prints them as 'sensor sweep'.")
OLD_OPT = old_option("--sweep-mm", "--sensor-range-mm START:END",
                     "the sensor's distances behind the lens, e.g. 50.75:51.25; the travel length of "
                     "plan and capture is --sweep-length-mm")
WINDOW_OPT = typer.Option("64", "--window", help="PSF window in sensor pixels, or auto: the smallest that holds "
                          "--energy-target of the light reaching any window (computed at "
                          "--max-window, then cropped).")
WAVELENGTH_SAMPLES_OPT = typer.Option(None, "--wavelength-samples", min=1,
                                      help="Propagated wavelengths per channel (bins of its spectrum; "
                                      "preset: fast 1, default 3, high 5).")
SWEEP_SAMPLES_OPT = typer.Option(None, "--sweep-samples", min=1,
                                 help="Sensor positions integrated over the sweep (default: from the "
                                 "preset's sweep factor and the defocus the sweep spans).")
PSI_STEP_OPT = typer.Option(None, "--psi-step", min=0.0, max=4.0,
                            help="Shared grid: the 1/u + 1/d nodes no closer than this many lambda / a^2 (the "
                            "intensity's Nyquist spacing there; preset: fast 1.5, default 0.8, high 0.4; 0 = a node "
                            "every sweep sample).")
PUPIL_N_OPT = typer.Option(None, "--pupil-n", min=16,
                           help="2D path: pupil samples per side (preset: fast 512, default 1024, high 2048).")
OVERSAMPLE_OPT = typer.Option(None, "--oversample", min=0,
                              help="Pixel-integration nodes per pixel side (Gauss-Legendre; 0 = the fewest "
                              "that meet the preset's tolerance).")
TRANSFORM_OPT = typer.Option(None, "--transform",
                             help="2D path: auto (by cost), mft (matrix DFT) or fft (zero-padded FFT).")
SHARE_OPT = typer.Option(None, "--share/--no-share",
                         help="Share propagations between (depth, sensor position) pairs of equal 1/u + 1/d "
                         "(default on; off = one exact propagation per pair).")
FOLD_SPECTRUM_OPT = typer.Option(None, "--fold-spectrum/--no-fold-spectrum",
                                 help="Shared path: integrate each channel's fine spectrum through its "
                                 "chromatic focal shift (default on; off = the wavelength samples as lines).")
PLOT_OPT = typer.Option(None, "--plot",
                        help="Write a Fig. 2-like PNG: Fresnel vs tri-focal at 0.8 / 0.5 mm sweeps, "
                        "plus this table (green).")
SCHEDULER_OPT = typer.Option(None, "--scheduler", help="Compute the shared batch's wavelength groups on a "
                             "dask cluster: local[:N] or tcp://HOST:PORT (one OpenCL device per worker).")
HALO_OPT = typer.Option(True, "--halo/--no-halo", help="Also compute the light around the window (radial lenses: "
                        "coarse, out to the sensor's diagonal; 2D lenses: a 256 px window), stored in the table: "
                        "reconstruct's halo-aware model uses it.")


@app.command()
def psf(
    design_spec: str = typer.Argument(..., metavar="DESIGN", help="tri-focal, novem-focal, fresnel, ideal, or a design TOML."),
    sensor: Sensor = typer.Option("gs3", "--sensor", help="gs3 (6.45 um pixels) or synthetic (5 um)."),
    depths_m: str = typer.Option("1.5:9:11", "--depths-m", help="NEAR:FAR:COUNT (even in 1/u) or a list (inf allowed)."),
    sensor_range_mm: str = SENSOR_RANGE_MM_OPT,
    _old: Optional[str] = OLD_OPT,
    channels: Channels = typer.Option("rgb", "--channels", help="rgb or mono (green)."),
    spectrum: Spectrum = typer.Option("narrowband", "--spectrum", help="narrowband (10 nm FWHM) or broadband (Bayer-like)."),
    out: Path = typer.Option(Path("psf.h5"), "--out", help="Output HDF5 table."),
    accuracy: Accuracy = typer.Option("default", "--accuracy", help="fast, default or high."),
    window: str = WINDOW_OPT,
    max_window: int = typer.Option(512, "--max-window", help="With --window auto: the widest window considered."),
    energy_target: float = typer.Option(0.995, "--energy-target", help="With --window auto: the share of the light to hold."),
    wavelength_samples: Optional[int] = WAVELENGTH_SAMPLES_OPT,
    sweep_samples: Optional[int] = SWEEP_SAMPLES_OPT,
    psi_step: Optional[float] = PSI_STEP_OPT,
    pupil_n: Optional[int] = PUPIL_N_OPT,
    oversample: Optional[int] = OVERSAMPLE_OPT,
    method: Optional[PSFMethod] = typer.Option(None, "--method", help="auto, radial or 2d."),
    transform: Optional[Transform] = TRANSFORM_OPT,
    share: Optional[bool] = SHARE_OPT,
    fold_spectrum: Optional[bool] = FOLD_SPECTRUM_OPT,
    plot: Optional[Path] = PLOT_OPT,
    scheduler: Optional[str] = SCHEDULER_OPT,
    halo: bool = HALO_OPT,
    as_json: bool = typer.Option(False, "--json", help="Print a JSON summary on stdout (the rest goes to stderr)."),
    device: Optional[str] = DeviceOpt,
    precision: Optional[Precision] = PrecisionOpt,
):
    """Compute a table of swept, pixel-integrated PSFs (Eq. 3) per channel and depth."""
    from ..paths import check_not_input
    from ..pipeline import table_builder, window_request
    from ..psf.optic import resolve_optic
    from ..psf.ranges import parse_depths, parse_sweep
    from ..psf.tablefile import check_table_target, write_table
    from ..summary import json_summary

    check_not_input(out, [design_spec])
    check_table_target(out)
    if plot is not None:
        from ..figures import check_png_target

        check_png_target(plot, "--plot")  # before the table is computed and written
        check_not_input([out, plot], [design_spec], "--plot")
    auto, window_px = window_request(window, max_window, where="focalsweep psf", names=("--window", "--max-window"),
                                       typed=True)
    depths, sweep = parse_depths(depths_m), parse_sweep(sensor_range_mm)
    if auto and not 0 < energy_target < 1:
        raise FocalSweepError(f"--energy-target {energy_target:g}: the share of the light the window holds is between 0 "
                          "and 1, e.g. 0.995 (nothing was computed).")
    with json_summary(as_json, console) as summary:
        optic = resolve_optic(design_spec)  # read once: the builder takes the optic
        if not optic.rotationally_symmetric or method == "2d":
            measure_default(device)  # the 2D path runs on a device
        builder = table_builder(optic, sweep, sensor=sensor, channels=channels, spectrum=spectrum, accuracy=accuracy,
                                window_px=window_px, device=device, wavelength_samples=wavelength_samples,
                                sweep_samples=sweep_samples, psi_step=psi_step, pupil_n=pupil_n, oversample=oversample,
                                method=method,
                                precision=precision, share=share, transform=transform, fold_spectrum=fold_spectrum)
        _say_start(optic, builder, depths, sweep)  # the sampling checks ran in the engine (refusals, warnings logged)
        t0 = time.perf_counter()
        table, made = _compute(builder, depths, energy_target if auto else None, scheduler, sweep)  # made: TableReport
        if auto:
            _say_window(made.window, energy_target, window_px)
        if halo:  # the light around the window, as the render holds it: what reconstruct's halo-aware model uses
            _attach_halo(table, builder, spectrum)
        write_table(out, table)
        summary.update(_say_written(out, table, builder, time.perf_counter() - t0, optic, sweep))
        if plot:
            summary["figure"] = _plot(plot, table, builder, depths, optic)


def _say_start(optic, builder, depths, sweep) -> None:
    dev = builder.device
    console.print(
        f"[bold]{escape(optic.name)}[/bold] {escape(f'[{optic.content_hash}]')}: {builder.engine.method} path, "
        f"{len(builder.spectra)} channel(s) x {len(depths)} depth(s), {len(builder.spectra[0].wavelengths_nm)} wavelength bins each, "
        f"sensor {sweep[0]:g}-{sweep[1]:g} mm" + (f"; device {dev.describe()}" if dev else "; host (radial path)"))


def _compute(builder, depths, energy_target, scheduler, sweep):
    """(table, what build_table said) with a progress bar; on a dask cluster with --scheduler."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from ..pipeline import build_table

    client = batch = None
    if scheduler is not None:
        from ..batch.cluster import client_for, device_workers, psf_batch_on

        if not builder.engine.shares(sweep):
            raise FocalSweepError("--scheduler distributes the shared batch's wavelengths; this table has no shared "
                                  "batch (a single sensor distance, or --no-share): run it without --scheduler.")
        client = client_for(scheduler)
        batch = psf_batch_on(builder, client)
        console.print(f"[bold]cluster[/bold] {client.scheduler.address}: {len(device_workers(client))} device worker(s); "
                      f"dashboard {client.dashboard_link}", highlight=False)
    try:
        with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      TimeRemainingColumn(), console=console) as prog:
            task = prog.add_task("PSF entries", total=len(builder.spectra) * len(depths))
            table, made = build_table(builder, depths, energy_target=energy_target, batch=batch, return_report=True,
                                progress=lambda n, tot, info: prog.update(
                                    task, completed=n, total=tot, description=f"{info['label']} ({info['source']})"))
    finally:
        if client is not None:
            close_client(client)
    return table, made


def _say_window(window, energy_target: float, computed_px: int) -> None:
    w, frac = window.px, window.held
    if frac < energy_target:
        console.print(f"[yellow]warning:[/yellow] even {w} px hold only {frac:.2%} of the light that reaches any "
                      f"window (target {energy_target:.2%}): raise --max-window (a 2D optic may need a larger --pupil-n).")
    else:
        console.print(f"window auto: {w} px hold {frac:.2%} of the light that reaches any window (computed at "
                      f"{computed_px} px)")


def _attach_halo(table, builder, spectrum) -> None:
    from ..pipeline import attach_halo

    with err.status("halo: the light around the window (the render's builder)"):
        hb = attach_halo(table, builder, spectrum=spectrum)
    if hb is not None and table.halo is not None:
        held, core = 1 - table.halo.energy(), 1 - table.energy()
        spectra = builder.spectra
        console.print(f"halo: {hb.window_px} px at {hb.pitch_um:g} um holds " + ", ".join(
            f"{s.channel} {held[c].min():.0%}-{held[c].max():.0%}" for c, s in enumerate(spectra))
            + " of the light entering the aperture (the window itself: " + ", ".join(
            f"{s.channel} {core[c].min():.0%}-{core[c].max():.0%}" for c, s in enumerate(spectra)) + ")")


def _say_written(out, table, builder, wall: float, optic, sweep) -> dict:
    """Say what was written; the JSON summary's fields."""
    from ..psf.metrics import depth_variation
    from ..psf.table import content_sha256

    spectra, dev = builder.spectra, builder.device
    entries = len(spectra) * len(table.depth_m)
    console.print(f"wrote {out}: psf{list(table.psf.shape)} in {wall:.1f} s ({builder.computed} computed, "
                  f"{entries - builder.computed} from the cache)")
    if builder.last_stats:
        st = builder.last_stats
        console.print(f"  shared propagations: {st['wavelengths']} wavelengths x {st['nodes']} psi nodes = "
                      f"{st['propagations']} (unshared: {st['pairs_unshared']})")
    var = {s.channel: depth_variation(table.psf[c]) for c, s in enumerate(spectra)}
    for c, s in enumerate(spectra):
        eo = table.energy()[c]
        console.print(f"  {s.channel}: depth variation {var[s.channel]:.3f}, energy outside window "
                      f"{eo.min():.3%}–{eo.max():.3%}")
    return dict(out=str(out), shape=list(table.psf.shape), channels=table.channels, depths_m=list(table.depth_m),
                sensor_range_mm=list(sweep), sensor=builder.sensor, optic=optic.name, optic_hash=optic.content_hash,
                method=builder.engine.method, device=dev.describe() if dev else None, seconds=wall,
                computed=builder.computed, from_cache=entries - builder.computed, depth_variation=var,
                energy_outside=table.energy().tolist(), content_sha256=content_sha256(table),
                settings=builder.settings.as_dict())


def _plot(plot: Path, table, builder, depths, optic) -> str:
    """A Fig. 2-like PNG: the Fresnel and tri-focal references beside this table's green channel."""
    from ..psf.fig2 import fig2_panels
    from ..psf.metrics import depth_variation, plot_cross_sections

    spectra = builder.spectra
    g = next((c for c, s in enumerate(spectra) if s.channel == "g"), 0)
    finite = [d for d in depths if np.isfinite(d)] or [2.0]
    pitch = builder.pitch_um
    with err.status("figure: the Fresnel and tri-focal references of Fig. 2 (radial path)"):
        panels = [*fig2_panels(depths_m=finite, pitch_um=pitch),
                  (f"{optic.name} ({spectra[g].channel}, this table)", depths, table.psf[g])]
        plot_cross_sections(panels, plot, pitch)
    pvar = {t: depth_variation(p) for t, _, p in panels}
    console.print(f"figure {plot}: depth variation " + "; ".join(f"{k} {v:.3f}" for k, v in pvar.items()))
    return str(plot)
