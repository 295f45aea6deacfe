"""The PSF engine against closed forms: Airy, defocus, efficiency of a quantized kinoform,
energy; the radial path against the 2D path; kernels against numpy float64."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace

import numpy as np
import pyopencl.array as cla
import pytest
import scipy.special as sps

from focalsweep.errors import ConfigError
from focalsweep.optics.designs import novem_focal, single_fresnel, tri_focal
from focalsweep.optics.materials import refractive_index
from focalsweep.psf.engine import PSFEngine
from focalsweep.psf.metrics import depth_variation, min_otf, mtf50
from focalsweep.psf.optic import DOEOptic, IdealLens
from focalsweep.psf.propagate import kernels
from focalsweep.psf.quadrature import sweep_nodes, sweep_positions
from focalsweep.psf.sampling import check_sampling
from focalsweep.psf.settings import PSFSettings
from focalsweep.psf.spectrum import ChannelSpectrum, channel_spectra

pytestmark = [pytest.mark.device_matrix]

MONO = ChannelSpectrum("g", (550.0,), (1.0,))
LAM = 550e-6
F_NUM = 50.0 / 8.0


def airy(r_mm, lam=LAM, d=50.0, a=4.0):
    v = 2 * np.pi * a * r_mm / (lam * d)
    return np.where(v > 0, (2 * sps.j1(v) / np.where(v > 0, v, 1)) ** 2, 1.0)


def airy_pixels(pitch_um, offsets, lam=LAM, d=50.0, a=4.0, n=24):
    """Fractions of the Airy pattern's energy in the pixels at integer offsets (iy, ix) from the
    centre: direct integration of the closed form, an n-point Gauss-Legendre rule per side."""
    k = 2 * np.pi * a / (lam * d)
    g, w = np.polynomial.legendre.leggauss(n)
    p = pitch_um * 1e-3
    out = np.empty(offsets.shape[:-1])
    for idx in np.ndindex(out.shape):
        iy, ix = offsets[idx]
        Y, X = np.meshgrid((iy + g / 2) * p, (ix + g / 2) * p, indexing="ij")
        out[idx] = (airy(np.hypot(X, Y), lam, d, a) * np.outer(w, w)).sum() * (p / 2) ** 2 * k**2 / (4 * np.pi)
    return out  # the Airy pattern's total energy is 4 pi / k^2


def airy_outside_square(pitch_um, window, lam=LAM, d=50.0, a=4.0):
    """Energy of the Airy pattern outside a window_px^2 window (centre pixel at window // 2)."""
    from focalsweep.psf.radial import pixel_integrate_radial

    k = 2 * np.pi * a / (lam * d)
    rho = np.linspace(0, (window + 2) * pitch_um * 1e-3, 100001)
    inten = airy(rho, lam, d, a) * k**2 / (4 * np.pi)
    return 1 - pixel_integrate_radial(rho, inten, window, pitch_um, 12).sum()


@pytest.mark.slow
@pytest.mark.parametrize("method", ["radial", "2d"])
def test_in_focus_ideal_lens_is_airy(method, device):
    """Fine pixels (lambda F# / 8): every pixel against the closed form integrated over it."""
    pitch = LAM * F_NUM / 8 * 1e3  # lambda F# / 8, in um
    eng = PSFEngine(IdealLens(50.0, 8.0), settings=PSFSettings(method=method, pupil_n=512, subsamples=2), device=device)
    e = eng.entry(MONO, math.inf, 50.0, pitch_um=pitch, window_px=129)
    off = np.stack(np.meshgrid(np.arange(-20, 21), np.arange(-20, 21), indexing="ij"), -1)
    ref = airy_pixels(pitch, off, n=6)
    got = e.psf[64 - 20:64 + 21, 64 - 20:64 + 21] * (1 - e.energy_outside)
    assert np.abs(got - ref).max() < 1e-3 * ref.max()
    # energy (Parseval): the energy outside the window equals the analytic Airy energy outside it
    assert abs(e.energy_outside - airy_outside_square(pitch, 129)) < 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("method", ["radial", "2d"])
def test_pixel_integrated_airy_at_the_default_preset(method, device):
    """The issue's case: an in-focus f/6.25 lens at 550 nm on 6.45 um pixels, default preset. The
    central pixel and its 3 x 3 neighbourhood within 0.3 % of the Airy pattern integrated over each
    pixel (the 3 x 3 midpoint rule this replaced was 2.0 % / 2.7 % high at the centre and 21 % off at
    the sides); the window's energy plus the energy reported outside it equals 1 within 1e-3."""
    from focalsweep.psf.settings import preset

    W = 96
    eng = PSFEngine(IdealLens(50.0, 8.0), settings=preset("default", method=method), device=device)
    e = eng.entry(MONO, math.inf, 50.0, pitch_um=6.45, window_px=W)
    off = np.stack(np.meshgrid(np.arange(-1, 2), np.arange(-1, 2), indexing="ij"), -1)
    ref = airy_pixels(6.45, off)
    got = e.psf[W // 2 - 1:W // 2 + 2, W // 2 - 1:W // 2 + 2] * (1 - e.energy_outside)
    np.testing.assert_allclose(got, ref, rtol=3e-3)
    assert abs(e.energy_outside - airy_outside_square(6.45, W)) < 1e-3
    assert abs(e.psf.sum() * (1 - e.energy_outside) + e.energy_outside - 1) < 1e-12  # normalized to the window


def test_defocus_on_axis_is_sinc_squared():
    """I(0) of a uniform circular pupil ∝ sinc^2(a^2 psi / (2 lambda)), psi = 1/u + 1/d - 1/f.
    The closed form is paraxial; the engine keeps the exact spherical phases, so the check runs at
    f/25 (a = 1 mm), where the r^4 terms are negligible (at f/6.25 they shift it by 0.3 %)."""
    a = 1.0
    lens = IdealLens(50.0, 2 * a)
    eng = PSFEngine(lens, settings=PSFSettings(method="radial", radial_annuli=4000, oversample=1))
    # tiny pixels so the centre pixel samples the on-axis intensity
    vals = []
    psis = np.array([0.0, 0.3, 0.7, 1.0, 1.6]) * 2 * LAM / a**2  # fractions of the first zero
    for psi in psis:
        d = 1.0 / (1.0 / 50.0 + psi)
        e = eng.entry(MONO, math.inf, d, pitch_um=0.05, window_px=3)
        vals.append(e.psf[1, 1] * (1 - e.energy_outside) * (LAM * d) ** 2)  # undo the 1/(lambda d)^2
    vals = np.array(vals) / vals[0]
    pred = np.sinc(a**2 * psis / (2 * LAM)) ** 2
    np.testing.assert_allclose(vals, pred, atol=1e-3)


@dataclass(frozen=True)
class OrderReference:
    """A continuous lens carrying the order-m wavefront of the kinoform: m/p x its design phase."""

    f: float
    lam0: float
    m: int
    p: int
    name = "order-reference"
    rotationally_symmetric = True
    aperture_radius_mm = 4.0

    def finest_feature_um(self):
        return math.inf

    def phase_rad(self, x, y, lam):
        r2 = x * x + y * y
        k0 = 2 * math.pi / (self.lam0 * 1e-6)
        return -self.m / self.p * k0 * r2 / (np.sqrt(r2 + self.f**2) + self.f)


def _peak(optic, lam, d, st):
    e = PSFEngine(optic, settings=st).entry(ChannelSpectrum("g", (lam,), (1.0,)), math.inf, d, pitch_um=0.3, window_px=5)
    return e.psf[2, 2] * (1 - e.energy_outside)


@pytest.mark.parametrize("lam", [460.0, 550.0, 640.0])
def test_quantized_kinoform_efficiency(lam):
    """eta_m = sinc^2(m/L) [sin pi(p alpha - m) / (L sin(pi(p alpha - m)/L))]^2 from the propagation:
    the focal peak of each order against a continuous lens with the same order-m wavefront, at the
    default preset: within 0.005 (measured: 0.0017 at worst; relative, the weak orders are the
    least exact: 640 nm order 3, eta = 0.035, is 4.3 % low, 2 % with 4x finer annuli)."""
    from focalsweep.psf.settings import preset

    L, p, lam0 = 16, 2, 550.0
    doe = DOEOptic(single_fresnel(50.0, lam0, levels=L, phase_order=p))
    st = preset("default", method="radial")
    n = lambda w: refractive_index("fused_silica", w)  # noqa: E731
    alpha = lam0 * (n(lam) - 1) / (lam * (n(lam0) - 1))
    for m in (1, 2, 3):
        x = p * alpha - m
        pred = np.sinc(m / L) ** 2 * ((np.sin(np.pi * x) / (L * np.sin(np.pi * x / L))) ** 2 if abs(x) > 1e-12 else 1.0)
        fm = 50.0 * p * lam0 / (m * lam)
        got = _peak(doe, lam, fm, st) / _peak(OrderReference(50.0, lam0, m, p), lam, fm, st)
        assert got == pytest.approx(pred, abs=0.005), (lam, m)
    if lam == 550.0:
        assert pred == pytest.approx(0.0, abs=1e-12)
        assert np.sinc(p / L) ** 2 == pytest.approx(0.9496, abs=1e-4)


@pytest.mark.slow
def test_radial_path_matches_2d_path(device):
    optic = DOEOptic(tri_focal())
    kw = dict(pitch_um=6.45, window_px=32)
    rad = PSFEngine(optic, settings=PSFSettings(method="radial", oversample=3, sweep_samples=3)).entry(MONO, 2.0, (50.75, 51.25), **kw)
    two = PSFEngine(optic, settings=PSFSettings(method="2d", pupil_n=1024, subsamples=4, allow_coarse=True, oversample=3, sweep_samples=3),
                    device=device).entry(MONO, 2.0, (50.75, 51.25), **kw)
    rel = np.linalg.norm(rad.psf - two.psf) / np.linalg.norm(rad.psf)
    assert rel < 0.03, rel
    assert abs(rad.energy_outside - two.energy_outside) < 0.01


@pytest.mark.slow
def test_float32_matches_float64_2d(device, device64):
    optic = DOEOptic(tri_focal())
    st = PSFSettings(method="2d", pupil_n=256, subsamples=2, allow_coarse=True, oversample=2, sweep_samples=2)
    a = PSFEngine(optic, settings=st, device=device).entry(MONO, 3.0, (50.75, 51.25), pitch_um=6.45, window_px=24)
    b = PSFEngine(optic, settings=st, device=device64).entry(MONO, 3.0, (50.75, 51.25), pitch_um=6.45, window_px=24)
    assert np.abs(a.psf - b.psf).max() < 1e-4 * b.psf.max() * 10


def test_opencl_gemm_matches_host(device):
    optic = DOEOptic(tri_focal())
    kw = dict(pitch_um=6.45, window_px=16)
    base = dict(method="2d", pupil_n=128, subsamples=2, allow_coarse=True, oversample=2, sweep_samples=2)
    a = PSFEngine(optic, settings=PSFSettings(**base, gemm="host"), device=device).entry(MONO, 3.0, (50.75, 51.25), **kw)
    b = PSFEngine(optic, settings=PSFSettings(**base, gemm="opencl"), device=device).entry(MONO, 3.0, (50.75, 51.25), **kw)
    np.testing.assert_allclose(a.psf, b.psf, atol=1e-5 * a.psf.max())


@pytest.mark.parametrize("method", ["radial", "2d"])
def test_shared_propagation_matches_per_pair(method, device):
    """Sharing one propagation between (depth, sensor position) pairs of equal 1/u + 1/d (the
    magnification d / d_ref interpolated, the residual defocus paraxial) against one exact
    propagation per pair. Measured: 0.23 % (2d) / 0.26 % (radial) at 12 sweep samples, the rest
    being the two quadratures of the sweep (0.08 % at 48)."""
    optic = DOEOptic(tri_focal())
    extra = dict(pupil_n=512, subsamples=4) if method == "2d" else {}
    kw = dict(pitch_um=6.45, window_px=32)
    out = {}
    for share in (False, "always"):
        st = PSFSettings(method=method, sweep_samples=12, share=share, **extra)
        out[share] = PSFEngine(optic, settings=st, device=device).entry(MONO, 2.0, (50.75, 51.25), **kw)
    rel = np.linalg.norm(out["always"].psf - out[False].psf) / np.linalg.norm(out[False].psf)
    assert rel < 0.005, rel
    assert abs(out["always"].energy_outside - out[False].energy_outside) < 1e-3


def test_sharing_declined_where_it_saves_little(device):
    """One depth, one line: the psi grid has about as many nodes as sensor positions, so the engine
    computes per pair (exact in d) unless told share="always"; a table over several depths shares."""
    optic = DOEOptic(tri_focal())
    st = PSFSettings(method="2d", pupil_n=128, subsamples=2, allow_coarse=True, oversample=2, sweep_samples=6)
    _, _, one = PSFEngine(optic, settings=st, device=device).entries([MONO], [2.0], (50.75, 51.25), pitch_um=6.45, window_px=16)
    assert one.get("shared_declined") and one["propagations"] == one["pairs_unshared"] == 6
    _, _, forced = PSFEngine(optic, settings=replace(st, share="always"), device=device).entries(
        [MONO], [2.0], (50.75, 51.25), pitch_um=6.45, window_px=16)
    assert not forced.get("shared_declined") and forced["propagations"] > 6
    _, _, many = PSFEngine(optic, settings=st, device=device).entries([MONO], [2.0, 2.2, 2.5, 3.0, 3.5], (50.75, 51.25),
                                                                      pitch_um=6.45, window_px=16)
    assert not many.get("shared_declined") and many["propagations"] < 0.8 * many["pairs_unshared"]


@pytest.mark.parametrize("optic,share,window", [(IdealLens(50.0, 8.0), True, 64), (DOEOptic(tri_focal()), "always", 24),
                                                (DOEOptic(novem_focal()), "always", 40)], ids=["ideal", "tri-shared", "novem-shared"])
def test_gridded_matrix_dft_matches_the_direct_one(device, optic, share, window):
    """The pupil decimated to the window's band (ES kernel, deapodized) and the matrix DFT on the
    coarse grid, against the matrix DFT on the full pupil: the same PSF to 1e-5 (the gridding's
    error target; measured 1e-7 - 5e-7), per pair and on the shared grid (chirp and magnified reads)."""
    out = {}
    for grid in (False, True):
        st = PSFSettings(method="2d", pupil_n=512, subsamples=1, allow_coarse=True, oversample=3, sweep_samples=5,
                         share=share, grid=grid)
        eng = PSFEngine(optic, settings=st, device=device)
        out[grid], _, _ = eng.entries([MONO], [2.0, 5.0], (50.75, 51.25), pitch_um=6.45, window_px=window)
        assert bool(eng.gridded) == grid and all(mc < 512 for mc in eng.gridded.values())  # the gridded path ran
    rel = np.linalg.norm(out[True] - out[False]) / np.linalg.norm(out[False])
    assert rel < 1e-5, rel


@pytest.mark.oclgrind
@pytest.mark.parametrize("vec", [1, 4])
def test_spread_kernels(device, vec):
    """The two gridding passes against numpy float64, A[m, tau] = W[m, tau] c[s_m + tau]:
    spread_cols out[m, x] = sum_tau A[m, tau] in[s_m + tau, x] (four x per work-item as one vector
    for vec = 4), spread_rows out[y, m] = sum_tau A[m, tau] in[y, s_m + tau]."""
    rng = np.random.default_rng(3)
    Nr, Nx, Mc, T = 23, 12, 9, 5
    a = (rng.standard_normal((Nr, Nx)) + 1j * rng.standard_normal((Nr, Nx))).astype(np.complex64)
    A = (rng.standard_normal((Mc, T)) + 1j * rng.standard_normal((Mc, T))).astype(np.complex64)
    s0 = rng.integers(0, Nr - T + 1, Mc).astype(np.int32)
    up = functools.partial(cla.to_device, device.queue)
    j = s0[:, None] + np.arange(T)[None, :]
    A64 = A.astype(np.complex128)
    cols = cla.empty(device.queue, (Mc, Nx), np.complex64)
    kernels(device).get("spread_cols", SPREAD_VEC=vec)((Nx // vec, Mc), None, up(a), up(A), up(s0), cols, Nx, T)
    ref = np.einsum("mt,mtx->mx", A64, a.astype(np.complex128)[j])
    np.testing.assert_allclose(cols.get(), ref, rtol=1e-5, atol=1e-5)
    b = np.ascontiguousarray(a.T)  # (Nx rows, Nr samples along them)
    rows = cla.empty(device.queue, (Nx, Mc), np.complex64)
    kernels(device).get("spread_rows")((Mc, Nx), None, up(b), up(A), up(s0), rows, Nr, Mc, T)
    ref = np.einsum("mt,ymt->ym", A64, b.astype(np.complex128)[:, j])
    np.testing.assert_allclose(rows.get(), ref, rtol=1e-5, atol=1e-5)


def test_fft_transform_matches_matrix_dft(device):
    """The zero-padded FFT path (read back at the FFT's pitch, bilinear) against the matrix DFT onto
    the window, for the same shared propagations; and the cost model picks the matrix DFT for a
    small window and the FFT for a large one."""
    from focalsweep.optics.designs import novem_focal

    optic = DOEOptic(novem_focal())
    out = {}
    for how in ("mft", "fft"):
        st = PSFSettings(method="2d", pupil_n=512, subsamples=2, allow_coarse=True, oversample=3, sweep_samples=6, transform=how,
                         share="always")
        eng = PSFEngine(optic, settings=st, device=device)
        out[how], _, _ = eng.entries([MONO], [2.0, 6.0], (50.75, 51.25), pitch_um=6.45, window_px=40)
        assert set(eng.transforms_used.values()) == {how}
    rel = np.linalg.norm(out["fft"] - out["mft"]) / np.linalg.norm(out["mft"])
    assert rel < 0.02, rel
    from focalsweep.psf.propagate import choose_transform

    st = PSFSettings(method="2d", tolerance=3e-2)  # the fast preset's tolerance admits the FFT path
    assert choose_transform(st, optic.aperture_radius_mm, 550.0, 51.0, 6.45, 32, 3)[0] == "mft"
    assert choose_transform(st, optic.aperture_radius_mm, 550.0, 51.0, 6.45, 256, 3)[0] == "fft"
    # the default's does not: "auto" keeps the matrix DFT, whatever it costs (issue: auto picked a
    # transform 7 % off the exact propagation on a 21-position sweep)
    assert choose_transform(PSFSettings(method="2d"), optic.aperture_radius_mm, 550.0, 51.0, 6.45, 256, 6)[0] == "mft"


def test_shared_batch_counts_fewer_propagations(device):
    """A table over 5 depths: the psi grid needs far fewer propagations than (depth, position) pairs,
    and broadband channels share their wavelengths (lines: unfolded, so the counts are the sweep's)."""
    optic = DOEOptic(tri_focal())
    st = PSFSettings(method="2d", pupil_n=256, subsamples=2, allow_coarse=True, oversample=2, sweep_samples=6,
                     fold_spectrum=False)
    sp = channel_spectra("rgb", "broadband", 3)
    psf, outside, stats = PSFEngine(optic, settings=st, device=device).entries(
        sp, [1.5, 2.0, 3.0, 4.5, 9.0], (50.75, 51.25), pitch_um=6.45, window_px=16)
    assert stats["wavelengths"] == 3  # not 9
    assert stats["nodes"] / stats["wavelengths"] < 5 * 6  # psi nodes per wavelength < depths x sweep samples
    assert stats["propagations"] <= stats["pairs_unshared"] / 3
    np.testing.assert_allclose(psf.sum(axis=(-2, -1)), 1.0)
    assert psf.shape == (3, 5, 16, 16) and np.all((outside >= 0) & (outside < 1))


def test_the_intensity_is_band_limited_in_psi():
    """The claim node_spacing rests on, against a direct sum: at a window point the intensity of a
    pupil of radius a, as a function of psi = 1/u + 1/d, holds no frequency above a^2 / (2 lambda)
    (cycles per 1/mm), whatever the pupil's phase; so samples every lambda / a^2 hold it."""
    rng = np.random.default_rng(5)
    a, lam = 4.0, 550e-6  # mm
    r = np.sqrt(rng.uniform(0, a * a, 4000))  # pupil points, their phases random (any lens)
    amp = np.exp(2j * np.pi * rng.uniform(size=r.size))
    x = 0.01  # mm, a point off the axis: exp(-2 pi i x xi / (lambda d)) folded into amp
    amp *= np.exp(-2j * np.pi * x * r * np.cos(rng.uniform(0, 2 * np.pi, r.size)) / (lam * 51.0))
    n, dpsi = 4096, lam / (a * a) / 8  # 8 samples per Nyquist spacing
    psi = np.arange(n) * dpsi
    U = np.exp(1j * np.pi * np.outer(psi, r * r) / lam) @ amp
    spec = np.abs(np.fft.rfft(np.abs(U) ** 2 * np.hanning(n))) ** 2
    nu = np.fft.rfftfreq(n, dpsi)
    band = a * a / (2 * lam)
    assert spec[nu > 1.1 * band].sum() < 1e-9 * spec.sum()  # the window's leakage only
    assert spec[(nu > 0.5 * band) & (nu < band)].sum() > 1e-4 * spec.sum()  # and it does reach the band


def test_node_spacing_follows_the_band_and_keeps_the_table(device):
    """The shared grid's psi nodes: one per sweep sample, but no closer than psi_step x lambda / a^2;
    a radial tri-focal table on that grid matches the grid of every sweep sample (psi_step 0)."""
    from focalsweep.psf.quadrature import node_spacing

    R, rng_ = 4.0, (50.75, 51.25)
    w = 1 / 50.75 - 1 / 51.25
    assert node_spacing(rng_, 21, 550.0, PSFSettings(psi_step=0.0), R) == pytest.approx(w / 21)
    assert node_spacing(rng_, 21, 550.0, PSFSettings(psi_step=0.8), R) == pytest.approx(0.8 * 550e-6 / 16)
    assert node_spacing(rng_, 3, 550.0, PSFSettings(psi_step=0.8), R) == pytest.approx(w / 3)  # few samples: theirs
    optic = DOEOptic(tri_focal())
    sp = channel_spectra("rgb", "broadband", 5)
    out = {}
    for step in (0.0, 0.8):
        st = PSFSettings(method="radial", radial_annuli=1000, sweep_samples=21, psi_step=step)
        psf, outside, stats = PSFEngine(optic, settings=st, device=device).entries(
            sp, [1.5, 3.0, 9.0], rng_, pitch_um=6.45, window_px=32)
        out[step] = (psf * (1 - outside)[..., None, None], stats["propagations"])
    assert out[0.8][1] < out[0.0][1] / 2
    a, b = out[0.8][0], out[0.0][0]
    rel = np.sqrt(((a - b) ** 2).sum(axis=(-2, -1)) / (b**2).sum(axis=(-2, -1)))
    assert rel.max() < 1e-3, rel


def test_sweep_nodes_quadrature():
    """Cubic taps times the constant-velocity density d^2: they sum to 1 and the time-averaged
    sensor position is the middle of the sweep; the grid does not depend on the depth."""
    for u in (math.inf, 1500.0, 9000.0):
        j, w, d = sweep_nodes(u, (50.75, 51.25), 10)
        assert w.sum() == pytest.approx(1.0)
        assert np.dot(w, d) == pytest.approx(51.0, abs=2e-4)
        assert np.all(np.diff(j) == 1) and np.all(w > -0.05 * w.max())  # the cubic taps: small lobes past the ends
    j, w, d = sweep_nodes(math.inf, (50.75, 51.25), 10)
    assert list(j) == list(range(-1, 12)) and d[1] == pytest.approx(51.25) and d[-2] == pytest.approx(50.75)


# -- kernels against numpy float64 (the shared path) -------------------------------------------
@pytest.mark.oclgrind
def test_chirp_factors_kernel(device):
    N, MF = 7, 5
    rng = np.random.default_rng(3)
    D = rng.standard_normal((N, MF)) + 1j * rng.standard_normal((N, MF))
    c = np.exp(1j * rng.uniform(0, 2 * np.pi, N))
    Bx = cla.empty(device.queue, (N, MF), np.complex64)
    ByT = cla.empty(device.queue, (MF, N), np.complex64)
    kernels(device).get("chirp_factors")((MF, N), None, cla.to_device(device.queue, D.astype(np.complex64)),
                                         cla.to_device(device.queue, c.astype(np.complex64)), Bx, ByT, N, MF)
    np.testing.assert_allclose(Bx.get(), c[:, None] * D, atol=1e-5)
    np.testing.assert_allclose(ByT.get(), (c[:, None] * D).T, atol=1e-5)


@pytest.mark.oclgrind
def test_chirp_pad_kernel(device):
    """P = t c[i] c[j] on the N x N block, zero elsewhere of NF x NF (the old contents overwritten)."""
    N, NF = 5, 8
    rng = np.random.default_rng(5)
    t = rng.standard_normal((N, N)) + 1j * rng.standard_normal((N, N))
    c = np.exp(1j * rng.uniform(0, 2 * np.pi, N))
    P = cla.to_device(device.queue, np.full((NF, NF), 3 + 3j, np.complex64))
    kernels(device).get("chirp_pad")((NF, NF), None, cla.to_device(device.queue, t.astype(np.complex64)),
                                     cla.to_device(device.queue, c.astype(np.complex64)), P, N, NF)
    ref = np.zeros((NF, NF), complex)
    ref[:N, :N] = t * c[None, :] * c[:, None]
    np.testing.assert_allclose(P.get(), ref, atol=1e-5)


def _locate_gl(u, M, OS, pad, g):
    """numpy twin of propagate.cl's locate (WRAP = 0): the node below u on the padded GL grid."""
    fJ = np.floor(u + 0.5)
    v = 2 * (u - fJ)
    J = fJ.astype(int) + M // 2 + pad
    k = (g[None, :] <= v[:, None]).sum(axis=1)
    lo_pos = np.where(k == 0, g[-1] - 2, g[np.maximum(k - 1, 0)])
    hi_pos = np.where(k == OS, g[0] + 2, g[np.minimum(k, OS - 1)])
    n = J * OS + k - 1
    return n, (v - lo_pos) / (hi_pos - lo_pos)


def _reads(G, n, t, wrap):
    MF = G.shape[0]
    a, b = (n % MF, (n + 1) % MF) if wrap else (n, n + 1)
    if not wrap:
        Gp = np.pad(G, 1)  # zero outside the grid
        a, b, G = a + 1, b + 1, Gp
    rows = (1 - t)[:, None] * G[a] + t[:, None] * G[b]
    return (1 - t)[None, :] * rows[:, a] + t[None, :] * rows[:, b]


def _accumulate(device, F, M, OS, Fn, pad, s, wrap, C=1, D=1, k=0, w=(1.0,), woff=0, start=0.0):
    from focalsweep.psf.propagate import pixel_rule

    g, om = pixel_rule(OS)
    out = cla.to_device(device.queue, np.full((C, D, M, M), start, np.float32))
    wbuf = cla.to_device(device.queue, np.array(w, np.float32))
    nodes = cla.to_device(device.queue, np.concatenate([g, om]).astype(np.float32))
    Fd = cla.to_device(device.queue, F.astype(np.complex64))
    inten = cla.to_device(device.queue, np.zeros(F.size, np.float32))
    kernels(device).get("intensity")((F.size,), None, Fd, inten)  # |F|^2 once per field
    np.testing.assert_allclose(inten.get().reshape(F.shape), np.abs(F) ** 2, rtol=1e-6)
    R = cla.to_device(device.queue, np.zeros(Fn * M, np.float32))
    li = cla.to_device(device.queue, np.zeros(M * OS, np.int32))
    lt = cla.to_device(device.queue, np.zeros(M * OS, np.float32))
    kn = functools.partial(kernels(device).get, WRAP=int(wrap), ACC_OS=OS)
    kn("pixel_locate")((M * OS,), None, li=li, lt=lt, M=M, PAD=pad, s=s, node=nodes)
    kn("pixel_rows")((M, Fn), None, I=inten, R=R, li=li, lt=lt, M=M, MF=Fn, node=nodes)
    kn("accumulate_scaled")((M, M), None, R=R, out=out, li=li, lt=lt, M=M, MF=Fn, base=k * M * M, cstride=D * M * M,
                            C=C, w=wbuf, woff=woff, node=nodes)
    u = ((np.arange(M)[:, None] - M // 2) + 0.5 * g[None, :]).ravel() * s  # read positions, pixels (x s)
    return out.get(), u, om


@pytest.mark.oclgrind
def test_accumulate_scaled_wrap_kernel(device):
    """WRAP = 1: F is a whole periodic FFT with x = 0 at index 0 (s = FFT samples per pixel);
    negative positions wrap around; each pixel sums its Gauss-Legendre reads times the weights."""
    M, OS, NF, s = 4, 3, 16, 1.8
    rng = np.random.default_rng(6)
    F = rng.standard_normal((NF, NF)) + 1j * rng.standard_normal((NF, NF))
    got, u, om = _accumulate(device, F, M, OS, NF, 0, s, True, w=(2.0,))
    n = np.floor(u).astype(int)
    Gi = _reads(np.abs(F) ** 2, n, u - n, True)
    ref = np.einsum("iajb,a,b->ij", Gi.reshape(M, OS, M, OS), om, om)
    np.testing.assert_allclose(got[0, 0], 2.0 * ref, rtol=2e-5)


@pytest.mark.oclgrind
def test_accumulate_scaled_kernel(device):
    """WRAP = 0: the field at the Gauss-Legendre nodes of the padded window; a read at s = 1 is the
    rule itself (the nodes' own samples), a magnified read interpolates between neighbouring nodes
    (across pixel borders too); five channels at once, weights from a buffer at an offset."""
    from focalsweep.psf.propagate import pixel_rule

    M, OS, pad, C, D = 5, 3, 2, 5, 2
    MF = (M + 2 * pad) * OS
    rng = np.random.default_rng(4)
    F = rng.standard_normal((MF, MF)) + 1j * rng.standard_normal((MF, MF))
    G = np.abs(F) ** 2
    g, om = pixel_rule(OS)
    w = (0.5, 2.0, 3.0, 0.25, 7.0)
    for s in (1.004, 0.93):
        got, u, _ = _accumulate(device, F, M, OS, MF, pad, s, False, C=C, D=D, k=1, w=(9.0,) * C + w, woff=C, start=1.0)
        n, t = _locate_gl(u, M, OS, pad, g)
        ref = np.einsum("iajb,a,b->ij", _reads(G, n, t, False).reshape(M, OS, M, OS), om, om)
        for ch in range(C):
            np.testing.assert_allclose(got[ch, 1], 1 + w[ch] * ref, rtol=2e-5)
            np.testing.assert_array_equal(got[ch, 0], 1.0)
    got, _, _ = _accumulate(device, F, M, OS, MF, pad, 1.0, False)
    inner = G[pad * OS:(pad + M) * OS, pad * OS:(pad + M) * OS].reshape(M, OS, M, OS)
    np.testing.assert_allclose(got[0, 0], np.einsum("iajb,a,b->ij", inner, om, om), rtol=2e-5)


# -- kernels against numpy float64 -----------------------------------------------------------
@pytest.mark.oclgrind
def test_pupil_average_kernel(device):
    N, S, R = 6, 3, 1.0
    ns = N * S
    rng = np.random.default_rng(0)
    phase = rng.uniform(0, 2 * np.pi, (ns, ns)).astype(np.float32)
    ds = 2 * R / ns
    xs = (np.arange(ns) + 0.5) * ds - R
    X, Y = np.meshgrid(xs, xs)
    ref = (np.exp(1j * phase.astype(np.float64)) * (X**2 + Y**2 <= R * R)).reshape(N, S, N, S).mean(axis=(1, 3))
    t = cla.empty(device.queue, (N, N), np.complex64)
    kernels(device).get("pupil_average")((N, N), None, phase=cla.to_device(device.queue, phase), t=t, N=N, S=S, ds=ds,
                                         half_width=R, R2=R * R)
    np.testing.assert_allclose(t.get(), ref, atol=2e-6)


def _numpy_pupil(optic, lam_nm, d_mm, N, S):
    """The area-averaged pupil in float64 numpy from the optic's own phase, sub-sample by sub-sample."""
    R = optic.aperture_radius_mm
    ns = N * S
    xs = (np.arange(ns) + 0.5) * (2 * R / ns) - R
    X, Y = np.meshgrid(xs, xs)
    r2 = X * X + Y * Y
    ph = optic.phase_rad(X, Y, lam_nm) + 2 * np.pi / (lam_nm * 1e-6) * r2 / (np.sqrt(r2 + d_mm**2) + d_mm)
    return (np.exp(1j * ph) * (r2 <= R * R)).reshape(N, S, N, S).mean(axis=(1, 3))


@pytest.mark.parametrize("optic", [IdealLens(50.0, 8.0), DOEOptic(tri_focal()), DOEOptic(novem_focal()),
                                   DOEOptic(novem_focal(sector_twist_deg=45.0, levels=8, phase_order=1))],
                         ids=["ideal", "tri-focal", "novem-focal", "novem-twist45-8levels"])
@pytest.mark.oclgrind
@pytest.mark.parametrize("N,S", [(64, 3), (128, 4), (256, 1), (60, 2)])  # 60: pupil_ideal one sample per work-item
def test_pupil_synth_kernel(device, optic, N, S):
    """The device synthesis of the built-in optics (every level, ring and sector edge decided on
    integer radii; the non-paraxial remainder to second order per sample) against the float64
    numpy average of the optic's phase: below 1e-5 of the field (float32), the rim and every
    edge included."""
    from focalsweep.psf.pupil import Pupils

    if device.info.is_simulator and N * S >= 256:  # CI's time: the simulator checks code paths, not sizes
        if S % 2 == 0:
            pytest.skip("on a simulator the even sub-sample counts' code paths are (60, 2)'s")
        N = 128 // S  # the same code paths (the sub-sample count decides them) on a smaller grid; below 64
        # samples the per-sample second-order phase remainder alone exceeds the 1e-5 asserted here
    pupils = Pupils(optic, PSFSettings(method="2d", pupil_n=N, subsamples=S), device)
    assert pupils.layout is not None
    keep = np.ones((N, N), bool)
    if not device.info.fp64 and getattr(optic, "design", None) and optic.design.fusion.sector_twist_deg % 90 == 45:
        # without double precision, a sub-sample exactly on a 45-degree sector edge (the diagonals)
        # may fall on the other side than the float64 host puts it: those samples are not compared
        keep[np.eye(N, dtype=bool) | np.eye(N, dtype=bool)[::-1]] = False
    for lam in (460.0, 551.3):
        got = pupils.pupil(lam, 50.9).get()[keep]
        ref = _numpy_pupil(optic, lam, 50.9, N, S)[keep]
        assert np.linalg.norm(got - ref) / np.linalg.norm(ref) < 1e-5
        assert np.abs(got - ref).max() < 2e-5


@pytest.mark.parametrize("N,S", [(64, 3), (50, 4), (33, 2), (16, 1)])
def test_rim_samples_are_exactly_those_the_rim_crosses(N, S):
    """pupil_ideal sums the samples wholly inside the rim in O(1) and leaves the rest to
    pupil_synth's loop: the host's list is every sample with sub-samples on both sides of the rim."""
    from focalsweep.psf.pupil import rim_samples

    ns = N * S
    mx = 2 * np.arange(ns) + 1 - ns
    inside = (mx[None, :] ** 2 + mx[:, None] ** 2 <= ns * ns).reshape(N, S, N, S).sum(axis=(1, 3))
    assert set(rim_samples(N, S)) == set(np.flatnonzero(((inside > 0) & (inside < S * S)).ravel()))


def test_pupils_of_a_registered_scheme_come_from_host_phases(device):
    """A fusion scheme registered from Python is unknown to the kernel: its pupils are averaged from
    phases computed on the host, and agree with the same numpy average."""
    from focalsweep.optics.doe import Focus, LensDesign
    from focalsweep.optics.fusion import Fusion, register_scheme
    from focalsweep.psf.pupil import Pupils

    register_scheme("halves-test", lambda fusion, rho, theta: (theta > 0).astype(np.int64))
    design = LensDesign("halves", (Focus(49.5, 550.0), Focus(50.5, 550.0)), Fusion("halves-test", n_rings=1, n_sectors=2))
    pupils = Pupils(DOEOptic(design), PSFSettings(method="2d", pupil_n=64, subsamples=2), device)
    assert pupils.layout is None
    got = pupils.pupil(550.0, 51.0).get()
    np.testing.assert_allclose(got, _numpy_pupil(DOEOptic(design), 550.0, 51.0, 64, 2), atol=2e-5)


@pytest.mark.oclgrind
@pytest.mark.parametrize("shape", [(5, 7, 3), (33, 17, 40), (16, 16, 16)])
@pytest.mark.parametrize("cap", [None, "256", "128", "64"])
def test_cgemm_kernel(device, shape, cap, monkeypatch):
    """The tiled complex GEMM against numpy, at the tile the work-group limit allows (uncapped,
    and capped at 256 / 128 / 64 work-items: tiles 16, 8, 8)."""
    from focalsweep.psf.transforms import Gemm

    if cap:
        monkeypatch.setenv("FOCALSWEEP_MAX_WORK_GROUP", cap)
    M, N, K = shape
    rng = np.random.default_rng(1)
    A = (rng.standard_normal((M, K)) + 1j * rng.standard_normal((M, K)))
    B = (rng.standard_normal((K, N)) + 1j * rng.standard_normal((K, N)))
    C = cla.empty(device.queue, (M, N), np.complex64)
    g = Gemm(device, "opencl")
    assert g.tile ** 2 <= int(cap or 1 << 30) and (cap is None or g.tile == (16 if cap == "256" else 8))
    g(cla.to_device(device.queue, A.astype(np.complex64)), cla.to_device(device.queue, B.astype(np.complex64)), C)
    np.testing.assert_allclose(C.get(), A @ B, atol=1e-5 * np.sqrt(K) * 4)


# -- the paper's claims and the settings ------------------------------------------------------
def test_multifocal_sweep_varies_less_with_depth_than_single_focus():
    """Fig. 2: over 1.5-9 m the tri-focal lens with a 0.5 mm sweep varies less than one Fresnel
    lens with the same sweep."""
    depths = [1.5, 2.2, 3.5, 5.5, 9.0]
    st = PSFSettings(method="radial", radial_annuli=1500, sweep_samples=7, oversample=2)
    kw = dict(pitch_um=6.45, window_px=48)
    out = {}
    for name, design in (("tri", tri_focal()), ("single", single_fresnel(50.0, 550.0))):
        eng = PSFEngine(DOEOptic(design), settings=st)
        out[name] = np.stack([eng.entry(MONO, d, (50.75, 51.25), **kw).psf for d in depths])
    # measured: 0.53 against 0.95
    assert depth_variation(out["tri"]) < 0.7 * depth_variation(out["single"])
    assert 0 < mtf50(out["tri"][2]) <= 0.5 and 0 < min_otf(out["tri"][2], 0.25) < 1


def test_sweep_positions_and_errors():
    d, w = sweep_positions((50.75, 51.25), 5)
    np.testing.assert_allclose(d, 50.75 + (np.arange(5) + 0.5) * 0.1)
    assert w.sum() == pytest.approx(1.0)
    with pytest.raises(ConfigError, match="START <= END"):
        sweep_positions((51.0, 50.0), 3)


def test_sampling_check_refuses_coarse_pupils():
    optic = DOEOptic(tri_focal())
    with pytest.raises(ConfigError, match="pupil sampling"):
        check_sampling(optic, PSFSettings(method="2d", pupil_n=16), MONO, [0.2], (50.75, 51.25), 64, 6.45, "2d")
    notes = check_sampling(optic, PSFSettings(method="2d", pupil_n=512, subsamples=1), MONO, [2.0], (50.75, 51.25), 64, 6.45, "2d")
    assert any("do not resolve" in n for n in notes)


def test_radial_refused_for_sectors():
    from focalsweep.optics.designs import novem_focal

    with pytest.raises(ConfigError, match="not rotationally symmetric"):
        PSFEngine(DOEOptic(novem_focal()), settings=PSFSettings(method="radial"))


def test_spectra():
    s = channel_spectra("rgb", "narrowband", 7)
    assert [c.channel for c in s] == ["r", "g", "b"]
    for c, centre in zip(s, (640, 550, 460)):
        assert sum(c.weights) == pytest.approx(1.0)
        assert np.dot(c.wavelengths_nm, c.weights) == pytest.approx(centre, abs=1e-6)
    b = channel_spectra("g", "broadband", 31)[0]
    assert min(b.wavelengths_nm) > 400 and max(b.wavelengths_nm) < 700
    with pytest.raises(ConfigError):
        channel_spectra("x")


def test_spectra_carry_their_fine_density():
    """The fine grid holds the same density: weights sum to 1, its mean is the channel centre, every
    fine sample lies in the support, and bare samples are lines (no fine grid)."""
    for c, centre in zip(channel_spectra("rgb", "narrowband", 3), (640, 550, 460)):
        assert c.continuous and sum(c.fine_weights) == pytest.approx(1.0)
        assert np.dot(c.fine_nm, c.fine_weights) == pytest.approx(centre, abs=1e-6)
        assert min(c.fine_nm) > centre - 15 and max(c.fine_nm) < centre + 15
        assert np.diff(c.fine_nm).max() <= 0.1 + 1e-9
    assert not MONO.continuous


def _swept(optic, spectrum, depths, settings, device, window):
    psf, out, st = PSFEngine(optic, settings=settings, device=device).entries(
        [spectrum], depths, (50.75, 51.25), pitch_um=6.45, window_px=window)
    return psf[0] * (1 - out[0])[:, None, None], st


@pytest.mark.parametrize("lens, method, window, ch", [("tri-focal", "radial", 96, "g"), ("tri-focal", "radial", 96, "b"),
                                                      ("novem-focal", "2d", 32, "g")])
@pytest.mark.slow
def test_folded_spectrum_matches_a_dense_line_spectrum(device, lens, method, window, ch):
    """Folding each bin's fine spectrum into the psi grid (a diffractive lens's wavelength is a
    defocus) against a brute-force spectrum of 61 lines 0.5 nm apart, each propagated: 3 folded
    bins within 0.3 % relative L2 (measured 0.02-0.1 % on the tri-focal lens at 1.5-9 m, radial;
    0.05-0.15 % on the novem-focal lens, 2D), while 5 unfolded lines (the previous default) are more
    than 1 % off (measured 1.0-6.5 % tri-focal, 6-16 % novem-focal): a line puts its bin's whole
    chromatic focal shift in one place."""
    from focalsweep.psf.optic import resolve_optic

    optic = resolve_optic(lens)
    base = PSFSettings(method=method, pupil_n=256, subsamples=2, allow_coarse=True, oversample=3)
    ref, _ = _swept(optic, channel_spectra(ch, "narrowband", 61)[0], [9.0], replace(base, fold_spectrum=False), device, window)
    folded, st = _swept(optic, channel_spectra(ch, "narrowband", 3)[0], [9.0], base, device, window)
    lines, _ = _swept(optic, channel_spectra(ch, "narrowband", 5)[0], [9.0], replace(base, fold_spectrum=False), device, window)
    err = np.linalg.norm(folded - ref) / np.linalg.norm(ref)
    old = np.linalg.norm(lines - ref) / np.linalg.norm(ref)
    assert st["folded"] and st["wavelengths"] == 3
    assert err < 3e-3 and old > 1e-2, (err, old)


def test_fold_efficiency_gives_each_order_its_own_wavelengths_efficiency(device):
    """Bayer-like bins of 100 nm keep their centre's order efficiencies across the bin: the
    tri-focal lens's blue kernel comes out about 15 % too dark against a dense (21-bin) reference.
    ``fold_efficiency`` (psf/spectral.py) gives each order its own wavelength's efficiency by the
    order model: blue within 3 % and red, green within 1 % at 3 bins; the default preset's 9
    Bayer-like bins with it hold every channel within 1 % (bench/results/broadband-tri-focal.md
    has the rows over 1.5-9 m). Narrowband channels are never corrected."""
    from focalsweep.psf.optic import resolve_optic
    from focalsweep.psf.settings import preset
    from focalsweep.psf.spectral import broad_spectrum

    optic = resolve_optic("tri-focal")
    base = PSFSettings(method="radial", radial_annuli=1000, subsamples=2)

    def kern(n, **kw):
        psf, out, _ = PSFEngine(optic, settings=replace(base, broadband_samples=n, **kw), device=device).entries(
            channel_spectra("rgb", "broadband", n), [3.0], (50.75, 51.25), pitch_um=6.45, window_px=48)
        return psf[:, 0] * (1 - out[:, 0])[:, None, None]

    ref = kern(21, fold_efficiency=False)
    rel = lambda k: np.linalg.norm(k - ref, axis=(-2, -1)) / np.linalg.norm(ref, axis=(-2, -1))  # noqa: E731
    off, on = rel(kern(3, fold_efficiency=False)), rel(kern(3))
    assert off[2] > 0.08 and on[2] < 0.03 and (on[:2] < 0.01).all(), (off, on)
    dflt = rel(kern(preset("default").samples_for("broadband")))
    assert (dflt < 0.01).all(), dflt
    off9 = rel(kern(9, fold_efficiency=False))  # 9 bins of 33 nm: corrected too (until 2026-12-25 only bins > 40 nm were)
    assert dflt[2] < 0.8 * off9[2], (dflt, off9)
    assert preset("default").fold_efficiency and preset("default").samples_for("broadband") == 9
    assert preset("default").samples_for("narrowband") == 3 and preset("default", wavelength_samples=9).samples_for("broadband") == 9
    assert not any(broad_spectrum(s) for n in (1, 3) for s in channel_spectra("rgb", "narrowband", n))
    assert all(broad_spectrum(s) for n in (3, 9, 21) for s in channel_spectra("rgb", "broadband", n))


def test_equivalent_psi_is_the_same_pupil_phase():
    """A diffractive lens at (psi, lambda) and at (psi lambda_i / lambda, lambda_i) has the same
    paraxial pupil phase pi r^2 (psi - P(lambda)) / lambda with P = lambda / (lambda_0 f); an
    achromatic lens keeps its power."""
    doe, ideal = DOEOptic(single_fresnel()), IdealLens(50.0, 8.0)
    psi, lam, lam_i, lam0, f = 1 / 51.0 + 1 / 3000.0, 556.0, 550.0, 550.0, 50.0

    def phase(p, P, lm):
        return (p - P) / lm

    assert phase(doe.equivalent_psi(psi, lam, lam_i), lam_i / (lam0 * f), lam_i) == pytest.approx(phase(psi, lam / (lam0 * f), lam))
    assert phase(ideal.equivalent_psi(psi, lam, lam_i), 1 / f, lam_i) == pytest.approx(phase(psi, 1 / f, lam))


@pytest.mark.oclgrind
@pytest.mark.parametrize("lens", ["novem-focal", "tri-focal"])
def test_2d_engine_matches_the_numpy_float64_model(device, lens):
    """One static (lambda, u, d) entry of the 2D path against psf/reference.py's plain numpy
    float64 model (exact spheres inside the sub-sample average, matrix DFT, bins). At u = inf the
    models are the same (float32 against float64). For a finite u the engine applies the object-side
    defocus as a chirp at the pupil samples, after the sub-sample average: measured 1.5e-2 / 5e-3
    (novem / tri) at N = 128 and 7.6e-4 / 3.5e-4 at N = 512, falling as about 1/N^2. On a
    simulator (Oclgrind: the kernels' memory and race checks) only the u = inf entry runs, at N = 128
    (the finite u passes the same kernels another chirp); the convergence is the physics, checked on
    every real device (1 min 50 s a lens under Oclgrind's every check)."""
    from focalsweep.psf.optic import resolve_optic
    from focalsweep.psf.reference import numpy_psf

    optic = resolve_optic(lens)

    def rel(N, u_mm):
        st = PSFSettings(method="2d", pupil_n=N, subsamples=2, allow_coarse=True, oversample=2, sweep_samples=1)
        e = PSFEngine(optic, settings=st, device=device).entry(MONO, u_mm / 1e3, 51.0, pitch_um=6.45, window_px=16)
        ref = numpy_psf(optic, 550.0, u_mm, 51.0, N, 2, 16, 2, 6.45)
        return np.linalg.norm(e.psf - ref) / np.linalg.norm(ref)

    assert rel(128, math.inf) < 1e-5
    if device.info.is_simulator:  # the finite u runs the same kernels with another chirp (CI's time)
        return
    coarse = rel(128, 2000.0)
    assert coarse < 3e-2, coarse
    fine = rel(512, 2000.0)
    assert fine < 1e-3 and fine < coarse / 8, (coarse, fine)


def test_defocused_blur_against_the_geometric_disk():
    """The transverse mapping is paraxial (a Fresnel kernel with the exact spherical phases): a
    ray through the aperture at r lands at d r (1/sqrt(r^2+f^2) - 1/sqrt(r^2+d^2)) rather than at
    the geometric r (d/f - 1). The documented bound, measured here on an f/6.25 ideal lens at
    d = 51.25 mm (14 waves of defocus): the blur is 1.7 % (mean radius) / 1.8 % (radius holding
    90 % of the light) smaller than the geometric disk; this test keeps it within 2.5 %, smaller."""
    f, D, d = 50.0, 8.0, 51.25
    W, pitch = 256, 1.0
    e = PSFEngine(IdealLens(f, D), settings=PSFSettings(method="radial", radial_annuli=4000)).entry(
        MONO, math.inf, d, pitch_um=pitch, window_px=W)
    y, x = np.indices(e.psf.shape) - W // 2
    r = np.hypot(x, y) * pitch * 1e-3
    order = np.argsort(r.ravel())
    ee = np.cumsum(e.psf.ravel()[order]) * (1 - e.energy_outside)
    r90 = np.interp(0.9, ee, r.ravel()[order])
    geo90 = math.sqrt(0.9) * D / 2 * (d / f - 1)
    mean_r = (e.psf * r).sum()
    geo_mean = (2 / 3) * D / 2 * (d / f - 1)  # a uniform disk's mean radius
    for got, geo in ((r90, geo90), (mean_r, geo_mean)):
        assert -0.025 < got / geo - 1 < 0, (got, geo)


def test_transform_rates_are_measured_on_the_device_and_cached(device, monkeypatch, tmp_path):
    """The transform choice weighs rates measured on the device it runs on (one 512 x 512 x 256
    complex product and one 512^2 FFT), cached per device; the same rates give the same choice."""
    from focalsweep.psf.propagate import choose_transform, device_rates
    from focalsweep.psf.transforms import Gemm

    monkeypatch.setenv("FOCALSWEEP_CACHE_DIR", str(tmp_path))
    g = Gemm(device, "auto")
    r = device_rates(device, g)
    assert r["gemm"] > 1e8 and r["fft"] > 1e8 and r["fft_backend"]
    assert (tmp_path / "psf-rates.json").is_file()
    from focalsweep.runtime import fft_choice as fftmod

    def no_timing(*a, **k):
        raise AssertionError("timed again")

    monkeypatch.setattr(fftmod, "time_backend", no_timing)  # a second call reads the cache
    assert device_rates(device, g) == r
    st = PSFSettings(method="2d", pupil_n=512, transform="auto", tolerance=3e-2)
    slow_gemm = {"gemm": 1e6, "fft": 1e12}
    assert choose_transform(st, 4.0, 550.0, 51.0, 6.45, 32, 3, slow_gemm)[0] == "fft"
    assert choose_transform(st, 4.0, 550.0, 51.0, 6.45, 256, 3, {"gemm": 1e15, "fft": 1e6})[0] == "mft"


@pytest.mark.parametrize("L,n0,nodes,j0", [(40, 20, 3, -11), (37, 18, 1, -11), (64, 20, 4, -11), (40, 20, 2, 3),
                                           (40, 20, 2, -40)])
def test_pixel_grid_dft_is_the_matrix_product(L, n0, nodes, j0):
    """PixelGridDFT (the coarse grid's DFT onto pixel x node samples as folds, twiddles and K-point
    FFTs) against the matrix product with the factor exp(-2 pi i (m - n0)(j + g/2) / K) / Phi in
    float64: one side, and both sides of a square grid, to float32 rounding; L from under one
    period of K to over two (the fold's blocks), pixels on both sides of the centre, on one side
    only, and more than a period away."""
    from focalsweep.psf.propagate import pixel_rule
    from focalsweep.psf.transforms import PixelGridDFT

    rng = np.random.default_rng(5)
    K = 30
    j = np.arange(j0, j0 + 24)
    g, _ = pixel_rule(nodes)
    u = ((j[:, None] + 0.5 * g[None, :]) / K).ravel()
    D = np.exp(-2j * np.pi * np.outer(np.arange(L) - n0, u))
    inv_phi = 1 + 0.1 * rng.random(len(u))
    U = rng.standard_normal((L, L)) + 1j * rng.standard_normal((L, L))
    pg = PixelGridDFT(j, g, K, np.complex64)
    one = pg.side(U.astype(np.complex64), n0)
    assert np.linalg.norm(one - U @ D) / np.linalg.norm(U @ D) < 2e-6
    out = np.empty((len(u), len(u)), np.complex64)
    pg.product(U.astype(np.complex64), n0, inv_phi.astype(np.float32), out)
    ref = (D.T @ U @ D) * np.outer(inv_phi, inv_phi)
    assert np.linalg.norm(out - ref) / np.linalg.norm(ref) < 2e-6
    with pytest.raises(ConfigError, match="do not fit one period"):
        PixelGridDFT(np.arange(-20, 20), g, K, np.complex64)
    with pytest.raises(ConfigError, match="consecutive"):
        PixelGridDFT(np.arange(-10, 10, 2), g, K, np.complex64)
