"""Rendering captures: b_c = K_c i_c + n (Eq. 2), only the stages a capture needs.

The scene is blurred as a linear (not circular) convolution by FFT: it is mirror-extended by the
PSF half-size (the scene goes on beyond the field of view) and the 'valid' part is kept, so the
capture has the scene's size and, like a real one, is not periodic; nothing wraps around.

Energy. A kernel is the light of a point that reaches each pixel, as a fraction of the light that
entered the aperture (``absolute_kernels``: a table's normalized PSF times 1 - energy_outside):
what misses the kernel's window, or reaches no window at all (far diffraction orders), is
missing from the capture too, so a render is as bright as the optics makes it; the sum of a
blurred image equals the sum of the scene times the kernel's sum (away from the borders). With
``normalize=True`` each kernel is scaled to sum 1 instead (what a deconvolution assumes).
Noise is drawn only when asked for.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.signal as ss
from scipy.ndimage import uniform_filter

from ..errors import ConfigError


def absolute_kernels(psf: np.ndarray, energy_outside) -> np.ndarray:
    """(C, h, w) PSFs normalized per channel, and each channel's energy outside the window ->
    kernels in fractions of the light entering the aperture (they sum to 1 - energy_outside)."""
    p = np.asarray(psf, dtype=np.float64)
    s = p.sum(axis=(-2, -1), keepdims=True)
    keep = 1.0 - np.asarray(energy_outside, dtype=np.float64).reshape(-1, 1, 1)
    return p / np.where(s > 0, s, 1) * keep


def two_scale_kernels(core: np.ndarray, core_outside, wide: np.ndarray, wide_outside) -> np.ndarray:
    """Render kernels from two tables of one optic: a wide window (the halo; it may be computed at
    a coarser accuracy) whose central region is replaced by the accurate core window, both in
    fractions of the light entering the aperture (``absolute_kernels``). (C, M, M) core and
    (C, W, W) wide, W >= M, centre pixels at M // 2 and W // 2."""
    c = absolute_kernels(core, core_outside)
    w = absolute_kernels(wide, wide_outside).copy()
    M, W = c.shape[-1], w.shape[-1]
    if W < M or c.shape[0] != w.shape[0]:
        raise ConfigError(f"the wide window ({w.shape}) must hold the core ({c.shape}), channel for channel.")
    o = W // 2 - M // 2
    w[..., o:o + M, o:o + M] = c
    return w


