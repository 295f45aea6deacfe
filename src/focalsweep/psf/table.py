"""PSF tables on disk: HDF5 with psf[channel, depth, y, x], chunked per (channel, depth).

Coordinates: ``depth_m`` (object distances, inf allowed) and the ``channels`` attribute
(e.g. "rgb"); every other parameter is stored as attributes (provenance).
"""

from __future__ import annotations

import functools
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ..paths import atomic_write

log = logging.getLogger("focalsweep.psf")


CHANNEL_LETTERS = "rgb"


def check_depth(depth_m, what: str = "depth_m") -> float:
    """An object distance in metres: finite and > 0, or inf; ConfigError otherwise."""
    try:
        d = float(depth_m)
    except (TypeError, ValueError):
        raise ConfigError(f"{what} must be a distance in metres, got {depth_m!r}.") from None
    if math.isnan(d) or d <= 0:
        raise ConfigError(f"{what} must be > 0 metres (inf allowed), got {depth_m!r}.")
    return d


def _inverse(d: np.ndarray) -> np.ndarray:
    d = np.asarray(d, dtype=np.float64)
    return np.where(np.isinf(d), 0.0, 1.0 / np.where(np.isinf(d), 1.0, d))


@dataclass
class PSFTable:
    psf: np.ndarray  # (C, D, h, w)
    depth_m: np.ndarray  # (D,)
    channels: str = "rgb"
    attrs: dict = field(default_factory=dict)

    def __post_init__(self):
        psf = np.asarray(self.psf)
        if psf.ndim != 4 or 0 in psf.shape:
            raise ConfigError(f"a PSF table is (channel, depth, y, x) with no empty axis, got shape {psf.shape}.")
        depth = np.atleast_1d(np.asarray(self.depth_m, dtype=np.float64))
        if depth.shape != (psf.shape[1],):
            raise ConfigError(f"the table has {psf.shape[1]} depth slice(s) but {depth.size} depth_m value(s); "
                              "give one distance per slice.")
        if np.isnan(depth).any() or (depth <= 0).any():
            raise ConfigError(f"table depths must be > 0 metres (inf allowed), got {depth.tolist()}.")
        ch = str(self.channels)
        if len(ch) != psf.shape[0] or any(c not in CHANNEL_LETTERS for c in ch) or len(set(ch)) != len(ch):
            raise ConfigError(f"table channels {ch!r} do not describe {psf.shape[0]} channel(s): use distinct letters "
                              f"of {CHANNEL_LETTERS!r}, one per channel (e.g. 'rgb' or 'g').")
        self.depth_m = depth

    def nearest(self, depth_m: float) -> int:
        """Index of the tabulated depth nearest in dioptres (the natural metric of defocus)."""
        target = check_depth(depth_m)
        inv = _inverse(self.depth_m)
        return int(np.argmin(np.abs(inv - (0.0 if math.isinf(target) else 1.0 / target))))

    def entry(self, depth_m: float | None = None, *, info: dict | None = None) -> np.ndarray:
        """(C, h, w) PSFs at the nearest tabulated depth; without a depth the depth-averaged PSF
        (the sweep makes the PSF nearly depth-invariant), each channel normalized to sum 1.
        Channels come in the table's order; ``info`` gets the depth used and any warning."""
        if depth_m is None:
            p = self.psf.mean(axis=1)
            used = "mean over depths"
        else:
            k = self.nearest(depth_m)
            p = self.psf[:, k]
            used = float(self.depth_m[k])
            inv = _inverse(self.depth_m)
            target = 0.0 if math.isinf(float(depth_m)) else 1.0 / float(depth_m)
            step = float(np.max(np.diff(np.sort(inv)))) if inv.size > 1 else 0.0
            if not (inv.min() - 0.5 * step - 1e-12 <= target <= inv.max() + 0.5 * step + 1e-12):
                far = ", ".join("inf" if math.isinf(x) else f"{x:g}" for x in self.depth_m)
                msg = (f"depth {float(depth_m):g} m lies outside the table's depths ({far} m); using the nearest, "
                       f"{used:g} m: compute a table that covers it")
                log.warning(msg)
                if info is not None:
                    info.setdefault("warnings", []).append(msg)
        if info is not None:
            info["psf_depth_m"] = used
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
            if "psf" not in f or not isinstance(f["psf"], h5py.Dataset):
                raise ConfigError(f"{path} has no 'psf' dataset; it is not a focalsweep PSF table.")
            psf = f["psf"][...]
            if psf.ndim != 4:
                raise ConfigError(f"{path}: psf must be 4D (channel, depth, y, x), got shape {psf.shape}.")
            if psf.dtype.kind not in "fiu":
                raise ConfigError(f"{path}: psf holds {psf.dtype} values, not intensities.")
            depth = f["depth_m"][...] if "depth_m" in f else np.full(psf.shape[1], np.nan)
            attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    except ConfigError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise ConfigError(f"{path} is not a readable HDF5 file ({exc}).") from None
    channels = str(attrs.pop("channels", "rgb"[: psf.shape[0]]))
    psf = psf.astype(np.float64)
    if not np.isfinite(psf).all() or (psf < 0).any():
        raise ConfigError(f"{path}: the PSFs hold non-finite or negative values; recompute the table.")
    try:
        depth = np.asarray(depth, dtype=np.float64).reshape(-1)
        return PSFTable(psf, depth, channels, attrs)
    except (ConfigError, ValueError, TypeError) as exc:
        raise ConfigError(f"{path}: {exc}") from None


