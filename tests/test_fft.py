"""Every FFT backend against numpy float64, with a tolerance that grows with size."""

from __future__ import annotations

import numpy as np
import pyopencl.array as cla
import pytest
from conftest import require_or_skip

from focalsweep.errors import FFTError
from focalsweep.runtime import fft, fft_choice
from focalsweep.runtime.typed_kernels import KernelFile

pytestmark = [pytest.mark.device_matrix, pytest.mark.oclgrind_memory]

SHAPES = [(16, 16), (2, 33, 47), (1, 31, 50), (3, 64, 96), (128, 81)]


def _backends(device):
    return [n for n, why in fft.available_backends(device).items() if why is None]


def _tol(shape, dtype):
    eps = np.finfo(np.float32 if np.dtype(dtype) in (np.complex64, np.float32) else np.float64).eps
    n = shape[-1] * shape[-2]
    return 8 * eps * max(1.0, np.log2(n))  # relative L2 error bound, grows like log N


def _rel(a, b):
    return np.linalg.norm(a - b) / np.linalg.norm(b)


def _simulator_repeats(backend, device, shape) -> bool:
    """On a simulator (Oclgrind's memory and race checks), reikna's (3, 64, 96) and (1, 31, 50) plans
    repeat the kernels of (16, 16) and (2, 33, 47) (powers of two; Bluestein for odd primes) at
    17 s of CI's time: skipped there, run on every real device."""
    return backend.name == "reikna" and device.info.is_simulator and tuple(shape) in ((3, 64, 96), (1, 31, 50))


@pytest.fixture(params=list(fft.BACKENDS))
def backend(request, device):
    why = fft.available_backends(device)[request.param]
    if why:
        require_or_skip(request.param, why)
    return fft.get_backend(device, request.param)


def _vkfft_refuses(backend, device, shape) -> bool:
    """VkFFT on a CPU runtime refuses lengths with a prime factor above 13 (31 here): it was wrong
    about every other run there. True (and the refusal checked) where it applies."""
    if backend.name != "vkfft" or not device.info.is_cpu or all(fft.largest_prime(n) <= 13 for n in shape[-2:]):
        return False
    x = cla.zeros(device.queue, shape, np.complex64)
    with pytest.raises(FFTError, match="prime factor above 13"):
        backend.fft2(x)
    return True


@pytest.mark.parametrize("shape", SHAPES)
def test_c2c_against_numpy(backend, device, shape):
    if _simulator_repeats(backend, device, shape):
        pytest.skip("the simulator checks these reikna kernels at the other shapes")
    if _vkfft_refuses(backend, device, shape):
        return
    rng = np.random.default_rng(1)
    x = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(np.complex64)
    xd = cla.to_device(device.queue, x)
    ref = np.fft.fft2(x.astype(np.complex128))
    assert _rel(backend.fft2(xd).get(), ref) < _tol(shape, x.dtype)
    refi = np.fft.ifft2(x.astype(np.complex128))
    assert _rel(backend.fft2(xd, inverse=True).get(), refi) < _tol(shape, x.dtype)
    backend.fft2(xd, xd)  # in place
    assert _rel(xd.get(), ref) < _tol(shape, x.dtype)


@pytest.mark.parametrize("shape", SHAPES)
def test_r2c_c2r_against_numpy(backend, device, shape):
    if _simulator_repeats(backend, device, shape):
        pytest.skip("the simulator checks these reikna kernels at the other shapes")
    if _vkfft_refuses(backend, device, shape):
        return
    rng = np.random.default_rng(2)
    x = rng.standard_normal(shape).astype(np.float32)
    xd = cla.to_device(device.queue, x)
    X = backend.rfft2(xd)
    ref = np.fft.rfft2(x.astype(np.float64))
    assert X.shape == ref.shape
    assert _rel(X.get(), ref) < _tol(shape, x.dtype)
    # odd widths: the width must be passed, irfft of the half spectrum alone loses a column
    back = backend.irfft2(X, shape[-1])
    assert back.shape == x.shape
    assert _rel(back.get(), x.astype(np.float64)) < _tol(shape, x.dtype)
    Xref = cla.to_device(device.queue, ref.astype(np.complex64))
    assert _rel(backend.irfft2(Xref, shape[-1]).get(), x.astype(np.float64)) < _tol(shape, x.dtype)


