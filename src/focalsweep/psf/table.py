"""PSF tables on disk: HDF5 with psf[channel, depth, y, x], chunked per (channel, depth).

Coordinates: ``depth_m`` (object distances, inf allowed) and the ``channels`` attribute
(e.g. "rgb"); every other parameter is stored as attributes (provenance).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ..paths import atomic_write


@dataclass
class PSFTable:
    psf: np.ndarray  # (C, D, h, w)
    depth_m: np.ndarray  # (D,)
    channels: str = "rgb"
    attrs: dict = field(default_factory=dict)

    def entry(self, depth_m: float | None = None) -> np.ndarray:
        """(C, h, w) PSFs at the nearest tabulated depth; without a depth the depth-averaged PSF
        (the sweep makes the PSF nearly depth-invariant), each channel normalized to sum 1."""
        if depth_m is None:
            p = self.psf.mean(axis=1)
        else:
            d = np.asarray(self.depth_m, dtype=np.float64)
            inv = np.where(np.isinf(d), 0.0, 1.0 / np.where(np.isinf(d), 1.0, d))
            target = 0.0 if math.isinf(depth_m) else 1.0 / depth_m
            k = int(np.argmin(np.abs(inv - target)))  # nearest in dioptres, the natural metric
            p = self.psf[:, k]
        s = p.sum(axis=(-2, -1), keepdims=True)
        return p / np.where(s > 0, s, 1)


def write_table(path: str | Path, table: PSFTable) -> None:
    import h5py

    C, D, h, w = table.psf.shape
    path = Path(path)
    with atomic_write(path, "wb") as fh:
        with h5py.File(fh, "w") as f:
            ds = f.create_dataset("psf", data=table.psf.astype(np.float32), chunks=(1, 1, h, w))
            ds.attrs["axes"] = "channel, depth, y, x"
            f.create_dataset("depth_m", data=np.asarray(table.depth_m, dtype=np.float64))
            f.attrs["channels"] = table.channels
            for k, v in table.attrs.items():
                f.attrs[k] = v if isinstance(v, (int, float, str)) else json.dumps(v)


def read_table(path: str | Path) -> PSFTable:
    import h5py

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"PSF table {path} does not exist; make one with `focalsweep psf` or `focalsweep capture psf`.")
    try:
        with h5py.File(path, "r") as f:
            if "psf" not in f:
                raise ConfigError(f"{path} has no 'psf' dataset; it is not a focalsweep PSF table.")
            psf = f["psf"][...]
            if psf.ndim != 4:
                raise ConfigError(f"{path}: psf must be 4D (channel, depth, y, x), got shape {psf.shape}.")
            depth = f["depth_m"][...] if "depth_m" in f else np.full(psf.shape[1], np.nan)
            attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    except OSError as exc:
        raise ConfigError(f"{path} is not a readable HDF5 file ({exc}).") from None
    channels = str(attrs.pop("channels", "rgb"[: psf.shape[0]]))
    return PSFTable(psf.astype(np.float64), depth, channels, attrs)


def load_psf(path: str | Path, depth_m: float | None = None) -> np.ndarray:
    """PSFs for reconstruction from a table (.h5) or an array file (.npy / .tif): 2D or (C, h, w)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in (".h5", ".hdf5"):
        return read_table(path).entry(depth_m)
    if not path.is_file():
        raise ConfigError(f"PSF file {path} does not exist.")
    if suffix == ".npy":
        arr = np.load(path)
    elif suffix in (".tif", ".tiff"):
        import tifffile

        arr = tifffile.imread(path)
    else:
        raise ConfigError(f"PSF file {path}: use an HDF5 table (.h5), .npy or .tif.")
    arr = np.asarray(arr, dtype=np.float64)
    if arr.ndim not in (2, 3):
        raise ConfigError(f"PSF array in {path} must be 2D or (channels, h, w), got shape {arr.shape}.")
    return arr