def rgb_order(psf: np.ndarray, channels: str) -> np.ndarray:
    """(C, h, w) PSFs in r, g, b order whatever order the table stores them in."""
    if len(channels) == 3 and sorted(channels) == sorted(CHANNEL_LETTERS) and channels != CHANNEL_LETTERS:
        return psf[[channels.index(c) for c in CHANNEL_LETTERS]]
    return psf


def load_psf(path: str | Path, depth_m: float | None = None, *, info: dict | None = None) -> np.ndarray:
    """PSFs for reconstruction from a table (.h5) or an array file (.npy / .tif): 2D or (C, h, w).

    A table's channels come back in r, g, b order; ``info`` (a dict) gets what the table says of
    itself (channels, optic hash, pixel pitch, the depth used) for the caller's consistency checks."""
    path = Path(path)
    suffix = path.suffix.lower()
    if depth_m is not None:
        check_depth(depth_m, "--depth-m")
    if suffix in (".h5", ".hdf5"):
        t = read_table(path)
        e = t.entry(depth_m, info=info)
        if info is not None:
            info.update(channels="".join(sorted(t.channels, key=CHANNEL_LETTERS.index)) if len(t.channels) == 3 else t.channels,
                        stored_channels=t.channels, optic_hash=t.attrs.get("optic_hash"), optic=t.attrs.get("optic"),
                        pitch_um=t.attrs.get("pitch_um"))
        return rgb_order(e, t.channels)
    if not path.is_file():
        raise ConfigError(f"PSF file {path} does not exist.")
    if suffix not in (".npy", ".tif", ".tiff"):
        raise ConfigError(f"PSF file {path}: use an HDF5 table (.h5), .npy or .tif.")
    from ..io import read_image_array

    arr = np.asarray(read_image_array(path), dtype=np.float64)
    if arr.ndim not in (2, 3):
        raise ConfigError(f"PSF array in {path} must be 2D or (channels, h, w), got shape {arr.shape}.")
    return arr


# ------------------------------------------------------------------------------------------------
# Computing tables: lazily, entry by entry, with a content-addressed entry cache (so an
# interrupted run resumes with every finished entry, and tables that share entries share work).
@functools.lru_cache(maxsize=1)
def engine_identity() -> str:
    """Hash of the code a PSF entry depends on (psf/ and optics/ sources, propagate.cl, common.h),
    so that entries cached by another engine are never served after a change."""
    import hashlib

    from ..paths import kernel_dir

    pkg = Path(__file__).resolve().parent.parent
    files = sorted((pkg / "psf").glob("*.py")) + sorted((pkg / "optics").glob("*.py"))
    files += [kernel_dir() / "propagate.cl", kernel_dir() / "common.h"]
    h = hashlib.sha256(f"engine-{ENGINE_VERSION}".encode())
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


ENGINE_VERSION = 2  # raise when the meaning of a cached entry changes


def _entry_key(optic_hash: str, spectrum, depth_m: float, sweep_mm, pitch_um: float, window_px: int, settings) -> str:
    import hashlib

    d = {
        "optic": optic_hash, "wl": list(spectrum.wavelengths_nm), "w": list(spectrum.weights), "depth": repr(float(depth_m)),
        "sweep": [float(s) for s in np.atleast_1d(sweep_mm)], "pitch": pitch_um, "window": window_px,
        "settings": settings.as_dict(), "engine": engine_identity(),
    }
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:24]


def _entry_checksum(psf: np.ndarray, outside: float) -> str:
    import hashlib

    h = hashlib.sha256(np.ascontiguousarray(psf, dtype=np.float64).tobytes())
    h.update(repr(float(outside)).encode())
    return h.hexdigest()


