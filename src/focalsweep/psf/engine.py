"""Swept, pixel-integrated PSFs (Eq. 3 of the paper): a thin engine that walks a grid of nodes.

For one colour channel c and one object distance u:

    P_c(x) = sum_lambda w_lambda sum_d w_d  pixel_integral( |U(x; u, d, lambda)|^2 )

with wavelength samples and weights from the channel's spectrum (psf/spectrum.py) and the sweep
integral over sensor positions d (psf/quadrature.py: one node per pair, or nodes shared by every
pair of equal psi = 1/u + 1/d). U is the scalar Fresnel field with exact spherical pupil phases.
The transverse mapping is paraxial (the Fresnel kernel): a ray through the aperture at r lands at
d r (1/sqrt(r^2+f^2) - 1/sqrt(r^2+d^2)) instead of the geometric r (d/f - 1); measured bound: an
f/6.25 ideal lens 1.25 mm behind focus blurs 1.7 % (mean radius) / 1.8 % (90 % energy radius)
less than the geometric disk (tests/test_psf.py::test_defocused_blur_against_the_geometric_disk).
The foci of a multi-focal lens interfere: the fields of all zones are summed before the intensity
is taken, and the multi-order behaviour of the quantized profile comes out of the propagation.

Two paths, chosen per optic, each one loop over (wavelength, node):

``radial``
    rotationally symmetric optics (rings, one Fresnel lens, the ideal lens): a 1D Hankel
    transform on one fixed frequency grid (psf/radial.py), all nodes of a wavelength in one matrix
    product; per-pair nodes use the exact spheres of u and d, shared ones the sphere at d_ref and
    the residual defocus as a paraxial chirp.
``2d``
    everything else (the novem-focal sectors): the pupil of each wavelength (psf/propagate.py,
    ``Pupils``) times the node's residual chirp, onto the window by a matrix DFT or a zero-padded
    FFT (chosen per wavelength by cost on shared grids; the matrix DFT per pair unless
    ``transform="fft"``), binned into pixels with the magnification d_dft / d into every channel.

Folding (``fold_spectrum``, the default, on the shared grid): each channel is propagated at a few
bin wavelengths and its fine spectrum is read through them at the equivalent psi (a diffractive
lens's wavelength is a defocus; psf/quadrature.py), each read at its own scale lambda d.

Sharing (``share=True``, the default, for a sweep) propagates each (wavelength, psi node) once for
all depths and channels that use it; its error against one exact propagation per pair (the
paraxial residual chirp instead of the exact spheres; the interpolated magnification, at most
0.5 % for the paper's sweep) is measured in bench/psf.py and tests/test_psf.py. A static sensor (one
position) is computed per pair, exactly.

The output window is ``window_px`` square at the sensor pitch, centred (centre pixel at index
window_px // 2, the solver's convention), normalized to sum 1. Each pixel is the intensity
integrated over its area: exactly in radius on the radial path (radial.pixel_integrate_radial),
by a Gauss-Legendre rule whose node count meets the settings' tolerance on the 2D path
(psf/sampling.py has the error model). The energy is accounted for as fractions of the light
entering the aperture: ``energy_outside`` misses the window, and ``energy_lost``, part of it,
reaches no window at all (Parseval on the sampled, area-averaged pupil: far diffraction orders
and what the averaging removes); the window's sum plus energy_outside is 1. A table of a
diffractive lens records instead, as its energy_lost, the light that misses the sensor by the
order model (TableBuilder.missed_sensor): a physical figure, where the propagation's depends on
the preset's sampling.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ConfigError
from ..sensor_range import SensorRange
from .optic import as_optic
from .quadrature import Quadrature, per_pair_grid, shared_grid
from .radial import RadialGrid, hankel_profiles, pixel_integrate_radial, pixel_integrate_rings
from .settings import PSFSettings
from .spectrum import ChannelSpectrum

log = logging.getLogger("focalsweep.psf")

# a sweep's entries share propagations only where that saves more than a fifth of them (else the
# per-pair grid: as fast, and exact in the sensor positions)
SHARE_PAYS = 0.8


@dataclass
class PSFEntry:
    psf: np.ndarray  # (M, M), sums to 1
    energy_outside: float  # fraction of the light entering the aperture that misses the window
    seconds: float
    method: str
    energy_lost: float = 0.0  # the part of energy_outside no window holds (far orders, sub-sample averaging)


@dataclass(frozen=True)
class _PixelGrid:
    """The 2D walk's sampling: pupil samples ``xi`` (mm) at spacing ``delta``, the window of
    ``window_px`` pixels of ``pitch_mm`` padded by ``pad`` pixels, and the gridded DFT's bounds."""

    xi: np.ndarray
    delta: float
    pad: int
    pitch_mm: float
    window_px: int
    lamd_min: float
    grid_tol: float


