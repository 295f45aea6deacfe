"""The image-free lens merit (optimize/merit.py): its closed form against a Monte Carlo of the
reconstruction it models, and the orderings it must get right."""

from __future__ import annotations

import numpy as np
import pytest

from focalsweep.errors import ConfigError
from focalsweep.optimize.merit import _otf, lens_merit, natural_spectrum, wiener_mse
from focalsweep.psf.table import PSFTable


def gaussian(s, n=15, total=1.0):
    y, x = np.mgrid[:n, :n] - n // 2
    k = np.exp(-(x**2 + y**2) / (2 * s * s))
    return k / k.sum() * total


def test_the_closed_form_is_the_expected_error_of_the_reconstruction():
    """Parseval: draw images with the natural spectrum, blur with K_d, add noise, filter with the
    Wiener filter of the mean kernel: the mean squared error over draws matches the formula."""
    n, sigma = 64, 0.01
    S = natural_spectrum((n, n))
    kernels = np.stack([gaussian(1.0), gaussian(2.0) * 0.9])  # the second loses 10 % of its light
    expect = wiener_mse(kernels, sigma=sigma, grid=n)
    rng = np.random.default_rng(0)
    base = kernels.mean(axis=0)
    base /= base.sum()
    Kb = _otf(base, (n, n))
    W = np.conj(Kb) * S / (np.abs(Kb) ** 2 * S + sigma**2 * n * n)
    got = np.zeros(2)
    draws = 200
    for _ in range(draws):
        z = (rng.standard_normal(S.shape) + 1j * rng.standard_normal(S.shape)) / np.sqrt(2)
        img = np.fft.irfft2(np.sqrt(S) * z, s=(n, n))
        for d, k in enumerate(kernels):
            b = np.fft.irfft2(np.fft.rfft2(img) * _otf(k, (n, n)), s=(n, n)) + sigma * rng.standard_normal((n, n))
            rec = np.fft.irfft2(np.fft.rfft2(b) * W, s=(n, n))
            got[d] += np.mean((rec - img) ** 2) / draws
    np.testing.assert_allclose(got, expect, rtol=0.08)
    assert np.var(img) == pytest.approx(0.05, rel=0.5)  # the spectrum's scale: a photograph's variance


def test_merit_orders_blur_noise_and_lost_light():
    sig = 0.005
    m = [wiener_mse(gaussian(s)[None], sigma=sig, grid=64)[0] for s in (0.5, 1.0, 2.0, 4.0)]
    assert all(a < b for a, b in zip(m, m[1:]))  # wider blur: larger error
    assert wiener_mse(gaussian(1.0)[None], sigma=0.02, grid=64)[0] > m[1]  # more noise: larger error
    assert wiener_mse(gaussian(1.0, total=0.5)[None], sigma=sig, grid=64)[0] > m[1]  # half the light lost
    # depth variation: kernels that differ from the mean the filter is built from cost error
    same = wiener_mse(np.stack([gaussian(1.5)] * 3), sigma=sig, grid=64).mean()
    varied = wiener_mse(np.stack([gaussian(0.8), gaussian(1.5), gaussian(2.6)]), sigma=sig, grid=64).mean()
    assert varied > same


def test_lens_merit_of_a_table():
    C, D = 3, 3
    psf = np.stack([np.stack([gaussian(s) for s in (1.0, 1.2, 1.4)])] * C)
    t = PSFTable(psf, np.array([1.5, 3.0, 9.0]), "rgb", {"energy_outside": [[0.0] * D] * C})
    lossy = PSFTable(psf, np.array([1.5, 3.0, 9.0]), "rgb", {"energy_outside": [[0.3] * D] * C})
    a, b = lens_merit(t), lens_merit(lossy)
    assert a["merit_db"] > b["merit_db"] > 0 and len(a["per_depth_db"]) == C and len(a["per_depth_db"][0]) == D
    assert lens_merit(t, over="worst")["merit_db"] <= a["merit_db"]
    assert a["depth_spread_db"] > 0
    with pytest.raises(ConfigError, match="over must be"):
        lens_merit(t, over="median")
    with pytest.raises(ConfigError, match="sigma"):
        wiener_mse(psf[0], sigma=0.0)
    with pytest.raises(ConfigError, match="grid"):
        wiener_mse(psf[0], sigma=0.01, grid=8)


def test_the_joint_merit_is_the_per_channel_one_without_correlation_and_borrows_with_it():
    from focalsweep.optimize.merit import joint_wiener_mse

    sharp, blurred = gaussian(0.7), gaussian(3.0)
    k = np.stack([np.stack([blurred, blurred]), np.stack([sharp, sharp]), np.stack([blurred, blurred])])  # (C, D, h, w)
    alone = np.stack([wiener_mse(k[c], sigma=0.005, grid=64) for c in range(3)])
    np.testing.assert_allclose(joint_wiener_mse(k, sigma=0.005, rho=0.0, grid=64), alone, rtol=1e-9)
    joint = joint_wiener_mse(k, sigma=0.005, rho=0.9, grid=64)
    assert (joint[[0, 2]] < 0.8 * alone[[0, 2]]).all()  # the blurred channels borrow the sharp one's detail
