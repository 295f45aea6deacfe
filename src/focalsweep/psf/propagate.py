"""Swept, pixel-integrated PSFs (Eq. 3 of the paper); host scheduling of kernels/propagate.cl.

For one colour channel c and one object distance u:

    P_c(x) = sum_lambda w_lambda sum_d w_d  pixel_integral( |U(x; u, d, lambda)|^2 )

with wavelength samples and weights from the channel's spectrum (psf/spectrum.py) and sensor
positions d at the midpoints of equal bins over the sweep (the time integral of a
constant-velocity sweep). U is the scalar Fresnel field with exact spherical pupil phases (see
psf/radial.py). The foci of a multi-focal lens interfere: the fields of all zones are summed
before the intensity is taken, and the multi-order behaviour of the quantized 4 pi profile comes
out of the propagation (the area-averaged transmittance carries every order).

Two paths, chosen per optic:

``radial``
    rotationally symmetric optics (rings, one Fresnel lens, the ideal lens): a 1D Hankel
    transform on one fixed frequency grid, one matrix product for all (lambda, d) of an entry.
``2d``
    everything else (the novem-focal sectors): the pupil field of each wavelength is synthesised
    on the device from sub-sample phases reduced mod 2 pi in float64 on the host
    (``pupil_average``), shared by every depth and sensor position; the residual defocus
    exp(i pi (1/u + 1/d - 1/d_ref) r^2 / lambda) is separable and folded, in float64, into the
    matrix-DFT factors, which map the pupil straight onto the sensor window at the sensor pitch
    times ``oversample`` (no full-field FFT, no resampling); ``accumulate_bins`` squares, bins
    to pixels and accumulates with the spectral and sweep weights. The two matrix products run
    through host BLAS on zero-copy mapped buffers on CPU devices and through the tiled ``cgemm``
    kernel elsewhere (``gemm=`` overrides; the choice is logged).

Sharing (``share=True``, the default, for a sweep): the field depends on u and d only through
psi = 1/u + 1/d, up to the magnification d / d_ref of the sensor coordinates. The sweep integral
of every depth is therefore taken on one global grid of psi nodes (spacing = the sweep in 1/d over
the number of sweep samples, anchored at 1/d_end, so an entry does not depend on which other depths
its table holds) with hat-function (trapezoid) weights times the time density of a constant-
velocity sweep (dt ~ d^2 dpsi). Each (wavelength, node) is propagated once, with the DFT factor at
d_ref and the residual chirp exp(i pi (psi - 1/d_ref) r^2 / lambda), for every depth and channel
that uses it; each (depth, node) pair then reads the fine intensity at x d_ref / d by bilinear
interpolation (``accumulate_scaled``, |d / d_ref - 1| <= 0.5 % for the paper's sweep) on a window
padded by the largest shift. Broadband spectra share wavelengths across channels too. Errors of the
approximation (paraxial residual chirp instead of the exact spheres for u and d - d_ref: 0.006
waves at the rim; the interpolated magnification) are measured against ``share=False`` in
bench/psf.py. A static sensor (one position) is computed per pair, exactly.

The transform onto the window is chosen per wavelength by estimated cost (``transform=auto``):
the matrix DFT (cost ~ N^2 M + M^2 N for an N^2 pupil and M fine samples per side) for small
windows, or a zero-padded FFT of the chirped pupil (``chirp_pad``; NF^2 log NF, with NF set so
the output pitch is at most both p / oversample and the intensity's Nyquist spacing
lambda d / 4R) whose intensity ``accumulate_scaled`` reads back bilinearly at the fine positions
(WRAP = 1). Measured on the novem-focal lens: the two agree to 0.7-1.4 % at oversample 3; at 256 px
windows the FFT was 1.3-1.6x faster in the same process (full table: 374 s against 601 s;
tests/test_psf.py, bench/psf.py --full-only). On CPU devices the
matrix DFT runs in host BLAS (factors in host memory, pupil and result through zero-copy maps).

The output window is ``window_px`` square at the sensor pitch, centred (centre pixel at index
window_px // 2, the solver's convention), normalized to sum 1; the energy that fell outside the
window is reported.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, replace

import numpy as np

from ..errors import ConfigError
from .optic import as_optic
from .radial import RadialGrid, hankel_profiles, pixel_integrate_radial
from .spectrum import ChannelSpectrum

log = logging.getLogger("focalsweep.psf")


@dataclass(frozen=True)
class PSFSettings:
    pupil_n: int = 1024  # 2D pupil samples per side
    subsamples: int = 4  # sub-samples per pupil sample side (2D) / per annulus (radial)
    radial_annuli: int = 2000
    wavelength_samples: int = 5
    sweep_factor: float = 2.0  # sweep samples = factor x (sweep in 1/d) / (lambda / a^2), >= 3
    sweep_samples: int | None = None  # explicit count overrides the factor
    oversample: int = 3  # fine samples per pixel side
    precision: str = "float32"
    method: str = "auto"  # auto | radial | 2d
    gemm: str = "auto"  # auto | host | opencl
    share: bool = True  # share propagations between (depth, sensor position) pairs with equal 1/u + 1/d
    transform: str = "auto"  # shared 2D path: mft (matrix DFT onto the window) | fft (zero-padded FFT) | auto (by cost)

    def as_dict(self) -> dict:
        return asdict(self)


PRESETS = {
    "fast": PSFSettings(pupil_n=512, subsamples=2, radial_annuli=1000, wavelength_samples=3, sweep_factor=1.0, oversample=2),
    "default": PSFSettings(),
    "high": PSFSettings(pupil_n=2048, subsamples=6, radial_annuli=4000, wavelength_samples=9, sweep_factor=4.0, oversample=5),
}


def preset(name: str, **overrides) -> PSFSettings:
    if name not in PRESETS:
        raise ConfigError(f"unknown accuracy preset {name!r}; use {', '.join(PRESETS)}.")
    try:
        return replace(PRESETS[name], **{k: v for k, v in overrides.items() if v is not None})
    except TypeError as exc:
        raise ConfigError(f"unknown PSF setting: {exc}") from None


def sweep_positions(sweep_mm, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Sensor distances and weights: midpoints of n equal bins of the sweep (or one position)."""
    d1, d2 = (float(sweep_mm), float(sweep_mm)) if np.ndim(sweep_mm) == 0 else (float(sweep_mm[0]), float(sweep_mm[1]))
    if d2 < d1:
        raise ConfigError(f"sweep interval {d1}-{d2} mm is reversed; give start <= end.")
    if d1 <= 0:
        raise ConfigError(f"sensor distances must be positive, got {d1} mm.")
    if d2 == d1 or n <= 1:
        return np.array([0.5 * (d1 + d2)]), np.array([1.0])
    edges = np.linspace(d1, d2, n + 1)
    return 0.5 * (edges[1:] + edges[:-1]), np.full(n, 1.0 / n)


