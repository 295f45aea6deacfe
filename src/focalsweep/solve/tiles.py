"""Overlapping tiles of an image and their seamless blend, for images larger than a device.

A :class:`TileLayout` says where the tiles are and how much each counts where they overlap
(raised-cosine weights forming a partition of unity). :func:`~focalsweep.solve.api.deconvolve_tiled`
solves its tiles one after another; a dask cluster solves them as separate tasks
(``focalsweep.batch.cluster``) and blends them with the same :meth:`TileLayout.blend`, in the same tile
order, so both give the same image.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError


def _starts(n: int, tile: int, overlap: int) -> list[int]:
    if n <= tile:
        return [0]
    starts = list(range(0, n - tile, tile - overlap)) + [n - tile]
    return sorted(set(starts))


def _weight(length: int, overlap: int, first: bool, last: bool) -> np.ndarray:
    w = np.ones(length)
    if overlap > 0:
        ramp = 0.5 - 0.5 * np.cos(np.pi * (np.arange(overlap) + 0.5) / overlap)
        if not first:
            w[:overlap] = ramp
        if not last:
            w[-overlap:] = ramp[::-1]
    return w


@dataclass(frozen=True)
class TileLayout:
    """Tiles of an image of *shape* (with its channel axis, or None for 2D) of at most *tile*
    (rows, columns) pixels, overlapping by *overlap* pixels."""

    shape: tuple[int, ...]
    channel_axis: int | None
    tile: tuple[int, int]
    overlap: int

    @classmethod
    def plan(cls, shape, channel_axis, tile, support: int, overlap: int | None = None) -> TileLayout:
        """The layout for a PSF of *support* pixels: the overlap defaults to twice the support
        and must be at least the support; each tile must step at least one overlap past the last."""
        ov = 2 * support if overlap is None else int(overlap)
        if ov < support:
            raise ConfigError(f"tile overlap {ov} is below the PSF support {support}; use at least {support}.")
        tt = np.atleast_1d(np.asarray(tile)).astype(int)
        th, tw = int(tt[0]), int(tt[-1])
        lay = cls(tuple(int(s) for s in shape), None if channel_axis is None else channel_axis % len(shape), (th, tw), ov)
        H, W = lay.image_hw
        if min(th, tw) < 2 * ov and (H > th or W > tw):
            # each tile must add at least an overlap's width of new pixels, or the tile count explodes
            # (tile 65 over a 64 px overlap: a 1 px step, thousands of solves)
            raise ConfigError(f"tile size {min(th, tw)} px steps only {min(th, tw) - ov} px past the {ov} px overlap "
                              f"(twice the PSF support {support}); use a tile of at least {2 * ov} px.")
        return lay

    @property
    def image_hw(self) -> tuple[int, int]:
        if self.channel_axis is None:
            return self.shape[-2], self.shape[-1]
        H, W = (s for i, s in enumerate(self.shape) if i != self.channel_axis)
        return H, W

    @property
    def origins(self) -> list[tuple[int, int]]:
        """The (row, column) of each tile's top-left pixel, in blend order."""
        (H, W), (th, tw) = self.image_hw, self.tile
        return [(y, x) for y in _starts(H, th, self.overlap) for x in _starts(W, tw, self.overlap)]

    def __len__(self) -> int:
        return len(self.origins)

    def _slices(self, k: int) -> tuple:
        y0, x0 = self.origins[k]
        (H, W), (th, tw) = self.image_hw, self.tile
        sy, sx = slice(y0, min(y0 + th, H)), slice(x0, min(x0 + tw, W))
        sl: list = [slice(None)] * len(self.shape)
        dims = [i for i in range(len(self.shape)) if i != self.channel_axis] if self.channel_axis is not None \
            else [len(self.shape) - 2, len(self.shape) - 1]
        sl[dims[0]], sl[dims[1]] = sy, sx
        return tuple(sl)

    def piece(self, image: np.ndarray, k: int) -> np.ndarray:
        """Tile *k* of *image* (a view)."""
        return np.asarray(image)[self._slices(k)]

    def weight(self, k: int) -> np.ndarray:
        """Tile *k*'s blend weight (rows x columns)."""
        (H, W), (th, tw) = self.image_hw, self.tile
        ys = sorted({y for y, _ in self.origins})
        xs = sorted({x for _, x in self.origins})
        y0, x0 = self.origins[k]
        iy, ix = ys.index(y0), xs.index(x0)
        hh, ww = min(th, H - y0), min(tw, W - x0)
        wy = _weight(hh, self.overlap if len(ys) > 1 else 0, iy == 0, iy == len(ys) - 1)
        wx = _weight(ww, self.overlap if len(xs) > 1 else 0, ix == 0, ix == len(xs) - 1)
        return wy[:, None] * wx[None, :]

    def blend(self, results: Iterable[np.ndarray], dtype) -> np.ndarray:
        """The image from every tile's result, given in tile order."""
        out = np.zeros(self.shape, dtype=np.float64)
        wsum = np.zeros(self.image_hw)
        n = 0
        for k, res in enumerate(results):
            sl, wgt = self._slices(k), self.weight(k)
            out[sl] += res * (wgt if self.channel_axis is None else np.expand_dims(wgt, self.channel_axis))
            y0, x0 = self.origins[k]
            wsum[y0 : y0 + wgt.shape[0], x0 : x0 + wgt.shape[1]] += wgt
            n += 1
        if n != len(self):
            raise ValueError(f"blend got {n} tile results for a layout of {len(self)} tiles")
        out /= wsum if self.channel_axis is None else np.expand_dims(wsum, self.channel_axis)
        dt = np.dtype(dtype)
        return out.astype(dt if dt.kind == "f" and dt.itemsize >= 4 else np.float32)