class TableBuilder:
    """Computes (channel, depth) entries on request, reading finished ones from the cache."""

    def __init__(self, optic, *, spectra, sweep_mm, pitch_um: float, window_px: int, settings=None, device=None,
                 cache: bool = True):
        from ..paths import cache_dir
        from .optic import as_optic
        from .engine import PSFEngine
        from .settings import PSFSettings

        self.optic = as_optic(optic)
        self.spectra = list(spectra)
        sw = np.atleast_1d(np.asarray(sweep_mm, dtype=np.float64))
        if sw.size not in (1, 2) or not np.isfinite(sw).all() or (sw <= 0).any() or (sw.size == 2 and sw[1] < sw[0]):
            raise ConfigError(f"sensor positions {sweep_mm!r} must be one distance or START <= END, finite and > 0 mm.")
        self.sweep_mm = sweep_mm
        if isinstance(window_px, bool) or int(window_px) != window_px or not 1 <= int(window_px) <= 8192:
            raise ConfigError(f"the PSF window must be a whole number of pixels in 1-8192, got {window_px!r}.")
        if not (isinstance(pitch_um, (int, float, np.floating)) and math.isfinite(pitch_um) and pitch_um > 0):
            raise ConfigError(f"the pixel pitch must be finite and > 0 um, got {pitch_um!r}.")
        self.pitch_um = float(pitch_um)
        self.window_px = int(window_px)
        self.settings = settings or PSFSettings()
        self.engine = PSFEngine(self.optic, settings=self.settings, device=device)
        self.cache_dir = (cache_dir() / "psf-entries") if cache else None
        self.computed = 0  # entries propagated by this builder (not read from the cache)
        self.checkpoint_s = 20.0  # minimum seconds between batch checkpoints
        self.last_stats: dict = {}
        self.damaged: list[str] = []  # cache files found damaged and recomputed

    def _key(self, c: int, depth_m: float) -> str:
        return _entry_key(self.optic.content_hash, self.spectra[c], depth_m, self.sweep_mm, self.pitch_um, self.window_px,
                          self.settings)

    def _cached(self, c: int, depth_m: float):
        """A cached entry, verified against its checksum; a damaged or edited one is removed (with a
        warning naming the file) and recomputed."""
        if self.cache_dir is None:
            return None
        path = self.cache_dir / f"{self._key(c, depth_m)}.npz"
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                psf, outside, stored = z["psf"], float(z["outside"]), str(z["sha256"])
            ok = stored == _entry_checksum(psf, outside) and psf.shape == (self.window_px, self.window_px)
            why = "its checksum does not match its content"
        except Exception as exc:  # noqa: BLE001 - truncated zip, missing member, bad header: all mean "damaged"
            ok, why = False, f"it is unreadable ({type(exc).__name__}: {exc})"
        if not ok:
            log.warning("cached PSF entry %s is damaged (%s); it is removed and recomputed.", path, why)
            self.damaged.append(str(path))
            path.unlink(missing_ok=True)
            return None
        return psf, outside

    def _store(self, c: int, depth_m: float, psf: np.ndarray, outside: float) -> None:
        if self.cache_dir is not None:
            psf = np.asarray(psf, dtype=np.float64)
            _write_npz(self.cache_dir / f"{self._key(c, depth_m)}.npz", psf=psf, outside=outside,
                       sha256=_entry_checksum(psf, outside))

    def entry(self, channel_index: int, depth_m: float):
        """(psf (M, M), energy_outside, source) for one channel and depth."""
        depth_m = check_depth(depth_m)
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
        where the engine shares propagations, else entry by entry."""
        depths_m = [check_depth(d, "a table depth") for d in depths_m]
        if len(set(depths_m)) != len(depths_m) or not depths_m:
            raise ConfigError(f"table depths {depths_m} must be distinct and at least one.")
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
            p, o = self._batch(chans, [depths_m[k] for k in ks], progress)  # every channel in one batch
            self.computed += len(missing)  # (the batch's rectangle may redo a cached one)
            for ci, c in enumerate(chans):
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
            if not (0 < a < b) or not math.isfinite(a) or math.isnan(b) or n < 1:
                raise ValueError
            if n == 1:
                return [a]
            inv = np.linspace(1 / a, 0.0 if math.isinf(b) else 1 / b, n)
            return [float(1 / v) if v > 0 else math.inf for v in inv]
        vals = [math.inf if t.strip() == "inf" else float(t) for t in text.split(",")]
        if any(math.isnan(v) or v <= 0 for v in vals):
            raise ValueError
        if len(set(vals)) != len(vals):
            raise ConfigError(f"depths {text!r} list a distance twice; give each depth once.")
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
    if not (math.isfinite(a) and math.isfinite(b)) or a <= 0 or b < a:
        raise ConfigError(f"sweep {text!r}: need finite 0 < START <= END (sensor distances in mm).")
    return a, b
