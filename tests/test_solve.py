"""Solver behaviour and the hard cases that must stay numerically stable."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal as ss
from skimage import data

from focalsweep.errors import ConfigError
from focalsweep.solve import Solver, deconvolve, deconvolve_tiled
from focalsweep.solve.checks import InputError
from focalsweep.workloads import disk

pytestmark = [pytest.mark.device_matrix]

RNG = np.random.default_rng(11)


@pytest.fixture(autouse=True)
def _host_fft(monkeypatch, device):
    """The FFT choice is tested in test_fft.py; here it would re-measure every backend for each
    new image size, so CPU runs use the host backend directly."""
    if device.info.is_cpu:
        monkeypatch.setenv("FOCALSWEEP_FFT", "host")


def box(n):
    return np.full((n, n), 1.0 / n**2)


def psnr(a, b):
    return 10 * np.log10(1.0 / np.mean((np.asarray(a, float) - b) ** 2))


def capture(img, psf, sigma=0.005, seed=0):
    """Realistic capture: linear blur of a larger scene, cropped ('valid'): not periodic."""
    r = psf.shape[0] // 2
    rng = np.random.default_rng(seed)
    if img.ndim == 2:
        blurred = ss.fftconvolve(img, psf, mode="valid")
        gt = img[r:-r, r:-r]
    else:
        blurred = np.stack([ss.fftconvolve(img[..., c], psf, mode="valid") for c in range(img.shape[-1])], -1)
        gt = img[r:-r, r:-r]
    return blurred + sigma * rng.standard_normal(blurred.shape), gt


@pytest.fixture(scope="module")
def gray():
    return data.camera()[::4, ::4].astype(np.float64) / 255  # 128 x 128


@pytest.fixture(scope="module")
def rgb():
    return data.astronaut()[::4, ::4].astype(np.float64) / 255  # 128 x 128 x 3


# -- it works ---------------------------------------------------------------------------------
def test_tv_improves_psnr(gray, device):
    b, gt = capture(gray, disk(3))
    out = deconvolve(b, disk(3), device=device)
    assert out.shape == b.shape
    assert psnr(out, gt) > psnr(np.clip(b, 0, 1), gt) + 3


def test_cross_channel_helps_when_channel_psfs_differ(rgb, device):
    P = [np.pad(p, (((9 - p.shape[0]) // 2,) * 2,) * 2) for p in (disk(4), disk(1), box(7))]
    caps = [capture(rgb[..., c], P[c], seed=c) for c in range(3)]
    b = np.stack([c[0] for c in caps], -1)
    gt = np.stack([c[1] for c in caps], -1)
    tv = deconvolve(b, P, channel_axis=-1, reference="none", device=device)
    cross = deconvolve(b, P, channel_axis=-1, reference="all", device=device)
    green = deconvolve(b, P, channel_axis=-1, reference="g", device=device)
    assert psnr(cross, gt) > psnr(tv, gt) + 0.2
    assert psnr(green, gt) > psnr(tv, gt)


def test_boundary_band_within_1db_of_interior(device):
    img = data.grass().astype(np.float64) / 255  # a stationary texture: border and interior alike
    psf = disk(6)
    b, gt = capture(img, psf, seed=3)
    out = deconvolve(b, psf, device=device)
    band = psf.shape[0]
    m = np.zeros(gt.shape, bool)
    m[:band] = m[-band:] = True
    m[:, :band] = m[:, -band:] = True
    p_border = 10 * np.log10(1 / np.mean((gt - out)[m] ** 2))
    p_inner = 10 * np.log10(1 / np.mean((gt - out)[~m] ** 2))
    assert p_inner - p_border < 1.0, (p_border, p_inner)
    # and a periodic solve (mirror model without taper) is measurably worse at the border
    periodic = deconvolve(b, psf, device=device, boundary="mirror", taper=False)
    assert 10 * np.log10(1 / np.mean((gt - periodic)[m] ** 2)) < p_border - 1


def test_channel_axis_and_dtype(rgb, device):
    b, _ = capture(rgb, disk(2))
    b32 = b.astype(np.float32)
    out = deconvolve(b32, disk(2), channel_axis=-1, device=device, iterations_tv=5, iterations_cross=5)
    assert out.dtype == np.float32 and out.shape == b.shape
    first = np.moveaxis(b32, -1, 0)
    out0 = deconvolve(first, disk(2), channel_axis=0, device=device, iterations_tv=5, iterations_cross=5)
    assert out0.shape == first.shape
    np.testing.assert_allclose(np.moveaxis(out0, 0, -1), out, atol=1e-6)
    out64 = deconvolve(b, disk(2), channel_axis=-1, device=device, iterations_tv=5, iterations_cross=5)
    assert out64.dtype == np.float64
    u16 = (np.clip(b[..., 0], 0, 1) * 65535).astype(np.uint16)
    assert deconvolve(u16, disk(2), device=device, iterations_tv=3).dtype == np.float32


def test_channel_axis_required_for_3d(rgb, device):
    with pytest.raises(InputError, match="channel_axis"):
        deconvolve(rgb, disk(2), device=device)


@pytest.mark.slow
def test_callback_and_tolerance(gray, device):
    b, _ = capture(gray, disk(2))
    seen = []
    deconvolve(b, disk(2), device=device, iterations_tv=200, tol=1e-3, check_every=5,
               callback=lambda k, res, t: seen.append((k, res["rel_change"], t)))
    assert seen and seen[-1][1] < 1e-3 and seen[-1][0] < 200
    assert all(k % 5 == 0 for k, _, _ in seen[:-1])
    assert all(t2 >= t1 for (_, _, t1), (_, _, t2) in zip(seen, seen[1:]))


@pytest.mark.parametrize("boundary", ["unknown", "mirror"])
def test_warm_solver_gives_each_image_its_cold_solve(rgb, device, boundary):
    """One Solver over several images (buffers, OTF and denominators kept) gives each image what a
    fresh deconvolve gives it: nothing of one image leaks into the next."""
    caps = [capture(np.roll(rgb, 17 * k, axis=1), disk(2), seed=k)[0][:60, :72] for k in range(3)]
    kw = dict(channel_axis=-1, device=device, iterations_tv=8, iterations_cross=6, boundary=boundary)
    sol = Solver(disk(2), caps[0].shape, **kw)
    warm = [sol(c) for c in caps[::-1]][::-1]
    for c, w in zip(caps, warm):
        np.testing.assert_allclose(w, deconvolve(c, disk(2), **kw), atol=1e-6)
    assert sol.images == 3
    with pytest.raises(InputError, match="one Solver per image shape"):
        sol(caps[0][:50])


def test_progress_counts_iterations_without_reductions(rgb, device, monkeypatch):
    """The progress hook sees every iteration of both phases; with no tol and no callback the
    stopping test's reductions never run (they cost a host round trip each)."""
    from focalsweep.solve import engine

    calls = []
    real = engine.reductions

    def counting(dev):
        diff, norm = real(dev)
        return (lambda *a, **k: calls.append(1) or diff(*a, **k)), norm

    monkeypatch.setattr(engine, "reductions", counting)
    b, _ = capture(rgb, disk(2))
    seen = []
    deconvolve(b[:40, :48], disk(2), channel_axis=-1, device=device, iterations_tv=7, iterations_cross=5,
               progress=seen.append)
    assert seen == list(range(1, 13)) and not calls
    deconvolve(b[:40, :48], disk(2), channel_axis=-1, device=device, iterations_tv=7, iterations_cross=5,
               tol=1e-9, check_every=5)
    assert len(calls) == 3  # iterations 5 and 7 (the last) of the first phase, 5 (the last) of the second


