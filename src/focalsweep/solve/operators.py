"""The linear operators of the solver, shared by the OpenCL engine and the numpy reference:
forward differences D with periodic wrap, their adjoint D^T, and the spectrum of D^T D on the rfft
half grid (the Fourier-domain denominator of every update). tests/test_solve.py checks D^T against
D (a dot test) and the spectrum against the stencil's FFT."""

from __future__ import annotations

import numpy as np


def grad(x):
    """Forward differences with periodic wrap: (..., H, W) -> (..., 2, H, W)."""
    return np.stack([np.roll(x, -1, axis=-1) - x, np.roll(x, -1, axis=-2) - x], axis=-3)


def grad_adjoint(q):
    """D^T q for q of shape (..., 2, H, W)."""
    qx, qy = q[..., 0, :, :], q[..., 1, :, :]
    return (np.roll(qx, 1, axis=-1) - qx) + (np.roll(qy, 1, axis=-2) - qy)


def laplacian_spectrum(shape, dtype=np.float64):
    """|D^_x|^2 + |D^_y|^2 on the rfft half grid of (H, W)."""
    H, W = shape
    ky = 2 - 2 * np.cos(2 * np.pi * np.arange(H) / H)
    kx = 2 - 2 * np.cos(2 * np.pi * np.arange(W // 2 + 1) / W)
    return (ky[:, None] + kx[None, :]).astype(dtype)
