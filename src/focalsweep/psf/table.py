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