def test_tiled_matches_untiled(gray, device):
    """Tiles see their neighbours only through the overlap; the TV solution at a few strong
    edges moves by a few 1e-2 (measured max 0.026-0.034), the image as a whole by ~1e-3."""
    b, gt = capture(gray, disk(3))
    full = deconvolve(b, disk(3), device=device, iterations_tv=30)
    tiled = deconvolve_tiled(b, disk(3), tile=80, overlap=28, device=device, iterations_tv=30)
    assert tiled.shape == full.shape
    assert np.abs(tiled - full).max() < 0.05
    assert np.abs(tiled - full).mean() < 2.5e-3
    assert abs(psnr(tiled, gt) - psnr(full, gt)) < 0.1


def test_tiled_rejects_small_overlap(gray, device):
    with pytest.raises(ConfigError, match="PSF support"):
        deconvolve_tiled(gray, disk(5), tile=64, overlap=5, device=device)


@pytest.mark.slow
def test_float32_matches_float64(gray, device, device64):
    b, _ = capture(gray[:64, :64], disk(2))
    o32 = deconvolve(b, disk(2), device=device, iterations_tv=100, clip=False)
    o64 = deconvolve(b, disk(2), device=device64, iterations_tv=100, clip=False)
    assert np.abs(o32 - o64).max() < 1e-4


