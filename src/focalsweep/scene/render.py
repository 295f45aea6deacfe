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

import numpy as np
import scipy.signal as ss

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


def blur(image: np.ndarray, psfs: np.ndarray, *, normalize: bool = True) -> np.ndarray:
    """H x W x C image, (C, h, w) PSFs (or one 2D PSF) -> H x W x C blurred image; the kernels as
    given (``normalize=False``: e.g. ``absolute_kernels``) or each scaled to sum 1."""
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
    k = np.asarray(kernels, dtype=np.float64)
    gain = 1.0 / k.sum(axis=(-2, -1))
    raw = np.clip(add_gaussian_noise(blur(image, k, normalize=False), sigma, rng), 0, 1)
    return np.clip(raw * gain, 0, 1)
