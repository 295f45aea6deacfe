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


def pixel_integrate_radial(rho_mm: np.ndarray, intensity: np.ndarray, window_px: int, pitch_um: float,
                           oversample: int) -> np.ndarray:
    """Integrate a radial intensity profile over the pixels of a window_px^2 sensor window
    (centre pixel at index window_px // 2), with oversample^2 points per pixel."""
    p = pitch_um * 1e-3
    idx = (np.arange(window_px) - window_px // 2) * p
    off = ((np.arange(oversample) + 0.5) / oversample - 0.5) * p
    xs = (idx[:, None] + off[None, :]).ravel()
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    r = np.hypot(X, Y)
    vals = np.interp(r, rho_mm, intensity, right=0.0)
    vals = vals.reshape(window_px, oversample, window_px, oversample).mean(axis=(1, 3))
    return vals * p * p  # energy per pixel
