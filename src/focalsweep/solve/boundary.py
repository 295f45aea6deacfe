"""Boundaries: real captures are not periodic.

The solver works on a padded grid: symmetric (mirror) padding of at least the PSF support on
every side (half the support with unknown boundaries, all that model needs), grown to a 5-smooth
size (rows a multiple of 8). The grid is fixed by the image and the PSF alone, never by the FFT
backend: a solve is periodic over its grid, so a backend-dependent grid is a different problem (a
reikna grid padded to powers of two moved a 40x48 solve by 2e-2 at convergence against the host
FFT's; on one grid they agree to 1e-5); then an edge taper blends the pad toward its own blur by the PSF, so
the wrap-around seam of the periodic FFT model is smooth and consistent with the forward model
(Matlab's ``edgetaper`` idea). The result is cropped back to
the input's size. Measured with the numpy reference: solving at the exact size with periodic
boundaries drops full-frame PSNR from 30.9 to 23.8 dB.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.fft as sfft

from ..runtime.fft_sizes import next_smooth
from ..threads import cpu_workers


@dataclass(frozen=True)
class PadPlan:
    shape: tuple[int, int]  # input (H, W)
    padded: tuple[int, int]  # (H2, W2)
    offset: tuple[int, int]  # top, left

    def crop(self, x):
        (h, w), (t, left) = self.shape, self.offset
        return x[..., t : t + h, left : left + w]

    def mirror(self, x, dtype=np.float64) -> np.ndarray:
        """Channels-first (C, H, W) mirror-padded to the padded grid, in *dtype*."""
        (h, w), (H2, W2), (t, left) = self.shape, self.padded, self.offset
        return np.pad(np.asarray(x, dtype=dtype), ((0, 0), (t, H2 - h - t), (left, W2 - w - left)), mode="symmetric")


PLANE_ALIGN = 1024  # plane sizes (H x W elements) a multiple of this are avoided (plan_padding)


def _smooth_run(n: int, k: int, step: int = 1) -> list[int]:
    """The k smallest multiples of *step* >= n whose quotient by *step* is 5-smooth."""
    out: list[int] = []
    m = -(-n // step)
    while len(out) < k:
        m = next_smooth(m)
        out.append(step * m)
        m += 1
    return out


def plan_padding(shape, psf_shape, *, margin: int | None = None) -> PadPlan:
    """Pad each side by at least the PSF support (or *margin*), to a 5-smooth size whose plane is
    not a multiple of PLANE_ALIGN elements.

    Rows are a multiple of 8 wide (still a fast size), so the solver's kernels use float8. Among
    the first few such sizes the smallest area is taken whose H x W is not a multiple of 1024
    elements (4 KiB of float32): the solver's kernels read some twenty planes at the same pixel, and
    where every plane starts at the same offset modulo 4 KiB they fall into the same cache sets.
    Measured (bench/kernels.py, 2-core AMD EPYC, Intel's CPU runtime, unknown boundaries):
    admm_shrink moved 17-21 GB/s on 2160 x 3200, 2025 x 3072, 1920 x 3200 and 1080 x 1536 grids
    (planes a multiple of 4 KiB), 26 GB/s on 1125 x 1536 (2 KiB: kept, a larger grid costs its
    area in every pass), 30-42 GB/s on 1080 x 1440, 625 x 576 and 2160 x 3000 (1 KiB or less)."""
    h, w = int(shape[0]), int(shape[1])
    ph, pw = int(psf_shape[0]), int(psf_shape[1])
    my = max(ph if margin is None else margin, 4)
    mx = max(pw if margin is None else margin, 4)
    sizes = [(H * W, H, W) for H in _smooth_run(h + 2 * my, 4) for W in _smooth_run(w + 2 * mx, 4, 8)]
    good = [s for s in sizes if (s[1] * s[2]) % PLANE_ALIGN]
    _, H2, W2 = min(good or sizes)
    return PadPlan((h, w), (H2, W2), ((H2 - h) // 2, (W2 - w) // 2))


def psf_to_otf(psf, padded_shape, dtype=np.complex128):
    """rfft2 of the PSF embedded in the padded grid with its centre pixel (h//2, w//2) at (0, 0)."""
    psf = np.asarray(psf, dtype=np.float64)
    H, W = padded_shape
    ph, pw = psf.shape[-2:]
    big = np.zeros(psf.shape[:-2] + (H, W))
    big[..., :ph, :pw] = psf
    big = np.roll(big, (-(ph // 2), -(pw // 2)), axis=(-2, -1))
    return sfft.rfft2(big, workers=cpu_workers()).astype(dtype)  # every core: part of a first image's start


def _ramp(n_total, start, length):
    """1 on [start, start+length), raised-cosine down to 0 at both array ends (periodic)."""
    w = np.zeros(n_total)
    w[start : start + length] = 1.0
    left = start
    right = n_total - start - length
    if left > 0:
        t = (np.arange(left) + 0.5) / left
        w[:left] = 0.5 - 0.5 * np.cos(np.pi * t)
    if right > 0:
        t = (np.arange(right) + 0.5) / right
        w[start + length :] = 0.5 + 0.5 * np.cos(np.pi * t)
    return w


def taper_weights(plan: PadPlan) -> np.ndarray:
    """(H2, W2): 1 on the image, raised-cosine down to 0 across the pad (periodic)."""
    (h, w), (H2, W2), (t, left) = plan.shape, plan.padded, plan.offset
    return _ramp(H2, t, h)[:, None] * _ramp(W2, left, w)[None, :]


def pad_image(img, plan: PadPlan, otf=None, *, taper: bool = True, weights: np.ndarray | None = None):
    """Mirror-pad (C, H, W) to the plan's grid; with an OTF (one per channel, or one for all) and
    ``taper``, edge-taper the pad toward its own blur (``weights``: :func:`taper_weights`, if known)."""
    out = plan.mirror(img)
    if taper and otf is not None:
        blurred = sfft.irfft2(sfft.rfft2(out, workers=-1) * otf, s=plan.padded, workers=-1)
        wgt = taper_weights(plan) if weights is None else weights
        out = wgt * out + (1 - wgt) * blurred
    return out


@dataclass(frozen=True)
class Padded:
    plan: PadPlan
    otf: np.ndarray  # (C, H2, W2 // 2 + 1)
    b: np.ndarray  # (C, H2, W2) padded (and tapered) data
    mask: np.ndarray | None  # (H2, W2) 1 where observed (unknown boundaries), else None
    observed: np.ndarray | None  # (C, H2, W2) data on the observed pixels, zeros elsewhere


@dataclass(frozen=True)
class Grid:
    """What every image of one (H, W) shape and PSF set shares: the padding plan, the OTF, the
    taper weights and the observed-pixel mask. :meth:`pad` is the per-image part."""

    plan: PadPlan
    otf: np.ndarray  # (C, H2, W2 // 2 + 1)
    weights: np.ndarray | None  # taper weights, None without taper
    mask: np.ndarray | None  # unknown boundaries: (H2, W2), 1 where observed

    def mirror(self, chans: np.ndarray, dtype=np.float32) -> np.ndarray:
        """Channels-first data (C, H, W) mirror-padded to the plan's grid, untapered, in *dtype*:
        what the engine tapers on the device (ADMMEngine.load)."""
        return self.plan.mirror(chans, dtype)

    def pad(self, chans: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(b, observed) for channels-first data (C, H, W) of the plan's shape."""
        b = pad_image(chans, self.plan, self.otf, taper=self.weights is not None, weights=self.weights)
        observed = None
        if self.mask is not None:
            (H, W), (t, left) = self.plan.shape, self.plan.offset
            observed = np.zeros((chans.shape[0],) + self.plan.padded)
            observed[:, t : t + H, left : left + W] = chans
        return b, observed


def grid_for(shape, psfs: np.ndarray, *, taper: bool = True, unknown: bool = True) -> Grid:
    """The :class:`Grid` of (H, W) images and (C, h, w) PSFs."""
    # the unknown-boundary model needs half the support per side: an observed pixel then sees only
    # latent pixels inside the grid, so the periodic model is exactly the linear one there; the
    # mirror model keeps the whole support, room for its taper
    margin = max(psfs.shape[-2:]) // 2 + 1 if unknown else None
    plan = plan_padding(shape, psfs.shape[-2:], margin=margin)
    mask = None
    if unknown:
        (H, W), (t, left) = plan.shape, plan.offset
        mask = np.zeros(plan.padded)
        mask[t : t + H, left : left + W] = 1.0
    return Grid(plan, psf_to_otf(psfs, plan.padded), taper_weights(plan) if taper else None, mask)


def prepare(chans: np.ndarray, psfs: np.ndarray, *, taper: bool = True, unknown: bool = True) -> Padded:
    """Everything a solve needs on the padded grid, for channels-first data (C, H, W) and (C, h, w) PSFs."""
    g = grid_for(chans.shape[-2:], psfs, taper=taper, unknown=unknown)
    b, observed = g.pad(chans)
    return Padded(g.plan, g.otf, b, g.mask, observed)
