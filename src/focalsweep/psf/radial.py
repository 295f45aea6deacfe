"""The 1D radial (Hankel) path for rotationally symmetric optics (rings, one Fresnel lens, ideal).

Physics (scalar, exp(+ikz) convention). A point at distance u illuminates the aperture with a
spherical wave; the lens adds its phase; the field reaches the sensor at distance d by Fresnel
propagation with the exact spherical pupil phase:

    U(rho) = 1/(lambda d) * | \\int t(r) exp(i k [sqrt(r^2+u^2) - u + sqrt(r^2+d^2) - d]) J0(2 pi r q) 2 pi r dr |,
    q = rho / (lambda d),   I = |U|^2,   \\int I d^2x = \\int |t|^2 d^2xi  (Parseval).

Discretisation: the aperture is split into annuli of equal width; in each, the complex
transmittance (lens phase and both spherical phases, reduced mod 2 pi in float64) is averaged over
``subsamples`` sub-annuli weighted by area, so an unresolved 16-level profile still contributes
its true mean (the diffraction efficiency) rather than a point sample. Each annulus is then a ring
of constant field, transformed exactly (``annulus_kernel``), on one fixed grid of q for every
(lambda, u, d), so all of them go through a single matrix product; each result is placed at
rho = q lambda d.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.special as sps

from ..threads import cpu_workers, in_blocks, pool


class RadialGrid:
    def __init__(self, radius_mm: float, n_annuli: int, subsamples: int):
        self.R = float(radius_mm)
        self.n = int(n_annuli)
        self.s = int(subsamples)
        edges = self.edges = np.linspace(0.0, self.R, self.n + 1)
        self.area = np.pi * (edges[1:] ** 2 - edges[:-1] ** 2)
        self.r_mid = np.sqrt(0.5 * (edges[1:] ** 2 + edges[:-1] ** 2))  # area centroid radius
        sub = np.linspace(0, 1, 2 * self.s + 1)[1::2]  # sub-annulus midpoints
        r_sub = edges[:-1, None] + (edges[1:] - edges[:-1])[:, None] * sub[None, :]
        self.r_sub = r_sub
        self.w_sub = r_sub / r_sub.sum(axis=1, keepdims=True)  # area weights within an annulus
        self._lens_phase: dict = {}  # (optic, wavelength) -> lens phase at the sub-annuli
        self._kernels: dict = {}  # (len(q), q max) -> annulus_kernel, kept between wavelengths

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


def annulus_kernel(edges: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(annuli, len(q)): the Hankel transform of each annulus [r_a, r_b] of constant field,
    (r_b J1(2 pi r_b q) - r_a J1(2 pi r_a q)) / q (pi (r_b^2 - r_a^2) at q = 0). Exact for the
    piecewise-constant field the annulus averages make, so Parseval holds at every window size
    (point rings at the annuli's centroids, A_i J0(2 pi r_i q), repeat at q = n / R and put up to
    2.5 times too much light near half of that)."""
    q = np.asarray(q, dtype=np.float64)
    K = np.empty((len(edges) - 1, len(q)))

    def columns(a: int, b: int) -> None:  # scipy's j1 runs on one core: column blocks on every core
        qs = np.where(q[a:b] > 0, q[a:b], 1.0)
        E = edges[:, None] * sps.j1(2 * np.pi * edges[:, None] * qs[None, :]) / qs[None, :]
        K[:, a:b] = E[1:] - E[:-1]

    in_blocks(columns, len(q), cpu_workers(), "radial")
    K[:, q == 0] = (np.pi * (edges[1:] ** 2 - edges[:-1] ** 2))[:, None]
    return K


