"""Captures on disk: an image plus a JSON sidecar, the same format for simulated and real ones.

An image is ``NAME.tif`` (16-bit for raw mosaics, float32 otherwise; PNG and NPY are read too)
and ``NAME.json`` holds its metadata: ``cfa`` (a Bayer pattern for raw mosaics), ``black_level``
and ``white_level`` (raw counts), ``sensor``, ``sweep``, ``lens_hash``, ``exposure_ms``,
``noise``... Writes are atomic (temporary file, fsync, rename), the JSON last.
"""

from __future__ import annotations

import io as _io
import json
from pathlib import Path

import numpy as np

from .errors import ConfigError
from .paths import atomic_write

IMAGE_SUFFIXES = (".tif", ".tiff", ".png", ".npy")


def sidecar(path: Path) -> Path:
    return path.with_suffix(".json")


def find_captures(inputs) -> list[Path]:
    """Files and folders -> the image files to process (sorted within each folder)."""
    out: list[Path] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            files = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES and not f.name.startswith("."))
            data_stems = {f.stem for f in files if f.suffix.lower() != ".png"}
            # NAME.png beside NAME.tif / NAME.npy is that capture's 8-bit preview, not a capture
            out += [f for f in files if not (f.suffix.lower() == ".png" and f.stem in data_stems)]
        elif p.is_file():
            if p.suffix.lower() not in IMAGE_SUFFIXES:
                raise ConfigError(f"{p} is not an image ({', '.join(IMAGE_SUFFIXES)}).")
            out.append(p)
        else:
            raise ConfigError(f"{p} does not exist; pass capture files or folders.")
    if not out:
        raise ConfigError("no capture images found in the given paths.")
    return out


def read_capture(path: str | Path) -> tuple[np.ndarray, dict]:
    """(image as float64 in [0, 1], H x W or H x W x C; metadata). Raw mosaics are demosaiced."""
    path = Path(path)
    meta = {}
    if sidecar(path).is_file():
        try:
            meta = json.loads(sidecar(path).read_text())
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{sidecar(path)} is not valid JSON ({exc}).") from None
    suffix = path.suffix.lower()
    if suffix == ".npy":
        raw = np.load(path)
    elif suffix in (".tif", ".tiff"):
        import tifffile

        raw = tifffile.imread(path)
    else:
        import imageio.v3 as iio

        raw = iio.imread(path)
    raw = np.asarray(raw)
    if raw.dtype.kind in "ui":
        white = float(meta.get("white_level", np.iinfo(raw.dtype).max))
        black = float(meta.get("black_level", 0.0))
        img = (raw.astype(np.float64) - black) / (white - black)
    else:
        img = raw.astype(np.float64)
    cfa = meta.get("cfa")
    if cfa and img.ndim == 2:
        from .optics.sensor import demosaic_bilinear

        img = demosaic_bilinear(img, cfa)
        meta = {**meta, "demosaiced": "bilinear"}
    if img.ndim == 3 and img.shape[-1] == 4:  # RGBA PNG
        img = img[..., :3]
    return img, meta


def write_image(path: str | Path, img: np.ndarray, meta: dict, *, preview: bool = True) -> list[Path]:
    """float32 TIFF + optional 8-bit PNG preview + JSON sidecar (last). Refuses non-finite data."""
    import tifffile

    path = Path(path)
    img = np.asarray(img)
    integer = img.dtype.kind in "ui"
    if not integer and not np.isfinite(img).all():
        raise ConfigError(f"refusing to write {path}: the image has non-finite values.")
    written = []
    buf = _io.BytesIO()
    data = img if integer else img.astype(np.float32)  # raw counts stay integers (16-bit TIFF)
    tifffile.imwrite(buf, data, photometric="rgb" if img.ndim == 3 and img.shape[-1] == 3 else "minisblack")
    with atomic_write(path, "wb") as fh:
        fh.write(buf.getvalue())
    written.append(path)
    if preview:
        import imageio.v3 as iio

        png = path.with_suffix(".png")
        b = _io.BytesIO()
        shown = img / max(1, int(img.max())) if integer else img
        iio.imwrite(b, (np.clip(shown, 0, 1) * 255 + 0.5).astype(np.uint8), extension=".png")
        with atomic_write(png, "wb") as fh:
            fh.write(b.getvalue())
        written.append(png)
    with atomic_write(sidecar(path), "w") as fh:
        json.dump(meta, fh, indent=2, default=str)
    written.append(sidecar(path))
    return written
