"""The PSF engine's 2D model in plain numpy float64: the reference for tests and benchmarks."""

from __future__ import annotations

import math

import numpy as np


def numpy_psf(optic, lam_nm, u_mm, d_mm, N, S, window, os_, pitch_um):
    """One (lambda, u, d) PSF, plain numpy float64, the same model as the engine's 2D path."""
    R = optic.aperture_radius_mm
    ns = N * S
    ds = 2 * R / ns
    xs = (np.arange(ns) + 0.5) * ds - R
    X, Y = np.meshgrid(xs, xs)
    r2 = X * X + Y * Y
    k = 2 * math.pi / (lam_nm * 1e-6)
    ph = optic.phase_rad(X, Y, lam_nm) + k * (np.sqrt(r2 + d_mm**2) - d_mm)
    if math.isfinite(u_mm):
        ph = ph + k * (np.sqrt(r2 + u_mm**2) - u_mm)
    t = (np.exp(1j * ph) * (r2 <= R * R)).reshape(N, S, N, S).mean(axis=(1, 3))
    delta = 2 * R / N
    xi = (np.arange(N) + 0.5) * delta - R
    p = pitch_um * 1e-3
    g, w = np.polynomial.legendre.leggauss(os_)  # the pixel integral by a Gauss-Legendre rule
    xf = (((np.arange(window) - window // 2)[:, None] + 0.5 * g[None, :]) * p).ravel()
    B = np.exp(-2j * np.pi * xi[:, None] * xf[None, :] / (lam_nm * 1e-6 * d_mm))
    F = B.T @ t @ B
    intensity = np.abs(F) ** 2
    E = np.einsum("iajb,a,b->ij", intensity.reshape(window, os_, window, os_), w, w)
    return E / E.sum()