def test_parseval(backend, device):
    rng = np.random.default_rng(3)
    x = (rng.standard_normal((64, 80)) + 1j * rng.standard_normal((64, 80))).astype(np.complex64)
    X = backend.fft2(cla.to_device(device.queue, x)).get().astype(np.complex128)
    assert np.sum(np.abs(X) ** 2) / x.size == pytest.approx(np.sum(np.abs(x.astype(np.complex128)) ** 2), rel=1e-5)


@pytest.mark.slow
def test_float64_backends(device64):
    rng = np.random.default_rng(4)
    x = rng.standard_normal((2, 40, 60)) + 1j * rng.standard_normal((2, 40, 60))
    for name in _backends(device64):
        b = fft.get_backend(device64, name)
        y = b.fft2(cla.to_device(device64.queue, x)).get()
        assert y.dtype == np.complex128
        assert _rel(y, np.fft.fft2(x)) < _tol(x.shape, np.complex128), name
        xr = x.real.copy()
        back = b.irfft2(b.rfft2(cla.to_device(device64.queue, xr)), 60).get()
        assert _rel(back, xr) < _tol(x.shape, np.float64), name


def test_wrong_width_is_an_error(device):
    b = fft.get_backend(device, "host")
    X = cla.zeros(device.queue, (8, 5), np.complex64)
    with pytest.raises(FFTError, match="nx // 2 \\+ 1"):
        b.irfft2(X, 12)


def test_numpy_input_rejected(device):
    with pytest.raises(FFTError, match="pyopencl.array"):
        fft.get_backend(device, "host").fft2(np.zeros((4, 4), np.complex64))