@dataclass(frozen=True, eq=False)
class CoarseHaloKernels:
    """Render kernels at two samplings: the core (C, M, M) at the sensor pitch and the halo
    (C, H, H) at ``factor`` times it (odd, so a halo pixel is centred on the core's centre pixel),
    the halo's light inside the core's window removed (by the share of each halo pixel the window
    covers). Both in fractions of the light entering the aperture. A blur convolves the core at the
    sensor pitch and the halo on the image binned by ``factor`` (its mean per block), each halo
    pixel's light spread over the block it covers and smoothed by a box of one block (linear
    between block centres): the sum is kept; the halo is blurred by about ``factor`` pixels."""
    core: np.ndarray
    halo: np.ndarray
    factor: int

    def energy(self) -> np.ndarray:
        return self.core.sum(axis=(-2, -1)) + self.halo.sum(axis=(-2, -1))

    def fine(self, window_px: int | None = None) -> np.ndarray:
        """The kernels at the sensor pitch (each halo pixel spread over its block), cropped to
        ``window_px`` (default: the halo's whole extent)."""
        f, M, H = self.factor, self.core.shape[-1], self.halo.shape[-1]
        cu = (H // 2) * f + f // 2  # the fine centre pixel of the upsampled halo
        if window_px is None or window_px < M:
            up = np.repeat(np.repeat(self.halo, f, axis=-2), f, axis=-1) / (f * f)
            o = cu - M // 2
            up[..., o:o + M, o:o + M] += self.core
            if window_px is None:
                return up
            lo = cu - window_px // 2
            return up[..., lo:lo + window_px, lo:lo + window_px]
        lo = cu - window_px // 2
        if lo < 0 or lo + window_px > H * f:
            raise ConfigError(f"a {window_px} px crop exceeds the halo's {H * f} px.")
        i0, i1 = lo // f, -(-(lo + window_px) // f)  # only the halo pixels the crop touches are spread
        up = np.repeat(np.repeat(self.halo[..., i0:i1, i0:i1], f, axis=-2), f, axis=-1) / (f * f)
        s = lo - i0 * f
        up = up[..., s:s + window_px, s:s + window_px].copy()
        o = window_px // 2 - M // 2
        up[..., o:o + M, o:o + M] += self.core
        return up


def coarse_halo_kernels(core: np.ndarray, core_outside, halo: np.ndarray, halo_outside, factor: int) -> CoarseHaloKernels:
    """``CoarseHaloKernels`` from two tables of one optic: a core at the sensor pitch and a halo
    table at ``factor`` (odd) times it, each as its normalized PSFs and energy outside."""
    f = int(factor)
    if f < 1 or f % 2 == 0:
        raise ConfigError(f"the halo's sampling factor must be an odd whole number, got {factor!r}.")
    c = absolute_kernels(core, core_outside)
    h = absolute_kernels(halo, halo_outside).copy()
    M, H = c.shape[-1], h.shape[-1]
    if H * f < M or c.shape[0] != h.shape[0]:
        raise ConfigError(f"the halo ({h.shape} at {f}x the pitch) must hold the core ({c.shape}), channel for channel.")
    return CoarseHaloKernels(c, outside_window(h, f, M), f)


def outside_window(halo: np.ndarray, f: int, M: int) -> np.ndarray:
    """The (C, H, H) coarse halo (pixels of f x f) less its light inside the central M x M fine
    window: each halo pixel scaled by the share of it the window does not cover. Halo pixel i
    covers fine offsets (i - H // 2) f - f // 2 ... + f // 2 from the centre; the window covers
    -M // 2 ... M - 1 - M // 2."""
    H = halo.shape[-1]
    off = (np.arange(H) - H // 2) * f
    lo, hi = off - f // 2, off + f // 2
    cov = (np.clip(np.minimum(hi, M - 1 - M // 2) - np.maximum(lo, -(M // 2)) + 1, 0, f)) / f
    return halo * (1.0 - np.outer(cov, cov))


def split_kernels(kernels, near_px: int):
    """Render kernels (an array, or CoarseHaloKernels) split at a near window: (near, far) with
    near the (C, n, n) kernels at the sensor pitch inside ``near_px`` (n = near_px, or the whole
    array when it is smaller) and far the light beyond (CoarseHaloKernels without a core, an array
    zero inside the window, or None when nothing lies beyond); near + far is the light of the
    kernels (the halo's pixels shared by the window's edge split by area)."""
    if isinstance(kernels, CoarseHaloKernels):
        f = kernels.factor
        if near_px < kernels.core.shape[-1]:
            raise ConfigError(f"the near window ({near_px} px) must hold the core ({kernels.core.shape[-1]} px).")
        near = kernels.fine(near_px)
        far = CoarseHaloKernels(np.zeros_like(kernels.core[:, :1, :1]), outside_window(kernels.halo, f, near_px), f)
        return near, far
    k = np.asarray(kernels, dtype=np.float64)
    W = k.shape[-1]
    if W <= near_px:
        return k, None
    o = W // 2 - near_px // 2
    beyond = k.copy()
    beyond[..., o:o + near_px, o:o + near_px] = 0.0
    return k[..., o:o + near_px, o:o + near_px].copy(), beyond


def stack_kernels(parts):
    """One channel's kernels each ((1, h, w) arrays, or CoarseHaloKernels of one channel, all of
    one kind and factor) -> the kernels of every channel."""
    if all(not isinstance(k, CoarseHaloKernels) for k in parts):
        return np.concatenate([np.asarray(k) for k in parts])
    if not all(isinstance(k, CoarseHaloKernels) for k in parts) or len({k.factor for k in parts}) != 1:
        raise ConfigError("every channel's kernels must be of one kind (all with a coarse halo of one factor, or none).")
    return CoarseHaloKernels(np.concatenate([k.core for k in parts]), np.concatenate([k.halo for k in parts]), parts[0].factor)


def mean_kernels(parts):
    """The depth average of several depths' render kernels (as a table's depth-averaged entry)."""
    if all(isinstance(k, CoarseHaloKernels) for k in parts):
        return CoarseHaloKernels(np.mean([k.core for k in parts], axis=0), np.mean([k.halo for k in parts], axis=0),
                                 parts[0].factor)
    return np.mean([np.asarray(k) for k in parts], axis=0)


def select_channels(kernels, index):
    """The kernels of the channels *index* (a list), in that order."""
    if isinstance(kernels, CoarseHaloKernels):
        return CoarseHaloKernels(kernels.core[index], kernels.halo[index], kernels.factor)
    return np.asarray(kernels)[index]


def kernel_energy(kernels) -> np.ndarray:
    """Each channel's kernel sum (the light it renders), for arrays and ``CoarseHaloKernels``."""
    if isinstance(kernels, CoarseHaloKernels):
        return kernels.energy()
    return np.asarray(kernels, dtype=np.float64).sum(axis=(-2, -1))


def _blur_coarse(img: np.ndarray, k: CoarseHaloKernels) -> np.ndarray:
    out = blur(img, k.core, normalize=False)
    f = k.factor
    h, w = img.shape[:2]
    # bin the image in f x f blocks aligned so that block (i, j) holds the fine pixels
    # i f .. i f + f - 1; the image is mirror-extended to whole blocks
    hb, wb = -(-h // f), -(-w // f)
    ext = np.pad(img, ((0, hb * f - h), (0, wb * f - w), (0, 0)), mode="symmetric")
    binned = ext.reshape(hb, f, wb, f, -1).mean(axis=(1, 3))
    halo = blur(binned, k.halo, normalize=False)  # mirror-extended by the halo, 'valid': no wrap
    # each block's light spread over it, then a box of one block: linear between block centres
    # instead of steps (a blur of the halo by f pixels; the sum is kept)
    up = np.repeat(np.repeat(halo, f, axis=0), f, axis=1)
    out += uniform_filter(up, size=(f, f, 1), mode="mirror")[:h, :w]
    return out


def blur(image: np.ndarray, psfs, *, normalize: bool = True) -> np.ndarray:
    """H x W x C image, (C, h, w) PSFs (or one 2D PSF) -> H x W x C blurred image; the kernels as
    given (``normalize=False``: e.g. ``absolute_kernels``, or ``CoarseHaloKernels``) or each
    scaled to sum 1."""
    if isinstance(psfs, CoarseHaloKernels):
        img = np.asarray(image, dtype=np.float64)
        mono = img.ndim == 2
        img = img[..., None] if mono else img
        if normalize:
            e = psfs.energy()[:, None, None]
            psfs = CoarseHaloKernels(psfs.core / e, psfs.halo / e, psfs.factor)
        out = _blur_coarse(img, psfs)
        return out[..., 0] if mono else out
    img = np.asarray(image, dtype=np.float64)
    mono = img.ndim == 2
    if mono:
        img = img[..., None]
    p = np.asarray(psfs, dtype=np.float64)
    if p.ndim == 2:
        p = np.broadcast_to(p, (img.shape[-1],) + p.shape)
    if p.shape[0] != img.shape[-1]:
        raise ConfigError(f"{p.shape[0]} PSFs for {img.shape[-1]} image channels.")
    out = np.empty_like(img)
    for c in range(img.shape[-1]):
        k = p[c] / p[c].sum() if normalize else p[c]
        h, w = k.shape
        # the PSF's centre pixel is (h//2, w//2) for odd and even sizes, as in the solver
        pad = ((h - 1 - h // 2, h // 2), (w - 1 - w // 2, w // 2))
        ext = np.pad(img[..., c], pad, mode="symmetric")
        out[..., c] = ss.fftconvolve(ext, k, mode="valid")
    return out[..., 0] if mono else out


def add_gaussian_noise(image: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    if sigma < 0:
        raise ConfigError(f"noise sigma must be >= 0, got {sigma}.")
    if sigma == 0:
        return np.asarray(image, dtype=np.float64)
    return image + sigma * rng.standard_normal(np.shape(image))


def flat_fielded_capture(image: np.ndarray, kernels: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """A capture rendered with absolute kernels (the light each pixel gets), Gaussian sensor noise
    of ``sigma`` (of full scale), clipped as a sensor clips, then the per-channel gain a flat-field
    calibration applies (1 / each kernel's energy), clipped to [0, 1]: the light the optics loses
    costs signal-to-noise, not brightness."""
    k = kernels if isinstance(kernels, CoarseHaloKernels) else np.asarray(kernels, dtype=np.float64)
    gain = 1.0 / kernel_energy(k)
    raw = np.clip(add_gaussian_noise(blur(image, k, normalize=False), sigma, rng), 0, 1)
    return np.clip(raw * gain, 0, 1)