def default_sweep_samples(sweep_mm, aperture_radius_mm: float, wavelength_nm: float, factor: float) -> int:
    """From the depth of focus (about +-2 lambda / a^2 in 1/u + 1/d): factor samples per lambda/a^2."""
    if np.ndim(sweep_mm) == 0 or sweep_mm[0] == sweep_mm[1]:
        return 1
    dP = 1.0 / sweep_mm[0] - 1.0 / sweep_mm[1]
    lam = wavelength_nm * 1e-6
    return max(3, int(math.ceil(factor * dP * aperture_radius_mm**2 / lam)) + 1)


def sweep_nodes(u_mm: float, sweep_mm, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sweep integral of one depth on the global psi = 1/u + 1/d grid (see the module notes).

    Returns node indices j (psi_j = 1/d_end + j h, h = (1/d_start - 1/d_end) / n), their weights
    (hat functions times the constant-velocity time density d^2, summing to 1) and the sensor
    distance d_j = 1 / (psi_j - 1/u) at which each node is seen from this depth.
    """
    d1, d2 = float(sweep_mm[0]), float(sweep_mm[1])
    inv_u = 0.0 if not math.isfinite(u_mm) else 1.0 / u_mm
    h = (1.0 / d1 - 1.0 / d2) / n
    a, b = inv_u + 1.0 / d2, inv_u + 1.0 / d1
    K = 64 * n
    psi = a + (np.arange(K) + 0.5) * (b - a) / K
    rho = 1.0 / (psi - inv_u) ** 2
    pos = (psi - 1.0 / d2) / h
    j0 = np.floor(pos).astype(np.int64)
    f = pos - j0
    lo = int(j0.min())
    w = np.bincount(j0 - lo, rho * (1 - f), minlength=int(j0.max()) - lo + 2)
    w[1:] += np.bincount(j0 - lo, rho * f, minlength=len(w) - 1)[: len(w) - 1]
    j = np.arange(lo, lo + len(w))
    keep = w > 0
    j, w = j[keep], w[keep] / w[keep].sum()
    d = 1.0 / (1.0 / d2 + j * h - inv_u)
    return j, w, d


def check_sampling(optic, settings: PSFSettings, spectrum: ChannelSpectrum, depths_m, sweep_mm,
                   window_px: int, pitch_um: float, method: str) -> list[str]:
    """Sampling the engine needs, against what the settings give: errors raise, warnings return."""
    R = optic.aperture_radius_mm
    lam_min = min(spectrum.wavelengths_nm) * 1e-6
    d = np.atleast_1d(sweep_mm).astype(float)
    d_ref = float(d.mean())
    u = np.array([np.inf if not math.isfinite(x) else x * 1e3 for x in depths_m])
    P = np.concatenate([1 / uu + 1 / d for uu in u])
    dP = np.abs(P - 1 / d_ref).max()
    notes = []
    # residual defocus chirp at the rim must be sampled (2D: per pupil sample; radial: per annulus)
    step = (2 * R / settings.pupil_n) if method == "2d" else (R / settings.radial_annuli)
    f_loc = R * dP / lam_min  # cycles / mm
    if f_loc * step > 0.5:
        raise ConfigError(
            f"the pupil sampling ({step * 1e3:.2f} um) cannot follow the defocus chirp at the rim "
            f"({f_loc:.1f} cycles/mm needs <= {0.5 / f_loc * 1e3:.2f} um): raise "
            f"{'pupil_n' if method == '2d' else 'radial_annuli'} or narrow the depth/sweep range."
        )
    if method == "2d":
        # the window must fit inside one period of the sampled pupil's spectrum
        x_alias = lam_min * d.min() / (2 * step)
        half_window = window_px * pitch_um * 1e-3 / 2 * math.sqrt(2)
        if half_window > x_alias:
            raise ConfigError(
                f"the sensor window ({half_window:.3f} mm half-diagonal) exceeds the alias-free field "
                f"of a {settings.pupil_n}-sample pupil ({x_alias:.3f} mm): raise pupil_n or shrink the window."
            )
    sub = step / settings.subsamples * 1e3
    feat = optic.finest_feature_um()
    if math.isfinite(feat) and sub > feat:
        notes.append(
            f"sub-samples of {sub:.2f} um do not resolve the finest level ({feat:.2f} um); the "
            "area average is then approximate (raise subsamples; see bench/psf.py for the error)."
        )
    # intensity must be sampled finer than its band limit lambda d / (2 R) per fine sample
    fine = pitch_um * 1e-3 / settings.oversample
    nyq = lam_min * d.min() / (4 * R)
    if fine > nyq * 2:
        notes.append(
            f"{settings.oversample} samples per {pitch_um} um pixel ({fine * 1e3:.2f} um) undersample the "
            f"intensity (band limit {nyq * 1e3:.2f} um); pixel integration is approximate (raise oversample)."
        )
    return notes


@dataclass
class PSFEntry:
    psf: np.ndarray  # (M, M), sums to 1
    energy_outside: float
    seconds: float
    method: str


class PSFEngine:
    """Computes PSF entries for one optic; keeps per-wavelength pupils of the 2D path."""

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
        self._pupils: dict = {}
        self._grid = None

    # ------------------------------------------------------------------------------------------
    def entry(self, spectrum: ChannelSpectrum, depth_m: float, sweep_mm, *, pitch_um: float, window_px: int) -> PSFEntry:
        t0 = time.perf_counter()
        if self.shares(sweep_mm):
            psf, outside, _ = self.entries([spectrum], [depth_m], sweep_mm, pitch_um=pitch_um, window_px=window_px)
            return PSFEntry(psf[0, 0], float(outside[0, 0]), time.perf_counter() - t0, self.method)
        s = self.settings
        lam_c = float(np.dot(spectrum.wavelengths_nm, spectrum.weights))
        n_d = s.sweep_samples or default_sweep_samples(sweep_mm, self.optic.aperture_radius_mm, lam_c, s.sweep_factor)
        ds, wd = sweep_positions(sweep_mm, n_d)
        u_mm = math.inf if not math.isfinite(depth_m) else depth_m * 1e3
        if u_mm <= ds.max() and math.isfinite(u_mm):
            raise ConfigError(f"object distance {depth_m} m is not in front of the lens beyond the sensor distance.")
        if self.method == "radial":
            energy, total = self._radial(spectrum, u_mm, ds, wd, pitch_um, window_px)
        else:
            energy, total = self._2d(spectrum, u_mm, ds, wd, pitch_um, window_px)
        s_in = float(energy.sum())
        outside = max(0.0, 1.0 - s_in / total)
        if not s_in > 0:
            raise ConfigError("no energy reached the sensor window; check the sweep and depths.")
        return PSFEntry(energy / s_in, outside, time.perf_counter() - t0, self.method)

    # -- shared propagations ----------------------------------------------------------------------
    def shares(self, sweep_mm) -> bool:
        """Whether entries over this sweep go through the shared psi grid."""
        return bool(self.settings.share) and np.ndim(sweep_mm) == 1 and float(sweep_mm[1]) > float(sweep_mm[0]) \
            and (self.settings.sweep_samples or 2) > 1

    def entries(self, spectra, depths_m, sweep_mm, *, pitch_um: float, window_px: int, progress=None,
                resume=None, checkpoint=None):
        """Every (channel, depth) entry at once, each (wavelength, psi node) propagated once.

        Returns (psf (C, D, M, M) normalized per entry, energy outside (C, D), stats). ``progress``
        gets (done, total, info) per propagation; ``checkpoint(l, acc)`` is called after each
        wavelength with the accumulated state, which ``resume=(l, acc)`` continues from.
        """
        s = self.settings
        sweep_mm = (float(sweep_mm[0]), float(sweep_mm[1]))
        if not self.shares(sweep_mm):
            raise ConfigError("shared propagation needs a sweep (start < end) and share=True.")
        C, D = len(spectra), len(depths_m)
        if self.method == "2d" and C > 3:
            raise ConfigError(f"at most 3 channels per shared 2D batch, got {C}.")
        lam_c = float(np.mean([np.dot(sp.wavelengths_nm, sp.weights) for sp in spectra]))
        n_d = s.sweep_samples or default_sweep_samples(sweep_mm, self.optic.aperture_radius_mm, lam_c, s.sweep_factor)
        u = []
        for dm in depths_m:
            u_mm = math.inf if not math.isfinite(dm) else dm * 1e3
            if math.isfinite(u_mm) and u_mm <= sweep_mm[1]:
                raise ConfigError(f"object distance {dm} m is not in front of the lens beyond the sensor distance.")
            u.append(u_mm)
        nodes: dict[int, list] = {}
        for k, u_mm in enumerate(u):
            for j, w, d in zip(*sweep_nodes(u_mm, sweep_mm, n_d)):
                nodes.setdefault(int(j), []).append((k, float(w), float(d)))
        # wavelengths: the union over channels, each with its weight per channel
        lams = sorted({round(float(x), 9) for sp in spectra for x in sp.wavelengths_nm})
        W = np.zeros((len(lams), C))
        for c, sp in enumerate(spectra):
            for x, w in zip(sp.wavelengths_nm, sp.weights):
                W[lams.index(round(float(x), 9)), c] += w
        h = (1.0 / sweep_mm[0] - 1.0 / sweep_mm[1]) / n_d
        d_ref = 0.5 * (sweep_mm[0] + sweep_mm[1])
        plan = dict(nodes=nodes, lams=lams, W=W, psi=lambda j: 1.0 / sweep_mm[1] + j * h, d_ref=d_ref, C=C, D=D)
        stats = {"wavelengths": len(lams), "nodes": len(nodes), "propagations": len(lams) * len(nodes),
                 "pairs_unshared": sum(len(sp.wavelengths_nm) for sp in spectra) * D * n_d}
        log.info("PSF batch: %d channels x %d depths, %d wavelengths x %d psi nodes = %d propagations "
                 "(%d without sharing)", C, D, len(lams), len(nodes), stats["propagations"], stats["pairs_unshared"])
        run = self._radial_shared if self.method == "radial" else self._2d_shared
        energy, total = run(plan, pitch_um, window_px, progress, resume, checkpoint)
        sums = energy.sum(axis=(-2, -1))
        if not np.all(sums > 0):
            raise ConfigError("no energy reached the sensor window; check the sweep and depths.")
        outside = np.maximum(0.0, 1.0 - sums / total)
        return energy / sums[..., None, None], outside, stats

    def _radial_shared(self, plan, pitch_um, window_px, progress, resume, checkpoint):
        s = self.settings
        if self._grid is None:
            self._grid = RadialGrid(self.optic.aperture_radius_mm, s.radial_annuli, 2 * s.subsamples)
        g, nodes, lams, W, d_ref = self._grid, plan["nodes"], plan["lams"], plan["W"], plan["d_ref"]
        p = pitch_um * 1e-3
        rho_max = (window_px / 2 + 1) * p * math.sqrt(2)
        d_min = min(d for lst in nodes.values() for _, _, d in lst)
        n_rho = int(math.ceil(rho_max / (p / s.oversample / 4))) + 2
        q = np.linspace(0.0, rho_max / (min(lams) * 1e-6 * d_min), n_rho)
        rho = np.linspace(0.0, rho_max, n_rho)
        js = sorted(nodes)
        l0, acc = resume if resume is not None else (0, np.zeros((plan["C"], plan["D"], n_rho)))
        total_work = len(lams) * len(js)
        for li in range(l0, len(lams)):
            lam_nm = lams[li]
            fields = np.array([g.transmittance_defocus(self.optic, lam_nm, d_ref, plan["psi"](j) - 1.0 / d_ref) for j in js])
            prof = hankel_profiles(g, fields, q)
            for row, j in enumerate(js):
                for k, w, d in nodes[j]:
                    lamd = lam_nm * 1e-6 * d
                    v = np.interp(rho / lamd, q, prof[row], right=0.0) / lamd**2
                    acc[:, k] += (W[li] * w)[:, None] * v[None, :]
            if progress:
                progress((li + 1) * len(js), total_work, {"lambda_nm": lam_nm, "source": "computed"})
            if checkpoint:
                checkpoint(li + 1, acc)
        energy = np.array([[pixel_integrate_radial(rho, acc[c, k], window_px, pitch_um, s.oversample)
                            for k in range(plan["D"])] for c in range(plan["C"])])
        return energy, float(np.pi * self.optic.aperture_radius_mm**2)

    # flop rates of the two transforms, measured on the 2-core development machine inside a table
    # run (numpy BLAS complex64 1024^2 x 1024 x 518 in about 45 ms: ~50 GFLOP/s; pocketfft 1024^2
    # complex64 in 13.6 ms: ~7.7 GFLOP/s at 5 N log2 N); only their ratio matters for the choice
    RATE_GEMM, RATE_FFT = 50e9, 7.7e9

    def fft_size(self, lam_nm: float, d_ref: float, pitch_um: float) -> int:
        """FFT length whose output pitch q = lambda d / (N delta) is at most the fine pitch p / OS and
        the intensity's Nyquist spacing lambda d / (4 R), so the bilinear read-back at the fine
        positions interpolates a well-sampled intensity (measured: 0.7 % from the matrix DFT;
        sampling only at p / OS with OS = 2 gave 9.5 %)."""
        from ..fft import fast_len

        s = self.settings
        R = self.optic.aperture_radius_mm
        delta = 2 * R / s.pupil_n
        lamd = lam_nm * 1e-6 * d_ref
        q = min(pitch_um * 1e-3 / s.oversample, lamd / (4 * R))
        return fast_len(max(s.pupil_n, int(math.ceil(lamd / (delta * q)))), "host")

    def transform_for(self, lam_nm: float, d_ref: float, pitch_um: float, window_px: int) -> tuple[str, dict]:
        """mft or fft for one wavelength, by estimated time (or as the settings say)."""
        s = self.settings
        N, MF = s.pupil_n, window_px * s.oversample
        NF = self.fft_size(lam_nm, d_ref, pitch_um)
        est = {"mft": 8.0 * (N * N * MF + MF * MF * N) / self.RATE_GEMM,
               "fft": 5.0 * NF * NF * math.log2(NF * NF) / self.RATE_FFT + 4.0 * NF * NF * 8 / 10e9}
        if s.transform in ("mft", "fft"):
            return s.transform, est
        if s.transform != "auto":
            raise ConfigError(f"transform must be auto, mft or fft, got {s.transform!r}.")
        return min(est, key=est.get), est

    def _2d_shared(self, plan, pitch_um, window_px, progress, resume, checkpoint):
        import pyopencl.array as cla

        dev = self._dev()
        s = self.settings
        R = self.optic.aperture_radius_mm
        N, OS, M = s.pupil_n, s.oversample, window_px
        nodes, lams, W, d_ref, C, D = plan["nodes"], plan["lams"], plan["W"], plan["d_ref"], plan["C"], plan["D"]
        delta = 2 * R / N
        xi = (np.arange(N) + 0.5) * delta - R
        p = pitch_um * 1e-3
        # pad the fine grid by the largest magnification shift (plus one sample for the interpolation)
        dev_m = max(abs(d_ref / d - 1.0) for lst in nodes.values() for _, _, d in lst)
        P = int(math.ceil(dev_m * (M * OS / 2 + OS))) + 2
        MF = M * OS + 2 * P
        c0 = P + (M // 2) * OS - 0.5 + OS / 2  # fine index of the window centre
        xf = (np.arange(MF) - c0) * (p / OS)
        rdt, cdt = dev.real_dtype, dev.complex_dtype
        out = cla.zeros(dev.queue, (C, D, M, M), rdt)
        if resume is not None:
            l0 = resume[0]
            out.set(np.ascontiguousarray(resume[1], dtype=rdt))
        else:
            l0 = 0
        from ..device import mapped

        host = self._gemm_backend() == "host"
        cv = cla.empty(dev.queue, (N,), cdt)
        F = cla.empty(dev.queue, (MF, MF), cdt)
        if not host:  # the device-side matrix DFT's factors and intermediate (host BLAS needs none)
            Dm, Bx, Tm = (cla.empty(dev.queue, (N, MF), cdt) for _ in range(3))
            ByT = cla.empty(dev.queue, (MF, N), cdt)
        chirp_k = dev.kernel("propagate.cl", "chirp_factors")
        acc_k = dev.kernel("propagate.cl", "accumulate_scaled")
        acc_wrap = dev.kernel("propagate.cl", "accumulate_scaled", {"WRAP": 1})
        pad_k = dev.kernel("propagate.cl", "chirp_pad")
        js = sorted(nodes)
        total_work = len(lams) * len(js)
        cw = np.zeros(3)
        fft_bufs: dict = {}
        self.transforms_used = {}
        for li in range(l0, len(lams)):
            lam_nm = lams[li]
            lam = lam_nm * 1e-6
            t = self.pupil(lam_nm, d_ref)
            self._pupils.pop(("pupil", lam_nm, d_ref), None)  # used once per batch: do not keep 31 of them
            how, est = self.transform_for(lam_nm, d_ref, pitch_um, M)
            self.transforms_used[lam_nm] = how
            log.debug("%.1f nm: %s (estimated mft %.1f ms, fft %.1f ms)", lam_nm, how, est["mft"] * 1e3, est["fft"] * 1e3)
            if how == "mft":
                # float64 phases reduced mod 2 pi before the float32 kernels see them
                Dh = np.exp(1j * np.mod(-2 * math.pi * xi[:, None] * xf[None, :] / (lam * d_ref), 2 * math.pi)).astype(cdt)
                if not host:
                    Dm.set(Dh)
                Fbuf, Fn, g0, s0 = F, MF, c0, 1.0
                acc = acc_k
            else:
                from ..fft import choose_backend

                NF = self.fft_size(lam_nm, d_ref, pitch_um)
                if NF not in fft_bufs:
                    fft_bufs[NF] = (cla.empty(dev.queue, (NF, NF), cdt),
                                    choose_backend(dev, (NF, NF), cdt, pad=False).backend)
                Fbuf, fft = fft_bufs[NF]
                # FFT sample k sits at x = k lambda d_ref / (NF delta) (wrapped); read at the fine
                # positions x = (g - c0) p / OS
                Fn, g0, s0 = NF, 0.0, (p / OS) / (lam * d_ref / (NF * delta))
                acc = acc_wrap
            for n_done, j in enumerate(js):
                psi_res = plan["psi"](j) - 1.0 / d_ref
                c_host = np.exp(1j * np.mod(math.pi * psi_res * xi**2 / lam, 2 * math.pi)).astype(cdt)
                if not (host and how == "mft"):
                    cv.set(c_host)
                if how == "mft" and host:
                    # CPU device: the factors and both products in host memory (BLAS), the pupil and
                    # the result through zero-copy maps; the y factor is the x factor transposed
                    bx = Dh * c_host[:, None]
                    with mapped(dev.queue, t, write=False) as th, mapped(dev.queue, F, write=True, read=False) as fh:
                        np.matmul(bx.T, th @ bx, out=fh)
                elif how == "mft":
                    chirp_k(dev.queue, (MF, N), None, Dm.data, cv.data, Bx.data, ByT.data, np.int32(N), np.int32(MF))
                    self._gemm(t, Bx, Tm)
                    self._gemm(ByT, Tm, F)
                else:
                    pad_k(dev.queue, (Fn, Fn), None, t.data, cv.data, Fbuf.data, np.int32(N), np.int32(Fn))
                    fft.fft2(Fbuf, out=Fbuf)
                for k, w, d in nodes[j]:
                    scale = (delta * delta / (lam * d)) ** 2 * (p / OS) ** 2
                    cw[:C] = W[li] * w * scale
                    acc(dev.queue, (M, M), None, Fbuf.data, out.data, np.int32(M), np.int32(OS), np.int32(Fn),
                        rdt.type(g0), rdt.type(s0 * d_ref / d), np.int32(k * M * M), np.int32(D * M * M), np.int32(C),
                        rdt.type(cw[0]), rdt.type(cw[1]), rdt.type(cw[2]))
                if progress:
                    progress(li * len(js) + n_done + 1, total_work, {"lambda_nm": lam_nm, "source": "computed"})
            if checkpoint:
                checkpoint(li + 1, out.get())
        return out.get().astype(np.float64), float(np.pi * R * R)

    # -- radial ---------------------------------------------------------------------------------
    def _radial(self, spectrum, u_mm, ds, wd, pitch_um, window_px):
        s = self.settings
        if self._grid is None:
            self._grid = RadialGrid(self.optic.aperture_radius_mm, s.radial_annuli, 2 * s.subsamples)
        g = self._grid
        p = pitch_um * 1e-3
        rho_max = (window_px / 2 + 1) * p * math.sqrt(2)
        lam_min = min(spectrum.wavelengths_nm) * 1e-6
        n_rho = int(math.ceil(rho_max / (p / s.oversample / 4))) + 2
        q = np.linspace(0.0, rho_max / (lam_min * ds.min()), n_rho)
        fields, scale, weights = [], [], []
        for lam_nm, wl in zip(spectrum.wavelengths_nm, spectrum.weights):
            for d, w in zip(ds, wd):
                fields.append(g.transmittance(self.optic, lam_nm, u_mm, d))
                scale.append(lam_nm * 1e-6 * d)
                weights.append(wl * w)
        prof = hankel_profiles(g, np.array(fields), q)  # (n, n_rho) |U~(q)|^2
        rho = np.linspace(0.0, rho_max, n_rho)
        acc = np.zeros(n_rho)
        for k in range(len(fields)):
            lamd = scale[k]
            # I(rho) = |U~(rho / (lambda d))|^2 / (lambda d)^2
            acc += weights[k] * np.interp(rho / lamd, q, prof[k], right=0.0) / lamd**2
        energy = pixel_integrate_radial(rho, acc, window_px, pitch_um, s.oversample)
        total = float(np.pi * self.optic.aperture_radius_mm**2)  # unit-amplitude illumination
        return energy, total

    # -- 2D -------------------------------------------------------------------------------------
    def _dev(self):
        if self._device is None:
            from ..device import select_device

            self._device = select_device(precision=self.settings.precision)
        return self._device

    def _gemm_backend(self) -> str:
        g = self.settings.gemm
        if g == "auto":
            g = "host" if self._dev().info.is_cpu else "opencl"
            log.info("PSF matrix products: %s (%s device)", g, self._dev().info.device_type)
        if g not in ("host", "opencl"):
            raise ConfigError(f"gemm must be auto, host or opencl, got {g!r}.")
        return g

    def _subsample_fields(self, d_ref):
        """lambda-independent float64 fields at the sub-samples (computed once per engine)."""
        key = ("fields", d_ref)
        if key not in self._pupils:
            s = self.settings
            R = self.optic.aperture_radius_mm
            ns = s.pupil_n * s.subsamples
            ds_ = 2 * R / ns
            xs = (np.arange(ns) + 0.5) * ds_ - R
            X, Y = np.meshgrid(xs, xs)
            r2 = X * X + Y * Y
            sphere = r2 / (np.sqrt(r2 + d_ref * d_ref) + d_ref)  # OPD of the sensor-side sphere, mm
            base = self.optic.lens_base(X, Y) if hasattr(self.optic, "lens_base") else None
            self._pupils[key] = (X, Y, sphere, ds_, base)
        return self._pupils[key]

    def pupil(self, wavelength_nm: float, d_ref: float):
        """Device array (N, N) of the area-averaged pupil field at the reference sensor distance."""
        key = ("pupil", wavelength_nm, d_ref)
        if key in self._pupils:
            return self._pupils[key]
        import pyopencl.array as cla

        dev = self._dev()
        s = self.settings
        X, Y, sphere, ds_, base = self._subsample_fields(d_ref)
        k = 2 * math.pi / (wavelength_nm * 1e-6)
        lens = self.optic.phase_from_base(base, wavelength_nm) if base is not None else self.optic.phase_rad(X, Y, wavelength_nm)
        phase = np.mod(lens + k * sphere, 2 * math.pi).astype(np.float32)
        ph = cla.to_device(dev.queue, phase)
        t = cla.empty(dev.queue, (s.pupil_n, s.pupil_n), dev.complex_dtype)
        R = self.optic.aperture_radius_mm
        rdt = dev.real_dtype
        dev.kernel("propagate.cl", "pupil_average")(
            dev.queue, (s.pupil_n, s.pupil_n), None, ph.data, t.data, np.int32(s.pupil_n), np.int32(s.subsamples),
            rdt.type(ds_), rdt.type(R), rdt.type(R * R),
        )
        self._pupils[key] = t
        return t

    def _gemm(self, A, B, C):
        """C = A @ B on device arrays."""
        if self._gemm_backend() == "host":
            from ..device import mapped

            q = self._dev().queue
            with mapped(q, A, write=False) as a, mapped(q, B, write=False) as b, mapped(q, C, write=True, read=False) as c:
                np.matmul(a, b, out=c)
        else:
            dev = self._dev()
            M, K = A.shape
            N = B.shape[1]
            T = 16
            gs = (-(-N // T) * T, -(-M // T) * T)
            dev.kernel("propagate.cl", "cgemm", {"TILE": T})(dev.queue, gs, (T, T), A.data, B.data, C.data,
                                                              np.int32(M), np.int32(N), np.int32(K))

    def _2d(self, spectrum, u_mm, ds, wd, pitch_um, window_px):
        import pyopencl.array as cla

        dev = self._dev()
        s = self.settings
        R = self.optic.aperture_radius_mm
        N = s.pupil_n
        d_ref = float(np.mean(ds))
        delta = 2 * R / N
        xi = (np.arange(N) + 0.5) * delta - R
        p = pitch_um * 1e-3
        mf = window_px * s.oversample
        xf = (np.arange(window_px)[:, None] - window_px // 2) * p + ((np.arange(s.oversample) + 0.5) / s.oversample - 0.5)[None, :] * p
        xf = xf.ravel()
        out = cla.zeros(dev.queue, (window_px, window_px), dev.real_dtype)
        Bx = cla.empty(dev.queue, (N, mf), dev.complex_dtype)
        ByT = cla.empty(dev.queue, (mf, N), dev.complex_dtype)
        Tm = cla.empty(dev.queue, (N, mf), dev.complex_dtype)
        F = cla.empty(dev.queue, (mf, mf), dev.complex_dtype)
        acc_k = dev.kernel("propagate.cl", "accumulate_bins")
        for lam_nm, wl in zip(spectrum.wavelengths_nm, spectrum.weights):
            lam = lam_nm * 1e-6
            t = self.pupil(lam_nm, d_ref)
            for d, w in zip(ds, wd):
                dP = (0.0 if not math.isfinite(u_mm) else 1.0 / u_mm) + 1.0 / d - 1.0 / d_ref
                # float64 phases, reduced mod 2 pi, then complex64: chirp x DFT factor
                ph = np.mod(math.pi * dP * xi[:, None] ** 2 / lam - 2 * math.pi * xi[:, None] * xf[None, :] / (lam * d), 2 * math.pi)
                b = np.exp(1j * ph).astype(dev.complex_dtype)
                Bx.set(np.ascontiguousarray(b))
                ByT.set(np.ascontiguousarray(b.T))
                self._gemm(t, Bx, Tm)  # rows: y samples of the pupil; columns: fine x on the sensor
                self._gemm(ByT, Tm, F)
                scale = (delta * delta / (lam * d)) ** 2 * (p / s.oversample) ** 2
                rdt = dev.real_dtype
                acc_k(dev.queue, (window_px, window_px), None, F.data, out.data, np.int32(window_px),
                      np.int32(s.oversample), rdt.type(wl * w * scale))
        total = float(np.pi * R * R)
        return out.get().astype(np.float64), total