def test_an_8_wide_shrink_kernel_that_does_not_build_falls_back_to_1_wide(gray, device, without_vec8_shrink, caplog):
    """A device whose compiler drops the 8-wide variant (INVALID_KERNEL_NAME, as PoCL 3.0 did with
    double8 on an AVX-512 CPU): the engine runs the 1-wide kernel, says so, and gets the same image."""
    from focalsweep.solve import engine

    b, _ = capture(gray[:64, :64], disk(2))
    want = deconvolve(b, disk(2), device=device, iterations_tv=20, iterations_cross=5)
    without_vec8_shrink()
    with caplog.at_level("WARNING", logger="focalsweep.solve"):
        got = deconvolve(b, disk(2), device=device, iterations_tv=20, iterations_cross=5)
    assert np.abs(got - want).max() < 1e-5
    assert "does not build" in caplog.text and "one pixel per work-item" in caplog.text
    assert (device.info.label, device.precision) in engine._NO_VEC8  # later engines skip the attempt
    assert engine.shrink_width(device, 64) == 1


def test_float64_solves_run_one_pixel_per_work_item(device, device64):
    from focalsweep.solve import engine

    assert engine.shrink_width(device, 64) == 8 and engine.shrink_width(device, 63) == 1
    assert engine.shrink_width(device64, 64) == 1


# -- hard cases ---------------------------------------------------------------------------------
@pytest.mark.parametrize("mu", [1e-6, 1e8])
@pytest.mark.parametrize("boundary", ["unknown", "mirror"])
def test_otf_with_exact_zeros(gray, device, mu, boundary):
    psf = box(8)  # its OTF has exact zeros on the padded grid's harmonics
    b, _ = capture(gray, np.pad(psf, ((0, 1), (0, 1))) / 1.0)
    out = deconvolve(b, psf, device=device, mu=mu, boundary=boundary, iterations_tv=30, clip=False)
    assert np.isfinite(out).all()
    assert np.abs(out).max() < 10


@pytest.mark.parametrize("mu", [0.0, -1.0, float("nan"), float("inf")])
def test_nonpositive_mu_is_a_clear_error(gray, device, mu):
    with pytest.raises(ConfigError, match="mu"):
        deconvolve(gray, disk(1), device=device, mu=mu)


def test_alpha_zero_is_a_clear_error(rgb, device):
    with pytest.raises(ConfigError, match="DC term"):
        deconvolve(rgb, disk(1), channel_axis=-1, device=device, alpha=0.0)


@pytest.mark.parametrize("name", ["mu", "alpha", "beta", "gamma"])
@pytest.mark.parametrize("value", [1e-6, 1e8])
def test_parameter_extremes_stay_finite(rgb, device, name, value):
    b, _ = capture(rgb[:48, :48], disk(2))
    out = deconvolve(b, disk(2), channel_axis=-1, device=device, iterations_tv=20, iterations_cross=20,
                     clip=False, **{name: value})
    assert np.isfinite(out).all() and np.abs(out).max() < 10


@pytest.mark.parametrize("kind", ["zero", "constant", "saturated", "pixel"])
def test_degenerate_images(device, kind):
    if kind == "zero":
        img = np.zeros((32, 40))
    elif kind == "constant":
        img = np.full((32, 40), 0.37)
    elif kind == "saturated":
        img = np.clip(RNG.random((32, 40)) * 3, 0, 1)
    else:
        img = np.array([[0.6]])
    out = deconvolve(img, disk(2), device=device, iterations_tv=30, clip=False)
    assert out.shape == img.shape and np.isfinite(out).all()
    if kind == "zero":
        assert np.abs(out).max() < 1e-6
    if kind in ("constant", "pixel"):
        np.testing.assert_allclose(out, img, atol=1e-3)