# ------------------------------------------------------------------------------------------------
# Computing tables: lazily, entry by entry, with a content-addressed entry cache (so an
# interrupted run resumes with every finished entry, and tables that share entries share work).
def _entry_key(optic_hash: str, spectrum, depth_m: float, sweep_mm, pitch_um: float, window_px: int, settings) -> str:
    import hashlib

    from .. import __version__

    d = {
        "optic": optic_hash, "wl": list(spectrum.wavelengths_nm), "w": list(spectrum.weights), "depth": repr(float(depth_m)),
        "sweep": [float(s) for s in np.atleast_1d(sweep_mm)], "pitch": pitch_um, "window": window_px,
        "settings": settings.as_dict(), "version": __version__,
    }
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:24]


class TableBuilder:
    """Computes (channel, depth) entries on request, reading finished ones from the cache."""

    def __init__(self, optic, *, spectra, sweep_mm, pitch_um: float, window_px: int, settings=None, device=None,
                 cache: bool = True):
        from ..paths import cache_dir
        from .optic import as_optic
        from .propagate import PSFEngine, PSFSettings

        self.optic = as_optic(optic)
        self.spectra = list(spectra)
        self.sweep_mm = sweep_mm
        self.pitch_um = float(pitch_um)
        self.window_px = int(window_px)
        self.settings = settings or PSFSettings()
        self.engine = PSFEngine(self.optic, settings=self.settings, device=device)
        self.cache_dir = (cache_dir() / "psf-entries") if cache else None
        self.computed = 0  # entries propagated by this builder (not read from the cache)
        self.checkpoint_s = 20.0  # minimum seconds between batch checkpoints
        self.last_stats: dict = {}

    def _key(self, c: int, depth_m: float) -> str:
        return _entry_key(self.optic.content_hash, self.spectra[c], depth_m, self.sweep_mm, self.pitch_um, self.window_px,
                          self.settings)

    def _cached(self, c: int, depth_m: float):
        if self.cache_dir is None:
            return None
        path = self.cache_dir / f"{self._key(c, depth_m)}.npz"
        if not path.is_file():
            return None
        with np.load(path) as z:
            return z["psf"], float(z["outside"])

    def _store(self, c: int, depth_m: float, psf: np.ndarray, outside: float) -> None:
        if self.cache_dir is not None:
            _write_npz(self.cache_dir / f"{self._key(c, depth_m)}.npz", psf=psf, outside=outside)

    def entry(self, channel_index: int, depth_m: float):
        """(psf (M, M), energy_outside, source) for one channel and depth."""
        hit = self._cached(channel_index, depth_m)
        if hit is not None:
            return hit[0], hit[1], "cache"
        e = self.engine.entry(self.spectra[channel_index], depth_m, self.sweep_mm, pitch_um=self.pitch_um,
                              window_px=self.window_px)
        self.computed += 1
        self._store(channel_index, depth_m, e.psf, e.energy_outside)
        return e.psf, e.energy_outside, "computed"

    def _batch(self, chans: list[int], depths: list[float], progress) -> tuple[np.ndarray, np.ndarray]:
        """Missing entries in one shared-propagation run, checkpointed after every wavelength
        (cache_dir()/psf-batches), so an interrupted run resumes where it stopped."""
        import hashlib
        import time

        spectra = [self.spectra[c] for c in chans]
        ckpt = None
        resume = None
        if self.cache_dir is not None:
            bkey = hashlib.sha256(json.dumps([self._key(c, d) for c in chans for d in depths]).encode()).hexdigest()[:24]
            ckpt = self.cache_dir.parent / "psf-batches" / f"{bkey}.npz"
            if ckpt.is_file():
                try:
                    with np.load(ckpt) as z:
                        resume = (int(z["done"]), z["acc"].copy())
                except (OSError, ValueError, KeyError):
                    resume = None  # unreadable checkpoint: start over (it is rewritten atomically)
        last = [time.monotonic()]

        def save(done, acc):
            if ckpt is None or time.monotonic() - last[0] < self.checkpoint_s:
                return
            _write_npz(ckpt, done=done, acc=acc)
            last[0] = time.monotonic()

        fwd = None
        if progress:
            def fwd(n, tot, info):
                progress(n, tot, {**info, "label": f"{''.join(s.channel for s in spectra)}: {info['lambda_nm']:.0f} nm",
                                  "channels": [s.channel for s in spectra]})
        psf, outside, self.last_stats = self.engine.entries(spectra, depths, self.sweep_mm, pitch_um=self.pitch_um,
                                                             window_px=self.window_px, progress=fwd, resume=resume,
                                                             checkpoint=save)
        for ci, c in enumerate(chans):
            for k, d in enumerate(depths):
                self._store(c, d, psf[ci, k], float(outside[ci, k]))
        if ckpt is not None:
            ckpt.unlink(missing_ok=True)
        return psf, outside

    def table(self, depths_m, *, progress=None) -> PSFTable:
        """Every (channel, depth) entry: cached ones read, the rest computed, in one shared batch
        (per group of up to 3 channels) where the engine shares propagations, else entry by entry."""
        C, D = len(self.spectra), len(depths_m)
        psf = np.zeros((C, D, self.window_px, self.window_px))
        outside = np.zeros((C, D))
        missing = []
        for c in range(C):
            for k, dm in enumerate(depths_m):
                hit = self._cached(c, dm)
                if hit is None:
                    missing.append((c, k))
                else:
                    psf[c, k], outside[c, k] = hit
        if missing and self.engine.shares(self.sweep_mm):
            chans = sorted({c for c, _ in missing})
            ks = sorted({k for _, k in missing})
            for g in range(0, len(chans), 3):
                group = chans[g:g + 3]
                p, o = self._batch(group, [depths_m[k] for k in ks], progress)
                self.computed += sum(1 for c, _ in missing if c in group)  # (the batch's rectangle may redo a cached one)
                for ci, c in enumerate(group):
                    psf[c, ks], outside[c, ks] = p[ci], o[ci]
        else:
            n = C * D - len(missing)
            for c, k in missing:
                psf[c, k], outside[c, k], src = self.entry(c, depths_m[k])
                n += 1
                if progress:
                    dm = depths_m[k]
                    progress(n, C * D, {"channel": self.spectra[c].channel, "depth_m": dm, "source": src,
                                        "label": f"{self.spectra[c].channel} @ {dm:.2f} m"})
        attrs = {
            "optic": self.optic.name, "optic_hash": self.optic.content_hash, "pitch_um": self.pitch_um,
            "window_px": self.window_px, "sweep_mm": [float(s) for s in np.atleast_1d(self.sweep_mm)],
            "method": self.engine.method, "settings": self.settings.as_dict(),
            "spectra": [{"channel": s.channel, "wavelengths_nm": s.wavelengths_nm, "weights": s.weights} for s in self.spectra],
            "energy_outside": outside.tolist(),
        }
        from .. import __version__

        attrs["code_version"] = __version__
        return PSFTable(psf, np.asarray(depths_m, dtype=np.float64), "".join(s.channel for s in self.spectra), attrs)


