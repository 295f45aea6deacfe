"""PSF tables on disk: HDF5 with psf[channel, depth, y, x], chunked per (channel, depth).

Coordinates: ``depth_m`` (object distances, inf allowed) and the ``channels`` attribute
(e.g. "rgb"); every other parameter is stored as attributes (provenance). Computing tables is
psf/builder.py; the command line's range strings are psf/ranges.py.
"""

from __future__ import annotations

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


DROP_WARN = 0.01  # a table that drops more than this fraction of a channel's light says so


def energy_warnings(spectra, outside, lost, window_px: int | None = None) -> list[str]:
    """One line per channel whose window misses more than DROP_WARN of the light entering the
    aperture: how much falls outside the window (a halo a larger window holds) and how much no
    window holds (far diffraction orders, sub-sample averaging)."""
    out = []
    outside, lost = np.atleast_2d(np.asarray(outside, float)), np.atleast_2d(np.asarray(lost, float))
    for c, sp in enumerate(spectra):
        name = sp["channel"] if isinstance(sp, dict) else getattr(sp, "channel", str(sp))
        o, lo = outside[c], lost[c]
        if o.max() <= DROP_WARN:
            continue
        halo = o - lo
        win = f"the {window_px} px window" if window_px else "the window"
        msg = (f"channel {name}: {o.min():.1%}–{o.max():.1%} of the light misses {win} "
               f"({halo.min():.1%}–{halo.max():.1%} falls outside it, {lo.min():.1%}–{lo.max():.1%} reaches no window: "
               "far diffraction orders)")
        if halo.max() > DROP_WARN:
            msg += ("; a capture rendered with it alone is sharper than the optics makes it: render with a wider "
                    "window (a scene's halo_window_px, psf --window) and deconvolve with this one knowingly")
        out.append(msg)
    return out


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

    def attr(self, key: str, default=None):
        """An attribute as a Python value: lists and dicts come back from JSON once read from a file."""
        v = self.attrs.get(key, default)
        if isinstance(v, str) and v[:1] in "[{":
            try:
                return json.loads(v)
            except ValueError:
                return v
        return v

    def energy(self, key: str = "energy_outside") -> np.ndarray:
        """(C, D) energy_outside or energy_lost (zeros for a table that does not record it)."""
        v = self.attr(key)
        return np.zeros(self.psf.shape[:2]) if v is None else np.asarray(v, dtype=float).reshape(self.psf.shape[:2])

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
        w = t.attr("energy_warnings") or []
        for msg in [w] if isinstance(w, str) else w:  # said at creation, said again at use
            log.warning("%s: %s", path, msg)
            if info is not None:
                info.setdefault("warnings", []).append(f"{path.name}: {msg}")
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