def _numpy_solve(img, psf, iterations):
    """The float64 numpy reference of the same solve (boundary 'unknown', Eq. 4 only)."""
    from focalsweep.solve.boundary import prepare
    from focalsweep.solve.params import SolverParams
    from focalsweep.solve.reference import solve

    pp = prepare(np.asarray(img, np.float64)[None], psf[None], unknown=True)
    return np.clip(solve(pp, SolverParams().resolved(), reference="none", iterations=(iterations, 0))[0], 0, 1)


def _agree(out, img, psf, iterations):
    ref = _numpy_solve(img, psf, iterations)
    assert np.abs(out - ref).max() < 2e-3, np.abs(out - ref).max()


@pytest.mark.parametrize("shape", [(1, 57), (57, 1), (1, 1), (31, 47), (30, 47)])
def test_odd_thin_and_prime_shapes(device, shape):
    img = RNG.random(shape)
    out = deconvolve(img, disk(2), device=device, iterations_tv=10)
    assert out.shape == shape
    _agree(out, img, disk(2), 10)


@pytest.mark.slow
def test_prime_sized_large_image(device):
    img = RNG.random((1031, 1297)).astype(np.float32)
    out = deconvolve(img, disk(2), device=device, iterations_tv=3)
    assert out.shape == (1031, 1297) and out.dtype == np.float32
    _agree(out, img, disk(2), 3)


def test_psf_larger_than_image(device):
    img = RNG.random((9, 11))
    out = deconvolve(img, disk(12), device=device, iterations_tv=10)
    assert out.shape == img.shape
    _agree(out, img, disk(12), 10)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nonfinite_input_names_count_and_location(gray, device, bad):
    img = gray.copy()
    img[5, 7] = bad
    img[9, 1] = bad
    with pytest.raises(InputError) as exc:
        deconvolve(img, disk(2), device=device)
    assert "2 non-finite" in str(exc.value) and "(5, 7)" in str(exc.value)


def test_psf_checks(gray, device):
    p = disk(2)
    with pytest.warns(UserWarning, match="normalized"):
        deconvolve(gray[:32, :32], p * 3, device=device, iterations_tv=2)
    with pytest.raises(InputError, match="negative"):
        deconvolve(gray, p - 0.01, device=device)
    with pytest.raises(InputError, match="all zero"):
        deconvolve(gray, np.zeros((5, 5)), device=device)
    q = p.copy()
    q[1, 1] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        deconvolve(gray, q, device=device)
    with pytest.raises(InputError, match="PSFs for 3"):
        deconvolve(np.zeros((3, 8, 8)), [p, p], channel_axis=0, device=device)


def test_unknown_options_and_modes(gray, device):
    with pytest.raises(ConfigError, match="unknown solver option"):
        deconvolve(gray, disk(1), device=device, muu=3)
    with pytest.raises(ConfigError, match="boundary"):
        deconvolve(gray, disk(1), device=device, boundary="periodic")
    with pytest.raises(ConfigError, match="reference"):
        deconvolve(np.zeros((3, 8, 8)), disk(1), channel_axis=0, device=device, reference="x")


@pytest.mark.slow
def test_thousand_iterations_no_drift_or_overflow(device):
    img = data.camera()[::8, ::8].astype(np.float64) / 255
    b, gt = capture(img, disk(2))
    seen = []
    out = deconvolve(b, disk(2), device=device, iterations_tv=1000, check_every=100, clip=False,
                     callback=lambda k, res, t: seen.append(res["rel_change"]))
    assert np.isfinite(out).all() and np.abs(out).max() < 2
    # the per-iteration change keeps shrinking (measured 5e-4 at 100 to 5e-5 at 1000): no drift
    assert all(b_ <= a_ * 1.05 for a_, b_ in zip(seen, seen[1:])) and seen[-1] < 1e-4
    o300 = deconvolve(b, disk(2), device=device, iterations_tv=300, clip=False)
    assert abs(psnr(np.clip(out, 0, 1), gt) - psnr(np.clip(o300, 0, 1), gt)) < 0.05


