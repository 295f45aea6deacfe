"""The 1D radial (Hankel) path for rotationally symmetric optics (rings, one Fresnel lens, ideal).

Physics (scalar, exp(+ikz) convention). A point at distance u illuminates the aperture with a
spherical wave; the lens adds its phase; the field reaches the sensor at distance d by Fresnel
propagation with the exact spherical pupil phase:

    U(rho) = 1/(lambda d) * | \\int t(r) exp(i k [sqrt(r^2+u^2) - u + sqrt(r^2+d^2) - d]) J0(2 pi r q) 2 pi r dr |,
    q = rho / (lambda d),   I = |U|^2,   \\int I d^2x = \\int |t|^2 d^2xi  (Parseval).

Discretisation: the aperture is split into annuli of equal width; in each, the complex
transmittance (lens phase and both spherical phases, reduced mod 2 pi in float64) is averaged over
``subsamples`` sub-annuli weighted by area, so an unresolved 16-level profile still contributes
its true mean (the diffraction efficiency) rather than a point sample. The J0 kernel is evaluated
on one fixed grid of q for every (lambda, u, d), so all of them go through a single matrix
product; each result is placed at rho = q lambda d.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.special as sps


class RadialGrid:
    def __init__(self, radius_mm: float, n_annuli: int, subsamples: int):
        self.R = float(radius_mm)
        self.n = int(n_annuli)
        self.s = int(subsamples)
        edges = np.linspace(0.0, self.R, self.n + 1)
        self.area = np.pi * (edges[1:] ** 2 - edges[:-1] ** 2)
        self.r_mid = np.sqrt(0.5 * (edges[1:] ** 2 + edges[:-1] ** 2))  # area centroid radius
        sub = np.linspace(0, 1, 2 * self.s + 1)[1::2]  # sub-annulus midpoints
        r_sub = edges[:-1, None] + (edges[1:] - edges[:-1])[:, None] * sub[None, :]
        self.r_sub = r_sub
        self.w_sub = r_sub / r_sub.sum(axis=1, keepdims=True)  # area weights within an annulus
        self._lens_phase: dict = {}  # (optic, wavelength) -> lens phase at the sub-annuli
        self._j0: dict = {}

    def lens_phase(self, optic, wavelength_nm: float) -> np.ndarray:
        """The lens phase at the sub-annuli: the same for every depth and sensor position."""
        key = (id(optic), wavelength_nm)
        lens = self._lens_phase.get(key)
        if lens is None:
            if hasattr(optic, "lens_base"):
                base = self._lens_phase.setdefault(("base", id(optic)), optic.lens_base(self.r_sub, np.zeros_like(self.r_sub)))
                lens = optic.phase_from_base(base, wavelength_nm)
            else:
                lens = optic.phase_rad(self.r_sub, np.zeros_like(self.r_sub), wavelength_nm)
            lens = self._lens_phase[key] = np.asarray(lens, dtype=np.float64)
        return lens

    def transmittance(self, optic, wavelength_nm: float, u_mm: float, d_mm: float) -> np.ndarray:
        """Area-averaged complex pupil field (lens x both spherical phases) per annulus."""
        k = 2 * math.pi / (wavelength_nm * 1e-6)
        r2 = self.r_sub**2
        phase = self.lens_phase(optic, wavelength_nm) + k * (r2 / (np.sqrt(r2 + d_mm * d_mm) + d_mm))
        if math.isfinite(u_mm):
            phase = phase + k * (r2 / (np.sqrt(r2 + u_mm * u_mm) + u_mm))
        phase = np.mod(phase, 2 * math.pi)  # float64 reduction before any float32 use
        return (self.w_sub * np.exp(1j * phase)).sum(axis=1)

    def transmittance_defocus(self, optic, wavelength_nm: float, d_ref_mm: float, psi_res: float) -> np.ndarray:
        """As ``transmittance`` for the shared path: the exact sensor-side sphere at d_ref and the
        residual defocus psi_res = 1/u + 1/d - 1/d_ref as a paraxial chirp."""
        lam = wavelength_nm * 1e-6
        k = 2 * math.pi / lam
        r2 = self.r_sub**2
        phase = (self.lens_phase(optic, wavelength_nm) + k * (r2 / (np.sqrt(r2 + d_ref_mm * d_ref_mm) + d_ref_mm))
                 + math.pi * psi_res * r2 / lam)
        return (self.w_sub * np.exp(1j * np.mod(phase, 2 * math.pi))).sum(axis=1)


def hankel_profiles(grid: RadialGrid, fields: np.ndarray, q: np.ndarray) -> np.ndarray:
    """|sum_i A_i t_i J0(2 pi r_i q_j)|^2 for every row of *fields* (n, annuli): (n, len(q))."""
    key = (len(q), float(q[-1]))
    J = grid._j0.get(key)
    if J is None:
        J = grid._j0[key] = sps.j0(2 * np.pi * grid.r_mid[:, None] * q[None, :]) * grid.area[:, None]
    U = fields @ J
    return U.real**2 + U.imag**2


def _arc_in_quadrant(X: np.ndarray, Y: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """Angle (radians) of the circle of radius rho inside [0, X] x [0, Y], X, Y >= 0."""
    with np.errstate(divide="ignore", invalid="ignore"):
        lo = np.arccos(np.clip(X / rho, 0.0, 1.0))
        hi = np.arcsin(np.clip(Y / rho, 0.0, 1.0))
    return np.maximum(hi - lo, 0.0)


def _arc_in_rect(x0, x1, y0, y1, rho):
    """Angle of the circle of radius rho inside [x0, x1] x [y0, y1] (any signs), by inclusion-
    exclusion over the corners of the signed quadrant function."""

    def F(X, Y):
        return np.sign(X) * np.sign(Y) * _arc_in_quadrant(np.abs(X), np.abs(Y), rho)

    return F(x1, y1) - F(x0, y1) - F(x1, y0) + F(x0, y0)


def pixel_integrate_radial(rho_mm: np.ndarray, intensity: np.ndarray, window_px: int, pitch_um: float,
                           nodes: int = 6) -> np.ndarray:
    """The integral of a radial intensity profile I(rho) (a cubic spline through the samples, 0
    beyond the last) over every pixel of a window_px^2 window (centre pixel at window_px // 2).

    Exact up to quadrature: a pixel's integral is the 1D integral of I(rho) rho A(rho), where
    A(rho) is the angle of the circle of radius rho inside the pixel (closed form); the radius
    range of the pixel is split where A has kinks (the distances of its edges and corners), and
    each piece, smooth, takes a Gauss-Legendre rule of ``nodes`` points. One octant is computed;
    the others follow by symmetry.
    """
    from scipy.interpolate import CubicSpline

    p = pitch_um * 1e-3
    c = window_px // 2
    amax = max(c, window_px - 1 - c)
    a, b = np.nonzero(np.tril(np.ones((amax + 1, amax + 1), dtype=bool)))  # 0 <= b <= a
    x0, x1, y0, y1 = (a - 0.5) * p, (a + 0.5) * p, (b - 0.5) * p, (b + 0.5) * p
    r_lo = np.hypot(np.maximum(x0, 0.0), np.maximum(y0, 0.0))
    r_hi = np.hypot(x1, y1)
    kinks = np.stack([r_lo, np.abs(x0), x1, np.abs(y0), y1, np.hypot(x0, y0), np.hypot(x0, y1), np.hypot(x1, y0), r_hi], 1)
    kinks = np.sort(np.clip(kinks, r_lo[:, None], r_hi[:, None]), axis=1)
    g, gw = np.polynomial.legendre.leggauss(int(nodes))
    lo, hi = kinks[:, :-1, None], kinks[:, 1:, None]  # (pixels, pieces, 1)
    rho = 0.5 * (lo + hi) + 0.5 * (hi - lo) * g
    w = 0.5 * (hi - lo) * gw
    spline = CubicSpline(rho_mm, intensity, extrapolate=False)
    vals = np.nan_to_num(spline(rho), nan=0.0)  # nan beyond the profile: no light there
    ang = _arc_in_rect(x0[:, None, None], x1[:, None, None], y0[:, None, None], y1[:, None, None], rho)
    e = (w * vals * rho * ang).sum(axis=(1, 2))
    octant = np.zeros((amax + 1, amax + 1))
    octant[a, b] = e
    octant[b, a] = e
    offs = np.abs(np.arange(window_px) - c)
    return octant[np.ix_(offs, offs)]  # energy per pixel