def _write_npz(path: Path, **arrays) -> None:
    import io

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    with atomic_write(path, "wb") as fh:
        fh.write(buf.getvalue())


def parse_depths(text: str) -> list[float]:
    """'1.5:9:11' -> 11 depths from 1.5 to 9 m evenly spaced in 1/u (defocus is linear in 1/u);
    '2,3,inf' -> a list."""
    try:
        if ":" in text:
            a, b, n = text.split(":")
            a, b, n = float(a), float(b), int(n)
            if not (0 < a < b) or n < 1:
                raise ValueError
            if n == 1:
                return [a]
            inv = np.linspace(1 / a, 0.0 if math.isinf(b) else 1 / b, n)
            return [float(1 / v) if v > 0 else math.inf for v in inv]
        vals = [math.inf if t.strip() == "inf" else float(t) for t in text.split(",")]
        if any(v <= 0 for v in vals):
            raise ValueError
        return vals
    except ValueError:
        raise ConfigError(f"depths {text!r}: use NEAR:FAR:COUNT (e.g. 1.5:9:11) or a list like 2,3,inf (metres, > 0).") from None


def parse_sweep(text: str) -> tuple[float, float]:
    try:
        if ":" in text:
            a, b = (float(v) for v in text.split(":"))
        else:
            a = b = float(text)
    except ValueError:
        raise ConfigError(f"sweep {text!r}: use START:END in mm (e.g. 50.75:51.25) or one distance.") from None
    if a <= 0 or b < a:
        raise ConfigError(f"sweep {text!r}: need 0 < START <= END.")
    return a, b
