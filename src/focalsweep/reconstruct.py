"""Batch reconstruction: files in, files out, reading ahead and writing behind the solver.

Before any solve: the captures are listed (reconstructions found in a folder are never taken as
inputs), the PSF is read, the output folder is checked to be writable and every output name is
fixed and unique (two inputs never write one file). Per capture, any failure — an unreadable file,
a capture that does not match the table, a solver error — is reported with its reason and the
batch goes on; nothing is written for that capture.
"""

from __future__ import annotations

import concurrent.futures as cf
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from .device import select_device
from .errors import ConfigError, FocalSweepError
from .io import RECON_SUFFIX, find_captures, read_capture, write_image
from .paths import check_output_dir
from .psf.table import load_psf
from .solve.api import SolverParams, deconvolve, deconvolve_tiled


def bytes_per_pixel(channels: int, refs: int, itemsize: int) -> float:
    """Device memory of the solver per padded pixel, as the engine allocates it (unknown boundary,
    the default and the larger model), measured on a 64 x 64 grid."""
    from .solve.engine import ADMMEngine

    return ADMMEngine.device_bytes(channels, 64, 64, refs, True, itemsize) / (64 * 64)


def auto_tile(shape, channels: int, dev, psf_support: int) -> int | None:
    """A tile size when the whole image would not fit in half the device memory, else None."""
    H, W = shape
    per_px = bytes_per_pixel(channels, channels - 1, dev.real_dtype.itemsize)
    need = (H + 2 * psf_support) * (W + 2 * psf_support) * per_px
    budget = min(dev.info.global_mem_bytes // 2, dev.info.max_alloc_bytes * 4)
    if need <= budget:
        return None
    side = int(np.sqrt(budget / per_px)) - 2 * psf_support
    return max(side, 4 * psf_support)


def output_names(files: list[Path]) -> list[str]:
    """One unique output file name per input: NAME-recon.tif, disambiguated where stems collide
    (by the input's suffix, then its folder, then a counter)."""
    names = [f"{p.stem}{RECON_SUFFIX}" for p in files]
    groups: dict[str, list[int]] = defaultdict(list)
    for i, n in enumerate(names):
        groups[n].append(i)
    for idx in groups.values():
        if len(idx) < 2:
            continue
        for i in idx:
            p = files[i]
            names[i] = f"{p.stem}-{p.suffix.lstrip('.').lower()}{RECON_SUFFIX}"
        if len({names[i] for i in idx}) < len(idx):
            for i in idx:
                p = files[i]
                names[i] = f"{p.resolve().parent.name}_{p.stem}-{p.suffix.lstrip('.').lower()}{RECON_SUFFIX}"
    seen: dict[str, int] = {}
    out = []
    for n in names:
        k = seen.get(n, 0)
        seen[n] = k + 1
        out.append(f"{n}.tif" if k == 0 else f"{n}-{k}.tif")
    return out


def _capture_pitch_um(meta: dict) -> float | None:
    from .optics.sensor import SENSORS

    s = meta.get("sensor")
    if isinstance(s, dict):
        if isinstance(s.get("pixel_pitch_um"), (int, float)):
            return float(s["pixel_pitch_um"])
        s = s.get("name")
    if isinstance(meta.get("pixel_pitch_um"), (int, float)):
        return float(meta["pixel_pitch_um"])
    if isinstance(s, str) and s in SENSORS:
        return SENSORS[s].pixel_pitch_um
    return None


def check_match(path: Path, meta: dict, psf_info: dict, n_channels: int) -> list[str]:
    """What the capture's sidecar records against what the PSF table says of itself: each
    disagreement, naming both values (empty when they agree or one side does not say)."""
    issues = []
    lens, table_lens = meta.get("lens_hash"), psf_info.get("optic_hash")
    if isinstance(lens, str) and isinstance(table_lens, str) and lens != table_lens:
        issues.append(f"the capture was made with lens {meta.get('lens', '?')} [{lens}] but the PSF table is of "
                      f"{psf_info.get('optic', '?')} [{table_lens}]")
    pitch, table_pitch = _capture_pitch_um(meta), psf_info.get("pitch_um")
    if pitch is not None and isinstance(table_pitch, (int, float)) and abs(pitch - table_pitch) > 1e-6 * table_pitch:
        issues.append(f"the capture's sensor has {pitch:g} um pixels but the PSF table was computed for {table_pitch:g} um")
    ch = psf_info.get("channels")
    cap_ch = meta.get("channels")
    if isinstance(cap_ch, str) and isinstance(ch, str) and n_channels == len(cap_ch) and sorted(cap_ch) != sorted(ch):
        issues.append(f"the capture holds channels {cap_ch!r} but the PSF table {ch!r}")
    return issues


def _result_of_read(fut: cf.Future):
    """(image, metadata, None) or (None, None, the reason the file could not be read)."""
    try:
        img, meta = fut.result()
        return img, meta, None
    except FocalSweepError as exc:
        return None, None, str(exc)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is that file's failure
        return None, None, f"unreadable ({type(exc).__name__}: {exc})"


def _reconstruct_one(path: Path, img, meta: dict, psf, psf_info: dict, *, p, dev, tile, fft, callback,
                     accept_mismatch: bool, warn) -> tuple[np.ndarray, dict, float]:
    """One capture through the solver: (result, solver info, wall seconds); raises ConfigError
    when the capture and the PSF table do not match (unless accepted, then ``warn`` is told)."""
    n_ch = img.shape[2] if img.ndim == 3 else 1
    mismatch = check_match(path, meta, psf_info, n_ch)
    if mismatch and not accept_mismatch:
        raise ConfigError("; ".join(mismatch) + ". Use the matching PSF table, or pass --accept-mismatch "
                          "to reconstruct anyway.")
    for m in mismatch:
        warn(f"{m} (accepted)")
    pimg = psf
    if img.ndim == 2 and np.ndim(psf) == 3:
        if psf.shape[0] != 1:
            raise ConfigError(f"{path} is a mono image but the PSF has {psf.shape[0]} channels; pass a mono PSF.")
        pimg = psf[0]
    support = int(max(np.shape(pimg)[-2:]))
    tsize = tile or auto_tile(img.shape[:2], n_ch, dev, support)
    info: dict = {}
    t0 = time.perf_counter()
    kw = dict(channel_axis=-1 if img.ndim == 3 else None, params=p, device=dev, fft=fft, callback=callback, check_every=5)
    if tsize:
        res = deconvolve_tiled(img, pimg, tile=tsize, **kw)
        info["tiled"] = tsize
    else:
        res = deconvolve(img, pimg, info=info, **kw)
    return res, info, time.perf_counter() - t0


class _Writer:
    """Writes results on a background thread, at most one waiting (bounded memory); a failed
    write is that capture's failure, reported through ``fail``."""

    def __init__(self, fail):
        self.pool = cf.ThreadPoolExecutor(1, thread_name_prefix="write")
        self.pending: tuple[cf.Future, Path] | None = None
        self.fail = fail
        self.written = 0

    def submit(self, target: Path, res, meta: dict, source: Path) -> None:
        self.drain()
        self.pending = (self.pool.submit(write_image, target, res, meta), source)

    def drain(self) -> None:
        if self.pending is None:
            return
        fut, source = self.pending
        self.pending = None
        try:
            fut.result()
            self.written += 1
        except Exception as exc:  # noqa: BLE001 - a failed write is that capture's failure, not the batch's
            self.fail(source, f"writing the result failed ({type(exc).__name__}: {exc})", advance=False)

    def close(self) -> None:
        self.drain()
        self.pool.shutdown()


def run_batch(inputs, *, psf_path, out: Path, depth_m=None, params: dict, tile=None, device_pattern=None,
              precision=None, fft=None, console=None, accept_mismatch: bool = False) -> list[tuple[Path, str]]:
    """Reconstruct every capture; returns [(path, error)] for those that failed (nothing written)."""
    from rich.markup import escape
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    out = check_output_dir(out)
    files = find_captures(inputs)
    psf_info: dict = {}
    psf = load_psf(psf_path, depth_m, info=psf_info)
    p = SolverParams(**params).resolved()
    names = output_names(files)
    inputs_resolved = {f.resolve() for f in files}
    for n in names:
        if (out / n).resolve() in inputs_resolved:
            raise ConfigError(f"the output {out / n} would replace an input; choose another --out (nothing was written).")
    dev = select_device(device_pattern, precision=precision)
    out.mkdir(parents=True, exist_ok=True)
    if console is not None:
        console.print(f"[bold]device[/bold]  {dev.describe()}")
        for w in psf_info.get("warnings", []):
            console.print(f"[yellow]warning:[/yellow] {escape(w)}")
    failures: list[tuple[Path, str]] = []
    total_iters = p.iterations_tv + (p.iterations_cross if p.cross else 0)
    reader = cf.ThreadPoolExecutor(1, thread_name_prefix="read")
    announced = False
    progress = Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        TimeRemainingColumn(), console=console, transient=False, disable=console is None,
    )

    def fail(path, msg, advance=True):
        failures.append((path, msg))
        progress.console.print(f"[red]error[/red] {escape(str(path))}: {escape(msg)}", highlight=False)
        if advance:
            progress.advance(t_images)

    writer = _Writer(fail)
    offset = {"tv": 0, "cross": p.iterations_tv}  # the iterations bar runs over both phases
    with progress:
        t_images = progress.add_task("images", total=len(files))
        t_iter = progress.add_task("iterations", total=total_iters)
        nxt = reader.submit(read_capture, files[0])  # read ahead: upload/compute/download overlap
        for i, path in enumerate(files):
            img, meta, error = _result_of_read(nxt)
            if i + 1 < len(files):
                nxt = reader.submit(read_capture, files[i + 1])
            if error is not None:
                fail(path, error)
                continue

            def warn(msg, path=path):
                progress.console.print(f"[yellow]warning[/yellow] {escape(str(path))}: {escape(msg)}", highlight=False)

            for w in meta.get("input_warnings", []):
                warn(w)
            progress.update(t_iter, completed=0, description=f"{path.name}")
            cb = lambda k, res, t: progress.update(t_iter, completed=offset[res["phase"]] + k)  # noqa: E731
            try:
                res, info, wall = _reconstruct_one(path, img, meta, psf, psf_info, p=p, dev=dev, tile=tile, fft=fft,
                                                   callback=cb, accept_mismatch=accept_mismatch, warn=warn)
            except FocalSweepError as exc:
                fail(path, str(exc))
                continue
            if not announced and console is not None and "fft" in info:
                progress.console.print(f"[bold]FFT[/bold]     {info['fft']}")
                announced = True
            meta_out = {
                "kind": "reconstruction", "source": str(path), "source_metadata": meta, "psf": str(psf_path),
                "depth_m": depth_m, "psf_depth_m": psf_info.get("psf_depth_m"), "wall_s": wall, **info,
            }
            target = out / names[i]
            writer.submit(target, res, meta_out, path)
            progress.console.print(f"{escape(path.name)}: {wall:.2f} s → {escape(str(target))}", highlight=False)
            progress.advance(t_images)
        writer.close()
    reader.shutdown()
    if console is not None:
        console.print(f"{writer.written} of {len(files)} capture(s) reconstructed into {escape(str(out))}"
                      + (f"; [red]{len(failures)} failed[/red]" if failures else ""), highlight=False)
    return failures