def hankel_profiles(grid: RadialGrid, fields: np.ndarray, q: np.ndarray) -> np.ndarray:
    """|sum_i t_i K_i(q_j)|^2 for every row of *fields* (n, annuli): (n, len(q)), K the exact
    transform of each annulus (``annulus_kernel``)."""
    key = (len(q), float(q[-1]))
    J = grid._kernels.get(key)
    if J is None and grid.n * len(q) > KERNEL_CACHE_MAX:  # a wide window: the kernel in slices, not kept
        out = np.empty((fields.shape[0], len(q)))
        step = max(1, KERNEL_CACHE_MAX // (4 * grid.n))
        for a in range(0, len(q), step):
            U = fields @ annulus_kernel(grid.edges, q[a:a + step])
            out[:, a:a + step] = U.real**2 + U.imag**2
        return out
    if J is None:
        J = grid._kernels[key] = annulus_kernel(grid.edges, q)
    U = fields @ J
    return U.real**2 + U.imag**2


KERNEL_CACHE_MAX = 30_000_000  # kernel entries kept between wavelengths (240 MB)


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
                           nodes: int = 4) -> np.ndarray:
    """The integral of a radial intensity profile I(rho) (a cubic spline through the samples, 0
    beyond the last) over every pixel of a window_px^2 window (centre pixel at window_px // 2).

    Exact up to quadrature: a pixel's integral is the 1D integral of I(rho) rho A(rho), where
    A(rho) is the angle of the circle of radius rho inside the pixel (closed form); the radius
    range of the pixel is split where A has kinks (the distances of its edges and corners), each
    piece into sub-pieces no longer than two of the profile's sample spacings (so a pixel much
    larger than the intensity's finest fringe, a coarse halo's, integrates every fringe), and each
    sub-piece, smooth, takes a Gauss-Legendre rule of ``nodes`` points. One octant is computed; the
    others follow by symmetry.
    """
    from scipy.interpolate import CubicSpline

    a, b, amax, c, (x0, x1, y0, y1), kinks = _octant_pixels(window_px, pitch_um)
    spacing = float(np.max(np.diff(rho_mm)))
    m = max(1, int(math.ceil(float(np.diff(kinks, axis=1).max()) / (2 * spacing))))  # sub-pieces per piece
    g, gw = np.polynomial.legendre.leggauss(int(nodes))
    u = (np.arange(m)[:, None] + 0.5 * (1 + g)[None, :]).ravel() / m  # positions in a piece, (m * nodes,)
    uw = np.tile(gw, m) / (2 * m)
    spline = CubicSpline(rho_mm, intensity, extrapolate=False)
    e = np.empty(len(a))

    def pixels(sl: slice) -> None:
        lo, hi = kinks[sl, :-1, None], kinks[sl, 1:, None]  # (pixels, pieces, 1)
        rho = lo + (hi - lo) * u
        w = (hi - lo) * uw
        vals = np.nan_to_num(spline(rho), nan=0.0)  # nan beyond the profile: no light there
        ang = _arc_in_rect(x0[sl, None, None], x1[sl, None, None], y0[sl, None, None], y1[sl, None, None], rho)
        e[sl] = (w * vals * rho * ang).sum(axis=(1, 2))

    _in_slices(pixels, len(a), max(1, 4_000_000 // (8 * m * int(nodes))))  # bounded memory for a wide halo
    octant = np.zeros((amax + 1, amax + 1))
    octant[a, b] = e
    octant[b, a] = e
    offs = np.abs(np.arange(window_px) - c)
    return octant[np.ix_(offs, offs)]  # energy per pixel


def _in_slices(fn, n: int, step: int) -> None:
    """fn(slice) over [0, n) in slices of *step* pixels, one slice per core at a time (numpy's
    element-wise steps and the spline's evaluation run on one core each; memory stays bounded)."""
    slices = [slice(s0, s0 + step) for s0 in range(0, n, step)]
    workers = min(cpu_workers(), len(slices))
    if workers <= 1:
        for sl in slices:
            fn(sl)
        return
    ex = pool("radial-pixels", workers)
    for f in [ex.submit(fn, sl) for sl in slices]:
        f.result()


def _octant_pixels(window_px: int, pitch_um: float):
    p = pitch_um * 1e-3
    c = window_px // 2
    amax = max(c, window_px - 1 - c)
    a, b = np.nonzero(np.tril(np.ones((amax + 1, amax + 1), dtype=bool)))  # 0 <= b <= a
    x0, x1, y0, y1 = (a - 0.5) * p, (a + 0.5) * p, (b - 0.5) * p, (b + 0.5) * p
    r_lo = np.hypot(np.maximum(x0, 0.0), np.maximum(y0, 0.0))
    r_hi = np.hypot(x1, y1)
    kinks = np.stack([r_lo, np.abs(x0), x1, np.abs(y0), y1, np.hypot(x0, y0), np.hypot(x0, y1), np.hypot(x1, y0), r_hi], 1)
    kinks = np.sort(np.clip(kinks, r_lo[:, None], r_hi[:, None]), axis=1)
    return a, b, amax, c, (x0, x1, y0, y1), kinks


def pixel_integrate_rings(rho_mm: np.ndarray, intensity: np.ndarray, window_px: int, pitch_um: float,
                          rings_per_pixel: int = 12) -> np.ndarray:
    """As ``pixel_integrate_radial`` for pixels much wider than the intensity's finest fringe (a
    coarse halo): the energy of thin rings, exact from the spline's antiderivative whatever the
    fringes inside them, shared among the pixels by the angle each pixel holds at the ring's
    middle radius (rings about pitch / rings_per_pixel wide, split at the angle's kinks). Its
    error does not grow with the fringes per pixel, which the Gauss-Legendre rule must resolve."""
    from scipy.interpolate import CubicSpline

    a, b, amax, c, (x0, x1, y0, y1), kinks = _octant_pixels(window_px, pitch_um)
    E = CubicSpline(rho_mm, 2 * np.pi * intensity * rho_mm).antiderivative()
    r_end = float(rho_mm[-1])
    m = max(1, int(math.ceil(float(np.diff(kinks, axis=1).max()) * rings_per_pixel / (pitch_um * 1e-3))))
    t = 0.5 * (1 - np.cos(np.pi * np.arange(m + 1) / m))  # rings crowd at the kinks, where the angle goes as a square root
    e = np.empty(len(a))

    def pixels(sl: slice) -> None:
        lo, hi = kinks[sl, :-1, None], kinks[sl, 1:, None]
        edges = lo + (hi - lo) * t  # (pixels, pieces, m + 1)
        dE = np.diff(E(np.minimum(edges, r_end)), axis=-1)
        mid = 0.5 * (edges[..., 1:] + edges[..., :-1])
        ang = _arc_in_rect(x0[sl, None, None], x1[sl, None, None], y0[sl, None, None], y1[sl, None, None], mid)
        e[sl] = (dE * ang).sum(axis=(1, 2)) / (2 * np.pi)

    _in_slices(pixels, len(a), max(1, 4_000_000 // (8 * m)))
    octant = np.zeros((amax + 1, amax + 1))
    octant[a, b] = e
    octant[b, a] = e
    offs = np.abs(np.arange(window_px) - c)
    return octant[np.ix_(offs, offs)]