# -- fft.cl helpers against a numpy float64 reference ---------------------------------------
def test_hermitian_expand_kernel(device):
    rng = np.random.default_rng(5)
    for ny, nx in [(6, 8), (5, 7), (1, 9)]:
        x = rng.standard_normal((2, ny, nx))
        half = np.fft.rfft2(x)
        full_ref = np.fft.fft2(x)
        hd = cla.to_device(device.queue, half.astype(np.complex64))
        zd = cla.empty(device.queue, (2, ny, nx), np.complex64)
        KernelFile(device, "fft.cl").get("hermitian_expand")((nx, ny, 2), None, hd, zd, ny, nx, nx // 2 + 1)
        np.testing.assert_allclose(zd.get(), full_ref, rtol=0, atol=1e-5 * np.abs(full_ref).max())


def test_crop_half_and_real_kernels(device):
    rng = np.random.default_rng(6)
    z = (rng.standard_normal((3, 7)) + 1j * rng.standard_normal((3, 7))).astype(np.complex64)
    zd = cla.to_device(device.queue, z)
    hd = cla.empty(device.queue, (3, 4), np.complex64)
    KernelFile(device, "fft.cl").get("crop_half")((4, 3), None, zd, hd, 7, 4)
    np.testing.assert_array_equal(hd.get(), z[:, :4])
    rd = cla.empty(device.queue, (3, 7), np.float32)
    KernelFile(device, "fft.cl").get("take_real")((21,), None, zd, rd)
    np.testing.assert_array_equal(rd.get(), z.real)


# -- sizes and choice -----------------------------------------------------------------------
def test_fast_sizes():
    assert fft.next_smooth(1036) == 1080 and fft.next_smooth(1384) == 1440
    assert fft.next_smooth(1031) == 1080 and fft.next_smooth(7) == 8
    assert fft.next_pow2(1036) == 2048 and fft.next_pow2(1024) == 1024
    assert fft.fast_shape((1036, 1384), "reikna") == (2048, 2048)
    assert fft.fast_shape((1036, 1384), "host") == (1080, 1440)
    for n in range(1, 400):
        m = fft.next_smooth(n)
        r = m
        for p in (2, 3, 5):
            while r % p == 0:
                r //= p
        assert r == 1 and m >= n
    with pytest.raises(FFTError):
        fft.fast_len(10, "nope")


def test_choice_is_measured_then_cached(device):
    c1 = fft_choice.choose_backend(device, (64, 96), np.complex64)
    assert c1.source == "measured" and c1.name in c1.times_ms
    # every usable backend is timed or named as not timed (reikna on a CPU device beside the host FFT)
    assert set(c1.times_ms) | set(c1.skipped) == set(_backends(device)) and not set(c1.times_ms) & set(c1.skipped)
    if device.info.is_cpu and "host" in _backends(device):
        assert "reikna" in c1.skipped and "reikna not timed" in c1.describe()
    assert c1.name == min(c1.times_ms, key=c1.times_ms.get)
    c2 = fft_choice.choose_backend(device, (64, 96), np.complex64)
    assert c2.source == "cache" and c2.name == c1.name
    assert c1.name in c2.describe()


def test_override_and_env(device, monkeypatch):
    c = fft_choice.choose_backend(device, (32, 32), override="reikna")
    assert c.source == "override" and c.name == "reikna"
    monkeypatch.setenv("FOCALSWEEP_FFT", "reikna")
    assert fft_choice.choose_backend(device, (32, 32)).name == "reikna"
    with pytest.raises(FFTError, match="unknown FFT backend"):
        fft_choice.choose_backend(device, (32, 32), override="fftw")


def test_unavailable_override_is_an_error_not_a_fallback(device, monkeypatch):
    monkeypatch.setattr(fft.HostFFT, "unavailable_reason", staticmethod(lambda d: "pretend GPU"))
    device.memo.pop("fft_backends", None)
    try:
        with pytest.raises(FFTError, match="pretend GPU"):
            fft_choice.choose_backend(device, (32, 32), override="host")
    finally:
        device.memo.pop("fft_backends", None)


def test_transform_shape_pads_to_fast_size(device):
    c = fft_choice.choose_backend(device, (1036, 1384), override="host")
    assert c.transform_shape() == (1080, 1440)
    c = fft_choice.choose_backend(device, (1036, 1384), override="reikna")
    assert c.transform_shape() == (2048, 2048)


@pytest.mark.parametrize("shape", [(3, 24, 30), (2, 17, 13)])
def test_host_fft_writes_into_the_mapped_buffers_like_the_public_api(device, shape, monkeypatch):
    """The host backend's r2c / c2r through scipy's pocketfft binding with an output array (no copy)
    give scipy.fft's public results bit for bit, at both widths' parities; without the binding
    (monkeypatched away) the public path runs and agrees too."""
    if fft.HostFFT.unavailable_reason(device):
        pytest.skip("no host FFT on this device")
    assert fft.pocketfft_with_out() is not None  # the binding works with this scipy
    rng = np.random.default_rng(5)
    x = rng.standard_normal(shape).astype(np.float32)
    outs = []
    for pf in (fft.pocketfft_with_out(), None):
        be = fft.HostFFT(device)
        monkeypatch.setattr(be, "_pf", pf)
        X = be.rfft2(cla.to_device(device.queue, x))
        back = be.irfft2(X.copy(), shape[-1], destroy_input=True)
        outs.append((X.get(), back.get()))
    np.testing.assert_array_equal(outs[0][0], outs[1][0])
    np.testing.assert_array_equal(outs[0][1], outs[1][1])
    import scipy.fft

    np.testing.assert_array_equal(outs[0][0], scipy.fft.rfft2(x, workers=fft.HostFFT(device).workers))