@dataclass
class PixelTransforms:
    """The 2D walk's transforms for one count of nodes per pixel side: the DFT onto them (a
    MatrixDFT or GriddedDFT), the Accumulator binning them into the table, and the PaddedFFT,
    made when a wavelength first chooses it."""

    dft: Any
    acc: Any
    fft: Any = None


class PSFEngine:
    """Computes PSF entries for one optic; keeps the pupils of the per-pair 2D path across entries."""

    def __init__(self, optic, *, settings: PSFSettings | None = None, device=None):
        self.optic = as_optic(optic)
        self.settings = settings or PSFSettings()
        method = self.settings.method
        if method == "auto":
            method = "radial" if self.optic.rotationally_symmetric else "2d"
        if method == "radial" and not self.optic.rotationally_symmetric:
            raise ConfigError(f"{self.optic.name} is not rotationally symmetric: the radial path does not apply; use method='2d'.")
        if method not in ("radial", "2d"):
            raise ConfigError(f"method must be auto, radial or 2d, got {method!r}.")
        self.method = method
        self._device = device
        self._pupils: Any = None  # pupil.Pupils, on first 2D use
        self._pupil_cache: dict = {}  # (wavelength, d_ref) -> device pupil, per-pair entries only
        self._gemm: Any = None  # transforms.Gemm, on first use
        self._radial_grid: RadialGrid | None = None
        self.transforms_used: dict[float, str] = {}  # wavelength -> transform of the last 2D walk
        self.gridded: dict[int, int] = {}  # pixel nodes -> coarse samples per side, where the last 2D walk gridded
        self.notes: list[str] = []  # sampling warnings so far

    # -- public -----------------------------------------------------------------------------------
    def shares(self, sensor_range_mm) -> bool:
        """Whether entries over this sweep go through the shared psi grid."""
        return bool(self.settings.share) and not SensorRange.of(sensor_range_mm).static \
            and (self.settings.sweep_samples or 2) > 1

    def entry(self, spectrum: ChannelSpectrum, depth_m: float, sensor_range_mm, *, pitch_um: float, window_px: int) -> PSFEntry:
        """One (channel, depth) entry: through the shared grid where it applies, else per pair."""
        t0 = time.perf_counter()
        if self.shares(sensor_range_mm):
            psf, outside, st = self.entries([spectrum], [depth_m], sensor_range_mm, pitch_um=pitch_um, window_px=window_px)
            lost = st["energy_lost"]
        else:
            self.check([spectrum], [depth_m], sensor_range_mm, pitch_um, window_px)
            q = per_pair_grid([spectrum], [depth_m], sensor_range_mm, self.settings, self.optic.aperture_radius_mm)
            psf, outside, lost = self._walk(q, pitch_um, window_px)
        return PSFEntry(psf[0, 0], float(outside[0, 0]), time.perf_counter() - t0, self.method, float(lost[0, 0]))

    def entries(self, spectra, depths_m, sensor_range_mm, *, pitch_um: float, window_px: int, progress=None,
                resume=None, checkpoint=None):
        """Every (channel, depth) entry at once, each (wavelength, psi node) propagated once.

        Returns (psf (C, D, M, M) normalized per entry, energy outside (C, D), stats, with
        ``energy_lost`` (C, D): the part of the energy outside that no window holds). ``progress``
        gets (done, total, info) per propagation; ``checkpoint(l, acc)`` is called after each
        wavelength with the accumulated state, which ``resume=(l, acc)`` continues from.
        """
        q = self.batch_quadrature(spectra, depths_m, sensor_range_mm, pitch_um, window_px)
        psf, outside, lost = self._walk(q, pitch_um, window_px, progress, resume, checkpoint)
        if self.settings.fold_efficiency and q.stats.get("folded") and hasattr(self.optic, "design"):
            psf, outside = self._fold_efficiencies(spectra, depths_m, sensor_range_mm, pitch_um, window_px, psf, outside)
        return psf, outside, {**q.stats, "energy_lost": lost}

    def _fold_efficiencies(self, spectra, depths_m, sensor_range_mm, pitch_um, window_px, psf, outside):
        """Folded entries with each order's efficiency at its own wavelength (psf/spectral.py)."""
        from .quadrature import wavelength_weights
        from .spectral import broad_spectrum, fold_correction

        bins = wavelength_weights(spectra)[0]
        psf, outside = psf.copy(), np.array(outside, dtype=np.float64)
        for c, sp in enumerate(spectra):
            if not broad_spectrum(sp):
                continue
            for k, d in enumerate(depths_m):
                a = psf[c, k] * (1.0 - outside[c, k]) * fold_correction(
                    self.optic.design, sp, bins, float(d), sensor_range_mm, pitch_um=pitch_um, window_px=window_px)
                outside[c, k] = 1.0 - a.sum()
                psf[c, k] = a / a.sum()
        return psf, outside

    def batch_quadrature(self, spectra, depths_m, sensor_range_mm, pitch_um: float, window_px: int):
        r"""The nodes :meth:`entries` walks (the shared grid, or one per pair where sharing saves
        little); ``q.stats`` says which. Its wavelengths are independent: :meth:`partial` walks a
        range of them, and the sum of every range's partials, :meth:`finish`\ ed, is the table."""
        if not self.shares(sensor_range_mm):
            raise ConfigError("shared propagation needs a sweep (start < end) and share=True.")
        self.check(spectra, depths_m, sensor_range_mm, pitch_um, window_px)
        q = shared_grid(spectra, depths_m, sensor_range_mm, self.settings, self.optic)
        st = q.stats
        if self.settings.share != "always" and not st["folded"] and st["propagations"] > SHARE_PAYS * st["pairs_unshared"]:
            # sharing would save under a fifth of the propagations (one depth, few channels): one exact
            # propagation per pair costs about as much and has none of the shared grid's error
            log.info("PSF batch: the shared grid needs %d propagations for %d pairs: computed per pair instead",
                     st["propagations"], st["pairs_unshared"])
            q = per_pair_grid(spectra, depths_m, sensor_range_mm, self.settings, self.optic.aperture_radius_mm)
            q = dataclasses.replace(q, stats={**q.stats, "shared_declined": True})
        st = q.stats
        log.info("PSF batch: %d channels x %d depths, %d propagations over %d wavelengths (spectrum %s; "
                 "%d per pair with the spectrum as lines)", q.channels, q.depths, st["propagations"], st["wavelengths"],
                 "folded" if st["folded"] else "as lines", st["pairs_unshared"])
        return q

    def partial(self, q, pitch_um: float, window_px: int, start: int, stop: int, progress=None):
        """(energy (C, D, M, M), representable energy (C, D), total) of wavelengths start..stop-1 of
        *q* alone: summed over every range, in order, and passed to :meth:`finish`, the table."""
        walk = self._walk_radial if self.method == "radial" else self._walk_2d
        return walk(q, pitch_um, window_px, progress, None, None, start=start, stop=stop)

    def finish(self, energy, representable, total):
        """(psf normalized per entry, energy outside the window, energy no window holds)."""
        sums = energy.sum(axis=(-2, -1))
        if not np.all(sums > 0):
            raise ConfigError("no energy reached the sensor window; check the sweep and depths.")
        outside = np.maximum(0.0, 1.0 - sums / total)
        lost = np.clip(1.0 - representable / total, 0.0, outside)
        return energy / sums[..., None, None], outside, lost

    def check(self, spectra, depths_m, sensor_range_mm, pitch_um: float, window_px: int) -> list[str]:
        """The sampling checks of psf/sampling.py for these entries (every channel): raises
        ConfigError naming the setting to change; warnings are logged once and kept in ``notes``."""
        from .sampling import check_sampling

        new = check_sampling(self.optic, self.settings, spectra, depths_m, sensor_range_mm, window_px, pitch_um, self.method)
        for n in new:
            if n not in self.notes:
                log.warning("PSF sampling: %s", n, extra={"note": "sampling"})
                self.notes.append(n)
        return new

    def nodes_per_pixel(self, q: Quadrature, pitch_um: float, li: int | None = None) -> int:
        """Gauss-Legendre nodes per pixel side: the setting, or the fewest meeting the tolerance for
        the reads of wavelength ``li`` (the intensity's band narrows as lambda d grows), by default
        for every read."""
        from .sampling import pixel_nodes

        reads = q.all_reads() if li is None else [r for node in q.nodes[li] for r in node.reads]
        scale = min(r.scale_mm2 for r in reads)
        # pixel_nodes reads lambda and d only as their product: lambda d in mm^2 as "nm" at d = 1 mm
        return pixel_nodes(self.settings, self.optic.aperture_radius_mm, scale * 1e6, 1.0, pitch_um)

    def pupil(self, wavelength_nm: float, d_ref: float):
        """Device array (N, N) of the area-averaged 2D pupil field, kept for later entries."""
        key = (wavelength_nm, d_ref)
        if key not in self._pupil_cache:
            self._pupil_cache[key] = self._pupil_source().pupil(wavelength_nm, d_ref)
        return self._pupil_cache[key]

    # -- the walk ---------------------------------------------------------------------------------
    def _walk(self, q: Quadrature, pitch_um, window_px, progress=None, resume=None, checkpoint=None):
        """(psf normalized per entry, energy outside the window, energy no window holds), the last two
        as fractions of the light entering the aperture (unit-amplitude illumination)."""
        walk = self._walk_radial if self.method == "radial" else self._walk_2d
        return self.finish(*walk(q, pitch_um, window_px, progress, resume, checkpoint))

    def _walk_radial(self, q: Quadrature, pitch_um, window_px, progress, resume, checkpoint, start=0, stop=None):
        from scipy.interpolate import CubicSpline

        s = self.settings
        if self._radial_grid is None:
            self._radial_grid = RadialGrid(self.optic.aperture_radius_mm, s.radial_annuli, 2 * s.subsamples)
        g = self._radial_grid
        p = pitch_um * 1e-3
        rho_max = (window_px / 2 + 1) * p * math.sqrt(2)
        scale_min = min(r.scale_mm2 for r in q.all_reads())  # the smallest lambda d read
        # the profile at a third of the intensity's Nyquist spacing (at most p / 12), read by a cubic
        # spline; each pixel then integrated exactly in radius (radial.pixel_integrate_radial)
        nyquist = scale_min / (4 * self.optic.aperture_radius_mm)
        n_rho = int(math.ceil(rho_max / min(p / 12, nyquist / 3))) + 2
        qgrid = np.linspace(0.0, rho_max / scale_min, n_rho)
        rho = np.linspace(0.0, rho_max, n_rho)
        l0, acc = resume if resume is not None else (start, np.zeros((q.channels, q.depths, n_rho + 1)))
        prof_acc, rep = acc[..., :n_rho], acc[..., n_rho]  # the last column: the representable energy
        total, done = q.n_nodes, sum(len(n) for n in q.nodes[:l0])
        for li in range(l0, len(q.wavelengths_nm) if stop is None else stop):
            lam_nm, nodes = q.wavelengths_nm[li], q.nodes[li]
            fields = np.array([g.transmittance(self.optic, lam_nm, n.u_mm, n.d_dft_mm) if n.u_mm is not None
                               else g.transmittance_defocus(self.optic, lam_nm, q.d_ref_mm, n.psi - 1.0 / q.d_ref_mm)
                               for n in nodes])
            prof = hankel_profiles(g, fields, qgrid)
            kept = (np.abs(fields) ** 2) @ g.area  # Parseval: the energy each node's pupil sends anywhere
            for row, node in enumerate(nodes):
                # a cubic spline between the q samples (linear interpolation put 0.5 % too much light
                # into an Airy core read between them)
                spline = CubicSpline(qgrid, prof[row], extrapolate=False)
                for r in node.reads:
                    rep[:, r.k] += r.w * kept[row]
                    # I(rho) = |U~(rho / (lambda d))|^2 / (lambda d)^2
                    v = np.nan_to_num(spline(rho / r.scale_mm2), nan=0.0)
                    prof_acc[:, r.k] += r.wi[:, None] * v[None, :]
            done += len(nodes)
            if progress:
                progress(done, total, {"lambda_nm": lam_nm, "source": "computed"})
            if checkpoint:
                checkpoint(li + 1, acc)
        # pixels holding more than 3 of the finest fringes (a coarse halo): thin rings of exact energy
        integrate = pixel_integrate_rings if p > 6 * nyquist else pixel_integrate_radial
        energy = np.array([[integrate(rho, prof_acc[c, k], window_px, pitch_um)
                            for k in range(q.depths)] for c in range(q.channels)])
        return energy, rep.copy(), float(np.pi * self.optic.aperture_radius_mm**2)  # unit-amplitude illumination

    def _walk_2d(self, q: Quadrature, pitch_um, window_px, progress, resume, checkpoint, start=0, stop=None):
        import pyopencl.array as cla

        from .propagate import FFT_PATH_ERROR, device_rates

        dev = self._dev()
        s = self.settings
        R = self.optic.aperture_radius_mm
        N, M = s.pupil_n, window_px
        delta = 2 * R / N
        xi = (np.arange(N) + 0.5) * delta - R
        # the field at the Gauss-Legendre nodes of every pixel, the window padded by the largest
        # magnification shift (plus one pixel for the interpolation between nodes)
        dev_m = max(abs(lam * 1e-6 * node.d_dft_mm / r.scale_mm2 - 1.0)
                    for lam, nodes in zip(q.wavelengths_nm, q.nodes) for node in nodes for r in node.reads)
        pad = int(math.ceil(dev_m * (M / 2 + 1))) + 1
        # the walk's state: the table (C, D, M, M) and, in one more column, the representable energy;
        # uploaded rather than cla.zeros (a fill): Oclgrind's uninitialized-value check does not
        # count clEnqueueFillBuffer as initialization
        C, D = q.channels, q.depths
        l0, state = (resume[0], resume[1]) if resume is not None else (start, np.zeros((C, D, M * M + 1)))
        out = cla.to_device(dev.queue, np.ascontiguousarray(state[..., :-1].reshape(C, D, M, M), dtype=dev.real_dtype))
        rep = state[..., -1].copy()
        lamd_min = min(lam * 1e-6 * node.d_dft_mm for lam, nodes in zip(q.wavelengths_nm, q.nodes) for node in nodes)
        grid = _PixelGrid(xi=xi, delta=delta, pad=pad, pitch_mm=pitch_um * 1e-3, window_px=M, lamd_min=lamd_min,
                          grid_tol=min(s.tolerance / 30, 1e-5))  # the gridding's share of the error: small against the rest
        per_count: dict[int, PixelTransforms] = {}  # pixel nodes -> the transforms onto them
        total, done = q.n_nodes, sum(len(n) for n in q.nodes[:l0])
        self.transforms_used = {}
        self.gridded = {}
        # the device's product and FFT rates, where the transform is chosen by cost (below the FFT
        # path's error only the matrix DFT qualifies: nothing to weigh)
        rates = device_rates(dev, self._gemm_provider()) if q.shared and s.transform == "auto" \
            and s.tolerance >= FFT_PATH_ERROR else None
        for li in range(l0, len(q.wavelengths_nm) if stop is None else stop):
            n = self.nodes_per_pixel(q, pitch_um, li)  # fewer nodes at longer wavelengths
            if n not in per_count:
                per_count[n] = self._pixel_transforms(dev, grid, n, out, D)
            done = self._walk_wavelength(dev, q, li, per_count[n], grid, pitch_um, n, rates, rep, progress, done, total)
            if checkpoint:
                checkpoint(li + 1, np.concatenate([out.get().reshape(C, D, M * M), rep[..., None]], axis=-1))
        return out.get().astype(np.float64), rep, float(np.pi * R * R)

    def _pixel_transforms(self, dev, grid: _PixelGrid, n: int, out, depths: int) -> PixelTransforms:
        """The DFT onto *n* nodes per pixel side (gridded where that is cheaper within its share of
        the error, else the matrix DFT) and the accumulator binning them into *out*."""
        from .propagate import Accumulator, pixel_rule
        from .transforms import GriddedDFT, MatrixDFT

        N, M, p = len(grid.xi), grid.window_px, grid.pitch_mm
        g, _ = pixel_rule(n)
        jpx = np.arange(M + 2 * grid.pad) - grid.pad - M // 2  # the pixels, in pixels from the centre
        xf = ((jpx[:, None] + 0.5 * g[None, :]) * p).ravel()
        dft: Any
        if self.settings.grid and GriddedDFT.worth_it(N, len(xf), grid.lamd_min, float(np.abs(xf).max()), grid.delta,
                                                      grid.grid_tol):
            dft = GriddedDFT(dev, grid.xi, xf, grid.pad, self._gemm_provider(), grid.lamd_min, grid.grid_tol,
                             pixel_grid=(jpx, g, p))
            self.gridded[n] = dft.Mc
            log.info("2D transforms: the pupil gridded from %d to %d samples per side (ES kernel of %d), then "
                     "the DFT onto %d nodes (%s)", N, dft.Mc, dft.w, len(xf),
                     f"{dft.pixel_dft.K}-point FFTs over the pixel grid" if dft.pixel_dft else "matrix products")
        else:
            dft = MatrixDFT(dev, grid.xi, xf, grid.pad, self._gemm_provider())
        return PixelTransforms(dft=dft, acc=Accumulator(dev, out, M, n, depths))

    def _walk_wavelength(self, dev, q: Quadrature, li: int, tf: PixelTransforms, grid: _PixelGrid, pitch_um, n: int,
                         rates, rep, progress, done: int, total: int) -> int:
        """One wavelength's pupil through every node (the matrix DFT or the padded FFT, chosen by
        cost on a shared batch), each read accumulated into the table; the nodes done after it."""
        from ..runtime.device import mapped
        from .propagate import chirp, choose_transform
        from .transforms import PaddedFFT

        s, R, M = self.settings, self.optic.aperture_radius_mm, grid.window_px
        lam_nm, nodes, reads = q.wavelengths_nm[li], q.nodes[li], q.reads(li)
        lam, delta = lam_nm * 1e-6, grid.delta
        if q.shared:  # used once per batch: not kept (a broadband table has 31 of them)
            t = self._pupil_source().pupil(lam_nm, q.d_ref_mm)
            how, est = choose_transform(s, R, lam_nm, q.d_ref_mm, pitch_um, M, n, rates)
            log.debug("%.1f nm: %s (estimated mft %.1f ms, fft %.1f ms)", lam_nm, how, est["mft"] * 1e3, est["fft"] * 1e3)
        else:
            t = self.pupil(lam_nm, q.d_ref_mm)
            how = "fft" if s.transform == "fft" else "mft"
        self.transforms_used[lam_nm] = how
        with mapped(dev, t, write=False) as th:  # Parseval: what this pupil sends anywhere
            kept = float(np.vdot(th, th).real) * delta * delta
        for _, r in reads:
            rep[:, r.k] += r.w * kept
        if how == "fft" and tf.fft is None:
            tf.fft = PaddedFFT(dev, s, R, pitch_um)
        tr = tf.fft if how == "fft" else tf.dft
        tf.acc.set_weights(np.array([r.wi * delta**4 * (grid.pitch_mm / n) ** 2 for _, r in reads]))
        ri = 0
        for node in nodes:
            c_host = chirp(grid.xi, node.psi - 1.0 / q.d_ref_mm, lam_nm, dev.complex_dtype)
            F, Fn, pad_px, per_px = tr.field(t, c_host, lam_nm, node.d_dft_mm)
            tf.acc.load(F, Fn)
            for r in node.reads:
                # the field was taken at lambda d_dft; this read sees it at its own lambda d
                tf.acc.add(pad_px, per_px * lam * node.d_dft_mm / r.scale_mm2, tr.wrap, r.k, ri)
                ri += 1
            done += 1
            if progress:
                progress(done, total, {"lambda_nm": lam_nm, "source": "computed"})
        return done

    # -- resources --------------------------------------------------------------------------------
    def _dev(self):
        if self._device is None:
            from ..runtime.device import select_device

            self._device = select_device(precision=self.settings.precision)
        return self._device

    def _pupil_source(self):
        if self._pupils is None:
            from .pupil import Pupils

            self._pupils = Pupils(self.optic, self.settings, self._dev())
        return self._pupils

    def _gemm_provider(self):
        if self._gemm is None:
            from .transforms import Gemm

            self._gemm = Gemm(self._dev(), self.settings.gemm)
        return self._gemm
