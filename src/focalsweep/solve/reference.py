"""numpy reference of the ADMM updates in kernels/solver.cl (float64 or float32).

The same algorithm, line for line, in plain numpy + scipy.fft: the tests compare every kernel
and whole solves against it, and bench/solve.py times it as the baseline.
"""

from __future__ import annotations

import numpy as np
import scipy.fft as sfft

from .operators import grad, grad_adjoint, laplacian_spectrum


def shrink(t, kappa, iso=True):
    """Shrinkage of a (..., 2, H, W) field: isotropic (vector) or anisotropic (per component)."""
    if iso:
        mag = np.sqrt(t[..., 0:1, :, :] ** 2 + t[..., 1:2, :, :] ** 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(mag > kappa, 1 - kappa / np.where(mag > 0, mag, 1), 0)
        return s * t
    return np.sign(t) * np.maximum(np.abs(t) - kappa, 0)


def shrink_step(img, ref, u, v, refs, kb, kg, iso=True):
    """Reference of admm_shrink: returns (u, v, q) updated."""
    C = img.shape[0]
    g = grad(img)
    t = g + u
    z = shrink(t, kb, iso)
    u = t - z
    q = z - u
    v = v.copy()
    for c in range(C):
        for m in range(refs.shape[1]):
            r = refs[c, m]
            if r < 0:
                continue
            rg = grad(ref[r])
            s = g[c] - rg + v[c, m]
            w = shrink(s, kg, iso)
            v[c, m] = s - w
            q[c] += w + rg - v[c, m]
    return u, v, q


def data_step(kx, dv, wb, wm, rho_v):
    """Reference of the unknown-boundary data update fused into admm_shrink.

    v = argmin alpha/2 ||M v - b||^2 + rho_v/2 ||v - (K x + d_v)||^2 (pointwise), then the dual.
    wb = alpha * M * b, wm = alpha * M. Returns (d_v, s = v - d_v)."""
    t = kx + dv
    v = (wb + rho_v * t) / (wm + rho_v)
    dv = t - v
    return dv, v - dv


def admm(b, otf, refs, *, alpha, beta, gamma, rho, iterations, ref_images=None, refresh=False,
         init=None, iso=True, dtype=np.float64, workers=None, mask=None, rho_v=None, observed=None):
    """Full reference solve on the padded grid. b: (C, H, W) padded data; otf: (C, H, W//2+1).

    ``mask=None``: the periodic model on mirror-padded data (data term everywhere).
    ``mask`` (H, W) of 0/1: unknown boundaries (Almeida & Figueiredo 2013): the data term only
    where observed (``observed`` (C, H, W) holds b there, zeros elsewhere), a slack v = K x.
    """
    b = np.asarray(b, dtype=dtype)
    C, H, W = b.shape
    cdt = np.complex128 if dtype == np.float64 else np.complex64
    refs = np.asarray(refs, dtype=np.int64).reshape(C, -1)
    M = refs.shape[1]
    mc = (refs >= 0).sum(axis=1)
    otf = np.asarray(otf, dtype=cdt)
    lap = laplacian_spectrum((H, W), dtype)
    img = (b if init is None else np.asarray(init, dtype=dtype)).copy()
    unknown = mask is not None
    if unknown:
        rho_v = alpha / 30 if rho_v is None else rho_v
        den = (rho_v * np.abs(otf) ** 2 + rho * (1 + mc[:, None, None]) * lap[None]).astype(dtype)
        wm = (alpha * np.asarray(mask, dtype=np.float64)).astype(dtype)
        wb = (alpha * np.asarray(observed, dtype=np.float64) * mask).astype(dtype)
        kx = sfft.irfft2(otf * sfft.rfft2(img, workers=workers), s=(H, W), workers=workers).astype(dtype)
        dv = np.zeros_like(img)
    else:
        ktb = (alpha * np.conj(otf) * sfft.rfft2(b, workers=workers)).astype(cdt)
        den = (alpha * np.abs(otf) ** 2 + rho * (1 + mc[:, None, None]) * lap[None]).astype(dtype)
    ref = img if refresh else (np.zeros_like(img) if ref_images is None else np.asarray(ref_images, dtype=dtype))
    u = np.zeros((C, 2, H, W), dtype)
    v = np.zeros((C, max(M, 1), 2, H, W), dtype)
    for _ in range(iterations):
        u, v, q = shrink_step(img, img if refresh else ref, u, v, refs, beta / rho, gamma / rho, iso)
        r = grad_adjoint(q)
        if unknown:
            dv, s = data_step(kx, dv, wb, wm, rho_v)
            X = (rho_v * np.conj(otf) * sfft.rfft2(s, workers=workers) + rho * sfft.rfft2(r, workers=workers)) / den
            kx = sfft.irfft2(otf * X, s=(H, W), workers=workers).astype(dtype)
        else:
            X = (ktb + rho * sfft.rfft2(r, workers=workers)) / den
        img = sfft.irfft2(X, s=(H, W), workers=workers).astype(dtype)
    return img


def solve(pp, params, *, reference: str = "all", iterations=(50, 50), dtype=np.float64, workers=None, crop: bool = True):
    """Eq. 4 then Eq. 5 in numpy on a prepared problem (solve.boundary.prepare), the same schedule
    as solve.api.deconvolve: channels first, cropped to the input size unless ``crop=False``."""
    from .params import reference_table

    C = pp.b.shape[0]
    kw = dict(mask=pp.mask, observed=pp.observed, rho_v=params.rho_v) if pp.mask is not None else {}
    cross = C > 1 and reference != "none" and iterations[1] > 0
    f = params.reference_sharpness if cross else 1.0
    r4 = admm(pp.b, pp.otf, np.full((C, 1), -1), alpha=params.mu * f, beta=1.0, gamma=0.0, rho=params.rho_tv * f,
              iterations=iterations[0], dtype=dtype, workers=workers, **kw)
    out = r4
    if cross:
        refs, refresh = reference_table(C, reference)
        out = admm(pp.b, pp.otf, refs, alpha=params.alpha, beta=params.beta, gamma=params.gamma, rho=params.rho,
                   iterations=iterations[1], ref_images=r4, init=r4, refresh=refresh, dtype=dtype, workers=workers, **kw)
    return pp.plan.crop(out) if crop else out
