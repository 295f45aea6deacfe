"""An image-free merit of a lens for the optimizer: the expected error of a Wiener reconstruction.

For each channel c and depth d of a PSF table, the capture is b = K_{c,d} * i + n, with i a natural
image (power spectrum S(f) = s0 / (f^2 + f0^2), f in cycles per pixel: the 1/f^2 law of natural
scenes, with a floor f0 below which the mean dominates) and n white noise of variance sigma^2.
The reconstruction filter is the one a user would build, from the depth-averaged kernel K (what
``PSFTable.entry()`` gives, what a sweep aims at): W = conj(K) S / (|K|^2 S + sigma^2). Its expected
per-pixel error at depth d is the Fourier-domain sum (Parseval)

    MSE(c, d) = mean_f ( |W K_d - 1|^2 S(f) + |W|^2 sigma^2 ),

where K_d keeps the light the table holds (it sums to 1 - energy outside the window: light the
window misses is signal lost). The merit is 10 log10(1 / MSE), a PSNR in dB for images in [0, 1]
(``mean`` or ``worst`` over depth, then the mean over channels), so a better lens scores higher on
the scale the Table 1 protocol reports. It costs one FFT per entry (milliseconds), against seconds
for simulated captures and solves; bench/merit.py measures how well its ranking of lenses follows
the simulated-capture PSNR (rank correlation).
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import ConfigError

F0 = 1.0 / 64  # cycles per pixel below which the spectrum stops rising (scenes of ~64 px structure)


def natural_spectrum(shape: tuple[int, int], *, f0: float = F0, variance: float = 0.05) -> np.ndarray:
    """S(f) on the rfft2 grid of *shape*: proportional to 1 / (f^2 + f0^2), scaled so that the image
    has *variance* (about a natural photograph in [0, 1]) — the DC term excluded (the mean is known)."""
    H, W = shape
    fy = np.fft.fftfreq(H)[:, None]
    fx = np.fft.rfftfreq(W)[None, :]
    S = 1.0 / (fx**2 + fy**2 + f0**2)
    S[0, 0] = 0.0
    w = np.ones_like(S)
    w[:, 1:(W + 1) // 2] = 2.0  # rfft: the columns with a mirrored twin count twice
    S *= variance * (H * W) ** 2 / float((w * S).sum())  # per-pixel variance = sum S / (H W)^2 (Parseval)
    return S


def _otf(k: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The OTF of a centred kernel (centre pixel at index w // 2) on a grid of *shape*."""
    H, W = shape
    h, w = k.shape
    pad = np.zeros(shape)
    pad[:h, :w] = k
    pad = np.roll(pad, (-(h // 2), -(w // 2)), axis=(0, 1))
    return np.fft.rfft2(pad)


def wiener_mse(kernels: np.ndarray, *, sigma: float, grid: int = 256, spectrum: np.ndarray | None = None,
               deconvolve_with: np.ndarray | None = None) -> np.ndarray:
    """Expected per-pixel squared error of the Wiener reconstruction, per kernel.

    Parameters
    ----------
    kernels : ndarray
        ``(D, h, w)`` the true kernels (each summing to the share of the light it holds).
    sigma : float
        Noise standard deviation (images in [0, 1]).
    grid : int
        Side of the Fourier grid (the kernels are zero-padded onto it).
    spectrum : ndarray, optional
        S(f) on the rfft2 grid; default :func:`natural_spectrum`.
    deconvolve_with : ndarray, optional
        ``(h, w)`` the kernel the filter is built from; default the mean of *kernels*, normalized.

    Returns
    -------
    ndarray
        ``(D,)`` the expected mean squared error of each.
    """
    k = np.asarray(kernels, dtype=np.float64)
    if k.ndim != 3 or min(k.shape[1:]) < 1 or not np.isfinite(k).all():
        raise ConfigError(f"kernels must be a finite (D, h, w) array, got shape {k.shape}.")
    if not (sigma > 0 and math.isfinite(sigma)):
        raise ConfigError(f"the noise sigma must be > 0, got {sigma}.")
    if grid < max(k.shape[1:]):
        raise ConfigError(f"the Fourier grid ({grid}) must hold the {k.shape[1]} px kernels.")
    shape = (grid, grid)
    S = natural_spectrum(shape) if spectrum is None else spectrum
    base = k.mean(axis=0) if deconvolve_with is None else np.asarray(deconvolve_with, dtype=np.float64)
    base = base / base.sum()
    Kb = _otf(base, shape)
    N = sigma**2 * grid * grid  # white noise power per rfft2 bin (unnormalized transform)
    Wf = np.conj(Kb) * S / (np.abs(Kb) ** 2 * S + N)
    wts = np.ones(S.shape)
    wts[:, 1:(grid + 1) // 2] = 2.0
    out = np.empty(len(k))
    for i, kd in enumerate(k):
        Kd = _otf(kd, shape)
        err = np.abs(Wf * Kd - 1.0) ** 2 * S + np.abs(Wf) ** 2 * N
        out[i] = float((wts * err).sum()) / (grid * grid) ** 2
    return out


def joint_wiener_mse(kernels: np.ndarray, *, sigma: float, rho: float, grid: int = 256) -> np.ndarray:
    """The expected error per channel and depth of a joint (cross-channel) Wiener reconstruction.

    Natural images' colour channels are correlated (rho ~ 0.9 between R, G and B of photographs):
    with the prior S(f) Sigma, Sigma = (1 - rho) I + rho 1 1^T, a channel whose kernel loses its
    detail borrows it from the others — what the paper's cross-channel term does. Per frequency
    the filter is W = P Kb^H (Kb P Kb^H + N I)^-1 (P = S Sigma, Kb the depth-mean kernels,
    diagonal), and the error at depth d is diag((W K_d - I) P (W K_d - I)^H + N W W^H).

    Parameters
    ----------
    kernels : ndarray
        ``(C, D, h, w)`` the true kernels (each summing to the light it holds).
    sigma : float
        Noise standard deviation.
    rho : float
        Correlation between channels, in [0, 1); 0 gives :func:`wiener_mse` per channel.
    grid : int
        Fourier grid side.

    Returns
    -------
    ndarray
        ``(C, D)`` expected mean squared error.
    """
    k = np.asarray(kernels, dtype=np.float64)
    if k.ndim != 4 or not np.isfinite(k).all():
        raise ConfigError(f"kernels must be a finite (C, D, h, w) array, got shape {k.shape}.")
    if not 0 <= rho < 1:
        raise ConfigError(f"the channel correlation rho must be in [0, 1), got {rho}.")
    if not (sigma > 0 and math.isfinite(sigma)):
        raise ConfigError(f"the noise sigma must be > 0, got {sigma}.")
    C, D = k.shape[:2]
    shape = (grid, grid)
    S = natural_spectrum(shape)
    N = sigma**2 * grid * grid
    Sig = (1 - rho) * np.eye(C) + rho * np.ones((C, C))
    P = S[..., None, None] * Sig  # (H, W', C, C)
    base = k.mean(axis=1)
    base = base / base.sum(axis=(-2, -1), keepdims=True)
    Kb = np.stack([_otf(b, shape) for b in base], axis=-1)  # (H, W', C): diagonal
    KP = Kb[..., :, None] * P  # Kb P
    A = KP * np.conj(Kb)[..., None, :] + N * np.eye(C)  # Kb P Kb^H + N I
    Wf = np.linalg.solve(A, KP).conj().swapaxes(-1, -2)  # W = P Kb^H A^-1 (A Hermitian)
    wts = np.ones(S.shape)
    wts[:, 1:(grid + 1) // 2] = 2.0
    out = np.empty((C, D))
    eye = np.eye(C)
    for d in range(D):
        Kd = np.stack([_otf(k[c, d], shape) for c in range(C)], axis=-1)
        E = Wf * Kd[..., None, :] - eye  # W K_d - I
        err = np.einsum("...ij,...jk,...ik->...i", E, P, E.conj()).real + N * (np.abs(Wf) ** 2).sum(axis=-1)
        out[:, d] = (wts[..., None] * err).sum(axis=(0, 1)) / (grid * grid) ** 2
    return out


def lens_merit(table, *, sigma: float = 0.005, over: str = "mean", grid: int = 256, rho: float = 0.0) -> dict:
    """The merit of a lens from its PSF table: the expected Wiener-reconstruction PSNR.

    Parameters
    ----------
    table : PSFTable
        Swept PSFs over the depth range (``psf[channel, depth, y, x]``).
    sigma : float
        Noise standard deviation of the captures (0.005: the paper's 0.5 %).
    over : str
        ``"mean"`` or ``"worst"``: how the depths combine (mean MSE, or the largest).
    grid : int
        Fourier grid side.
    rho : float
        Channel correlation of the image prior: 0, each channel alone (:func:`wiener_mse`); > 0, the
        joint reconstruction that borrows across channels (:func:`joint_wiener_mse`).

    Returns
    -------
    dict
        ``merit_db`` (the score: higher is better), ``per_channel_db``, ``per_depth_db`` (C x D),
        ``depth_spread_db`` (best minus worst depth: the depth invariance).
    """
    if over not in ("mean", "worst"):
        raise ConfigError(f"over must be 'mean' or 'worst', got {over!r}.")
    p = np.asarray(table.psf, dtype=np.float64)
    held = 1.0 - table.energy()  # (C, D): the share of the light each entry holds
    C, D = p.shape[:2]
    k = p / p.sum(axis=(-2, -1), keepdims=True) * held[:, :, None, None]
    g = max(grid, p.shape[-1])
    if rho > 0 and C > 1:
        mse = joint_wiener_mse(k, sigma=sigma, rho=rho, grid=g)
    else:
        S = natural_spectrum((g, g))  # once for every channel
        mse = np.stack([wiener_mse(k[c], sigma=sigma, grid=g, spectrum=S) for c in range(C)])
    per = mse.mean(axis=1) if over == "mean" else mse.max(axis=1)
    db = -10 * np.log10(mse)
    return {"merit_db": float(-10 * np.log10(per.mean())), "per_channel_db": (-10 * np.log10(per)).tolist(),
            "per_depth_db": db.tolist(), "depth_spread_db": float((db.max(axis=1) - db.min(axis=1)).max()),
            "sigma": sigma, "over": over, "rho": rho}
