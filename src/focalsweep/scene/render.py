"""Rendering captures: b_c = K_c i_c + n (Eq. 2), only the stages a capture needs.

The scene is blurred as a linear (not circular) convolution: it is mirror-extended by the PSF
half-size and the 'valid' part is kept, so the capture has the scene's size and, like a real
one, is not periodic. Noise is drawn only when asked for.
"""

from __future__ import annotations

import numpy as np
import scipy.signal as ss

from ..errors import ConfigError


def blur(image: np.ndarray, psfs: np.ndarray) -> np.ndarray:
    """H x W x C image, (C, h, w) PSFs (or one 2D PSF) -> H x W x C blurred image."""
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
        k = p[c] / p[c].sum()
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