def test_operators_adjoint_and_laplacian_spectrum():
    """D^T is the adjoint of D (dot test, as pylops does), and the spectrum of D^T D used by every
    Fourier-domain update equals the FFT of the 5-point stencil it stands for (not the same
    function on both sides of the end-to-end comparison)."""
    import scipy.fft as sfft

    from focalsweep.solve.operators import grad, grad_adjoint, laplacian_spectrum

    rng = np.random.default_rng(5)
    for H, W in [(7, 10), (16, 16), (9, 5)]:
        x = rng.standard_normal((H, W))
        q = rng.standard_normal((2, H, W))
        assert abs(np.vdot(grad(x), q) - np.vdot(x, grad_adjoint(q))) < 1e-12 * np.abs(x).sum() * np.abs(q).sum()
        stencil = np.zeros((H, W))
        stencil[0, 0] = 4
        stencil[0, 1] = stencil[0, -1] = stencil[1, 0] = stencil[-1, 0] = -1
        np.testing.assert_allclose(laplacian_spectrum((H, W)), sfft.rfft2(stencil).real, atol=1e-12)
        np.testing.assert_allclose(np.abs(sfft.rfft2(stencil).imag), 0, atol=1e-12)
        # and D^T D x through the spectrum equals the operators applied in space
        np.testing.assert_allclose(sfft.irfft2(sfft.rfft2(x) * laplacian_spectrum((H, W)), s=(H, W)),
                                   grad_adjoint(grad(x)), atol=1e-10)


@pytest.mark.slow
@pytest.mark.oclgrind_memory
def test_device_resident_paths_give_the_host_paths_results(device, monkeypatch):
    """FOCALSWEEP_DEVICE_RESIDENT=1: a CPU device runs what a GPU runs (FFT on the device, the
    cgemm kernel, copies instead of maps). A full solve and a 2D PSF entry agree with the host
    path's to the kernels' float32 tolerance."""
    from focalsweep.psf.engine import PSFEngine
    from focalsweep.psf.optic import resolve_optic
    from focalsweep.psf.settings import PSFSettings
    from focalsweep.psf.spectrum import ChannelSpectrum
    from focalsweep.runtime.device import select_device
    from focalsweep.workloads import solve_workload

    cap, _, psfs = solve_workload((40, 48))
    mono = ChannelSpectrum("g", (550.0,), (1.0,))
    st = PSFSettings(method="2d", pupil_n=128, subsamples=2, allow_coarse=True, oversample=2, sweep_samples=1)

    n = 3 if "oclgrind" in device.info.platform_name.lower() else 6  # the simulator checks every iteration alike

    def run(dev):
        x = deconvolve(cap, psfs, channel_axis=-1, device=dev, reference="all", iterations_tv=n, iterations_cross=n)
        e = PSFEngine(resolve_optic("novem-focal"), settings=st, device=dev).entry(mono, 2.0, 51.0, pitch_um=6.45,
                                                                                  window_px=16)
        return x, e.psf

    x0, p0 = run(device)
    monkeypatch.delenv("FOCALSWEEP_FFT", raising=False)  # this module's fixture forces the host FFT
    monkeypatch.setenv("FOCALSWEEP_DEVICE_RESIDENT", "1")
    dev = select_device(device.info.label)
    assert dev.resident and "device-resident" in dev.describe()
    from focalsweep.psf.transforms import Gemm
    from focalsweep.runtime import fft

    assert fft.available_backends(dev)["host"] is not None and Gemm(dev, "auto").kind == "opencl"
    x1, p1 = run(dev)
    assert np.abs(x1 - x0).max() < 2e-4
    assert np.linalg.norm(p1 - p0) / np.linalg.norm(p0) < 1e-4


