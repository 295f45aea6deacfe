"""Batch reconstruction: files in, files out, reading ahead and writing behind the solver."""

from __future__ import annotations

import concurrent.futures as cf
import time
from pathlib import Path

import numpy as np

from .device import select_device
from .errors import FocalSweepError
from .io import find_captures, read_capture, write_image
from .psf.table import load_psf
from .solve.api import SolverParams, deconvolve, deconvolve_tiled


def bytes_per_pixel(channels: int, refs: int, itemsize: int) -> int:
    """Device memory of the solver per padded pixel (see solve/engine.py's buffers)."""
    real = 3 + 4 + 2 * max(refs, 1) + 5  # img, ref, r, u(2), q(2), v(2M), kx, dv, wb, s, den/2...
    cplx = 2 + 2 + 2  # R, S, otf/ktb half spectra (about half a complex per pixel each)
    return channels * (real + cplx) * itemsize


def auto_tile(shape, channels: int, dev, psf_support: int) -> int | None:
    """A tile size when the whole image would not fit in half the device memory, else None."""
    H, W = shape
    need = (H + 2 * psf_support) * (W + 2 * psf_support) * bytes_per_pixel(channels, channels - 1, dev.real_dtype.itemsize)
    budget = min(dev.info.global_mem_bytes // 2, dev.info.max_alloc_bytes * 4)
    if need <= budget:
        return None
    side = int(np.sqrt(budget / bytes_per_pixel(channels, channels - 1, dev.real_dtype.itemsize))) - 2 * psf_support
    return max(side, 4 * psf_support)


def run_batch(inputs, *, psf_path, out: Path, depth_m=None, params: dict, tile=None, device_pattern=None,
              precision=None, fft=None, console=None) -> list[tuple[Path, str]]:
    """Reconstruct every capture; returns [(path, error)] for those that failed (nothing written)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    files = find_captures(inputs)
    psf = load_psf(psf_path, depth_m)
    p = SolverParams(**params).resolved()
    dev = select_device(device_pattern, precision=precision)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if console is not None:
        console.print(f"[bold]device[/bold]  {dev.describe()}")
    failures: list[tuple[Path, str]] = []
    total_iters = p.iterations_tv + (p.iterations_cross if p.cross else 0)
    reader = cf.ThreadPoolExecutor(1, thread_name_prefix="read")
    writer = cf.ThreadPoolExecutor(1, thread_name_prefix="write")
    pending_write: cf.Future | None = None
    announced = False
    progress = Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        TimeRemainingColumn(), console=console, transient=False, disable=console is None,
    )
    with progress:
        t_images = progress.add_task("images", total=len(files))
        t_iter = progress.add_task("iterations", total=total_iters)
        nxt = reader.submit(read_capture, files[0])  # read ahead: upload/compute/download overlap
        for i, path in enumerate(files):
            try:
                img, meta = nxt.result()
            except FocalSweepError as exc:
                img, meta = None, str(exc)
            if i + 1 < len(files):
                nxt = reader.submit(read_capture, files[i + 1])
            if img is None:
                failures.append((path, meta))
                progress.console.print(f"[red]error[/red] {path}: {meta}")
                progress.advance(t_images)
                continue
            progress.update(t_iter, completed=0, description=f"{path.name}")
            offset = {"tv": 0, "cross": p.iterations_tv}
            info: dict = {}
            cb = lambda k, res, t: progress.update(t_iter, completed=offset[res["phase"]] + k)  # noqa: E731
            try:
                chan_axis = -1 if img.ndim == 3 else None
                pimg = psf
                if img.ndim == 2 and np.ndim(psf) == 3:
                    if psf.shape[0] != 1:
                        raise FocalSweepError(
                            f"{path} is a mono image but the PSF has {psf.shape[0]} channels; pass a mono PSF."
                        )
                    pimg = psf[0]
                support = int(max(np.shape(pimg)[-2:]))
                tsize = tile or auto_tile(img.shape[:2], img.shape[2] if img.ndim == 3 else 1, dev, support)
                t0 = time.perf_counter()
                kw = dict(channel_axis=chan_axis, params=p, device=dev, fft=fft, callback=cb, check_every=5)
                if tsize:
                    res = deconvolve_tiled(img, pimg, tile=tsize, **kw)
                    info["tiled"] = tsize
                else:
                    res = deconvolve(img, pimg, info=info, **kw)
                wall = time.perf_counter() - t0
            except FocalSweepError as exc:
                failures.append((path, str(exc)))
                progress.console.print(f"[red]error[/red] {path}: {exc}")
                progress.advance(t_images)
                continue
            if not announced and console is not None and "fft" in info:
                progress.console.print(f"[bold]FFT[/bold]     {info['fft']}")
                announced = True
            meta_out = {
                "source": str(path), "source_metadata": meta, "psf": str(psf_path), "depth_m": depth_m,
                "wall_s": wall, **info,
            }
            if pending_write is not None:
                pending_write.result()  # at most one image waiting to be written: bounded memory
            pending_write = writer.submit(write_image, out / f"{path.stem}-recon.tif", res, meta_out)
            progress.console.print(f"{path.name}: {wall:.2f} s → {out / (path.stem + '-recon.tif')}")
            progress.advance(t_images)
        if pending_write is not None:
            pending_write.result()
    reader.shutdown()
    writer.shutdown()
    return failures