def bytes_per_pixel(channels: int, refs: int, itemsize: int) -> float:
    """Device memory of the solver per padded pixel, as the engine allocates it (unknown boundary,
    the default and the larger model), measured on a 64 x 64 grid."""
    from .engine import ADMMEngine

    return ADMMEngine.device_bytes(channels, 64, 64, refs, True, itemsize) / (64 * 64)


HOST_BYTES_PER_PX = 100  # CPU devices: a solve's host arrays beyond the engine's buffers, per padded RGB pixel
# (bench/scaling.py, 2026-12-25: 323-345 bytes per pixel at the peak in all, 224-229 the engine's)


def device_budget(dev, memory_bytes: int | None = None) -> tuple[int, int]:
    """(bytes the engine's buffers of one solve may use, bytes per real value) on *dev*.

    The memory a solve may use is *memory_bytes*, else ``FOCALSWEEP_MEMORY``, else half the
    device's memory (at most four of its largest allocations) and, on a CPU device, at most half
    the host memory available now. On a CPU device the host arrays share that memory: the engine
    gets its share by the measured bytes per pixel (HOST_BYTES_PER_PX beside bytes_per_pixel)."""
    from ..config import config

    itemsize = int(dev.real_dtype.itemsize)
    total = memory_bytes if memory_bytes is not None else config().memory_bytes
    if total is None:
        total = int(min(dev.info.global_mem_bytes // 2, dev.info.max_alloc_bytes * 4))
        avail = available_host_bytes() if dev.info.is_cpu else None
        if avail is not None:
            total = min(total, avail // 2)
    if dev.info.is_cpu:
        per = bytes_per_pixel(3, 2, itemsize)
        total = int(total * per / (per + HOST_BYTES_PER_PX * itemsize / 4))
    return int(total), itemsize


def available_host_bytes() -> int | None:
    """MemAvailable of /proc/meminfo (Linux), else None."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def auto_tile(shape, channels: int, dev, psf_support: int, budget: tuple[int, int] | None = None) -> int | None:
    """A tile size when the whole image would not fit in *dev*'s :func:`device_budget`, else None
    (*budget*: a :func:`device_budget` to use instead, e.g. the smallest of a cluster's or one for
    a given ``memory_bytes``)."""
    H, W = shape
    budget_bytes, itemsize = budget or device_budget(dev)
    per_px = bytes_per_pixel(channels, channels - 1, itemsize)
    need = (H + 2 * psf_support) * (W + 2 * psf_support) * per_px
    if need <= budget_bytes:
        return None
    side = int(np.sqrt(budget_bytes / per_px)) - 2 * psf_support
    return max(side, 4 * psf_support)