@pytest.mark.fft_backends
def test_every_fft_backend_solves_the_same_problem(device):
    """The padded grid is fixed by the image and the PSF, not by the FFT backend: reikna (whose
    fast sizes are powers of two) once solved a 40 x 48 image on a 64 x 64 grid where the host FFT
    used 54 x 64, and the two answers differed by 6.5e-3 after 6 + 6 iterations (2e-2 at convergence)."""
    from focalsweep.workloads import solve_workload

    cap, _, psfs = solve_workload((24, 30))
    outs, shapes = {}, set()
    for name, why in fft_available(device).items():
        if why:
            continue
        info: dict = {}
        outs[name] = deconvolve(cap, psfs, channel_axis=-1, device=device, fft=name, reference="all",
                                iterations_tv=4, iterations_cross=4, info=info)
        shapes.add(tuple(info["padded_shape"]))
    assert len(shapes) == 1 and "reikna" in outs
    base = outs.pop("host") if "host" in outs else outs.pop("reikna")
    for name, o in outs.items():
        assert np.abs(o - base).max() < 1e-4, name


def fft_available(device):
    from focalsweep.runtime import fft

    return fft.available_backends(device)


@pytest.mark.parametrize("shape", [(2048, 3072), (4096, 6144), (3000, 4000), (1080, 1920), (1036, 1384), (600, 512),
                                   (40, 48), (7, 5)])
def test_padded_grid_avoids_planes_a_multiple_of_4_kib(shape):
    """plan_padding's grid: 5-smooth, rows a multiple of 8, at least the margin on every side, and
    no plane a multiple of 1024 elements (the solver kernels' twenty planes then share cache sets:
    admm_shrink ran 2x slower on 2160 x 3200, which 2048 x 3072 got before), at most 10 % above
    the smallest such grid."""
    from focalsweep.runtime.fft_sizes import next_smooth
    from focalsweep.solve.boundary import PLANE_ALIGN, plan_padding

    plan = plan_padding(shape, (33, 33))
    H, W = plan.padded
    assert (H * W) % PLANE_ALIGN != 0 and PLANE_ALIGN == 1024
    assert next_smooth(H) == H and W % 8 == 0 and next_smooth(W // 8) == W // 8
    (t, left), (h, w) = plan.offset, shape
    assert t >= 33 and left >= 33 and H - h - t >= 33 and W - w - left >= 33
    H0, W0 = next_smooth(h + 66), 8 * next_smooth(-(-(w + 66) // 8))
    assert H * W <= 1.10 * H0 * W0
    if (H0 * W0) % PLANE_ALIGN:  # the smallest grid is kept where it is not aligned
        assert (H, W) == (H0, W0)


def test_a_solve_without_a_stopping_test_builds_no_reductions(device):
    """The relative change's two reduction kernels (about 0.2 s of a new process's first image:
    pyopencl's mako templates and a build) are built only for a solve that checks it (tol or a
    callback)."""
    cap = np.random.default_rng(0).random((24, 32, 3))
    psfs = [disk(2)] * 3
    dev = device
    dev.memo.pop("admm_reductions", None)  # built again where a later test needs them
    deconvolve(cap, psfs, channel_axis=-1, device=dev, iterations_tv=2, iterations_cross=2)
    assert "admm_reductions" not in dev.memo
    deconvolve(cap, psfs, channel_axis=-1, device=dev, iterations_tv=2, iterations_cross=2, tol=1e-9)
    assert "admm_reductions" in dev.memo


def test_a_solve_leaves_no_host_copies_held_by_its_device_arrays(device):
    """pyopencl keeps each copy's event, and with it the host array, in Array.events until finish():
    the OTF's, the denominators' and the image's host copies (39 bytes per RGB pixel) stayed alive
    for the solver's life. After a solve no engine array holds an event."""
    cap = np.random.default_rng(0).random((40, 48, 3))
    sol = Solver([disk(2)] * 3, cap.shape, channel_axis=-1, device=device, iterations_tv=2, iterations_cross=2)
    sol(cap)
    eng = sol.engine
    arrays = {name: getattr(eng, name) for name in ("img", "ref", "otf", "refs", "wm", "taper", "kx")}
    arrays.update({f"constant {k}": v for k, v in eng._const.items()})
    assert eng._const and all(a is not None for a in arrays.values())
    held = {name: len(a.events) for name, a in arrays.items() if a.events}
    assert not held, held
