"""Halo-aware deconvolution: the solver's model holds the light the render knows."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from focalsweep.cli import app
from focalsweep.io import read_capture, write_image
from focalsweep.psf.table import PSFTable
from focalsweep.psf.tablefile import read_table, write_table
from focalsweep.scene.halo_solve import deconvolve_with_halo, halo_data
from focalsweep.scene.kernels import table_kernels
from focalsweep.scene.render import CoarseHaloKernels, blur, coarse_halo_kernels, flat_fielded_capture, split_kernels

runner = CliRunner()


def _kernels(f=5, M=15, H=41, ring_px=60.0, core_share=0.3):
    """A sharp core (M px) and a ring of light ring_px out (a defocused order), coarse at f: the
    shape of the tri-focal lens's red light, most of it outside the core."""
    y, x = np.mgrid[:M, :M] - M // 2
    core = np.exp(-0.5 * (x**2 + y**2) / 1.5**2)[None].repeat(3, 0)
    Y, X = (np.mgrid[:H, :H] - H // 2) * f
    ring = np.exp(-0.5 * ((np.hypot(X, Y) - ring_px) / 8.0) ** 2)[None].repeat(3, 0)
    outside = [1 - core_share] * 3
    return coarse_halo_kernels(core, outside, ring, [0.05] * 3, f)


def test_the_near_and_far_kernels_hold_the_light_of_the_kernels():
    k = _kernels()
    for near_px in (15, 64, 101):
        near, far = split_kernels(k, near_px)
        np.testing.assert_allclose(near.sum(axis=(-2, -1)) + far.energy(), k.energy(), rtol=1e-12)
        assert near.shape == (3, near_px, near_px)
    np.testing.assert_allclose(split_kernels(k, 101)[0], k.fine(101))
    wide = np.random.default_rng(0).random((3, 40, 40))
    near, far = split_kernels(wide, 16)
    np.testing.assert_allclose(near.sum() + far.sum(), wide.sum())
    assert split_kernels(wide, 64)[1] is None  # nothing beyond a window wider than the kernels


def test_the_model_explains_a_rendered_capture():
    """A noise-free flat-fielded capture rendered with core + halo: after the far light is
    subtracted, what remains is the image blurred by the normalized near kernels (the solver's
    forward model), far closer than the capture itself is; the far estimate from the capture's own
    low frequencies leaves a residual well below the halo's light."""
    rng = np.random.default_rng(4)
    img = np.clip(0.5 + 0.3 * blur(rng.standard_normal((96, 120, 3)), np.ones((5, 5)) / 25), 0, 1)
    k = _kernels()
    cap = flat_fielded_capture(img, k, 0.0, rng)
    y, near = halo_data(cap, k, near_px=101)
    want = blur(img, near)  # the model: the near kernels normalized
    inner = (slice(20, -20), slice(20, -20))
    err_model = np.abs(y - want)[inner].mean()
    err_capture = np.abs(cap - want)[inner].mean()
    assert err_model < 0.25 * err_capture, (err_model, err_capture)


def test_halo_aware_deconvolution_beats_the_core_alone(device):
    rng = np.random.default_rng(7)
    from focalsweep.optimize.verify import dead_leaves

    img = dead_leaves(80, seed=3)
    k = _kernels(ring_px=30.0)
    cap = flat_fielded_capture(img, k, 0.005, rng)
    from skimage.metrics import peak_signal_noise_ratio as psnr

    from focalsweep.solve import deconvolve

    core = k.core / k.core.sum(axis=(-2, -1), keepdims=True)
    plain = psnr(img, deconvolve(cap, core, channel_axis=-1, device=device, reference="none", iterations_tv=30), data_range=1)
    aware = psnr(img, deconvolve_with_halo(cap, k, near_px=101, device=device, reference="none", iterations_tv=30), data_range=1)
    assert aware > plain + 1.0, (plain, aware)


def test_a_table_carries_its_halo_through_the_file(tmp_path):
    rng = np.random.default_rng(1)
    halo = PSFTable(rng.random((3, 2, 11, 11)), [2.0, 5.0], "rgb",
                    {"pitch_um": 32.25, "energy_outside": [[0.1, 0.1]] * 3, "energy_lost": [[0.1, 0.1]] * 3})
    t = PSFTable(rng.random((3, 2, 15, 15)), [2.0, 5.0], "rgb", {"pitch_um": 6.45, "energy_outside": [[0.5, 0.6]] * 3}, halo)
    write_table(tmp_path / "t.h5", t)
    back = read_table(tmp_path / "t.h5")
    assert back.halo is not None and back.halo.attr("pitch_um") == 32.25
    np.testing.assert_allclose(back.halo.psf, halo.psf, rtol=1e-6)
    np.testing.assert_allclose(back.halo.energy(), halo.energy())
    k = table_kernels(back, 5.0)
    assert isinstance(k, CoarseHaloKernels) and k.factor == 5
    np.testing.assert_allclose(k.core.sum(axis=(-2, -1)), 0.4, rtol=1e-6)  # the core's share of the light at 5 m
    with pytest.raises(Exception, match="halo"):
        PSFTable(t.psf, [2.0, 5.0], "rgb", {}, PSFTable(halo.psf[:, :1], [2.0], "rgb", {}))
    assert table_kernels(PSFTable(t.psf, [2.0, 5.0], "rgb", {})) is None


def test_psf_writes_the_halo_and_reconstruct_uses_it_unless_told_not_to(tmp_path):
    res = runner.invoke(app, ["psf", "ideal", "--depths-m", "2", "--sensor-range-mm", "50.0:50.2", "--channels", "mono",
                              "--accuracy", "fast", "--window", "9", "--out", str(tmp_path / "t.h5")])
    assert res.exit_code == 0, res.output
    assert "halo:" in res.output
    t = read_table(tmp_path / "t.h5")
    assert t.halo is not None and t.halo.attr("pitch_um") > t.attr("pitch_um")
    write_image(tmp_path / "caps" / "c.tif", np.random.default_rng(2).random((40, 48)), {"sensor": "gs3"}, preview=False)
    args = ["reconstruct", str(tmp_path / "caps"), "--psf", str(tmp_path / "t.h5"), "--iterations-tv", "3", "--no-cross"]
    res = runner.invoke(app, args + ["--out", str(tmp_path / "a")])
    assert res.exit_code == 0, res.output
    assert "halo-aware" in res.output
    # the window's energy warnings are moot where the halo holds that light (they once filled the terminal)
    assert "misses the 9 px window" not in res.output, res.output
    _, meta = read_capture(tmp_path / "a" / "c-recon.tif")
    assert "halo-aware" in meta["halo"]
    res = runner.invoke(app, args + ["--out", str(tmp_path / "b"), "--no-halo"])
    assert res.exit_code == 0, res.output
    assert "misses the 9 px window" in res.output  # deconvolved without the halo: said
    _, meta = read_capture(tmp_path / "b" / "c-recon.tif")
    assert "halo" not in meta
    res = runner.invoke(app, ["psf", "ideal", "--depths-m", "2", "--sensor-range-mm", "50.0:50.2", "--channels", "mono",
                              "--accuracy", "fast", "--window", "9", "--no-halo", "--out", str(tmp_path / "n.h5")])
    assert res.exit_code == 0 and read_table(tmp_path / "n.h5").halo is None


def test_the_notebook_table_gets_the_same_halo_as_the_command():
    """fs.psf_table(..., halo=True) attaches the halo `focalsweep psf` computes (pipeline.attach_halo)."""
    import focalsweep as fs

    kw = dict(channels="mono", accuracy="fast", window_px=9, cache=False)
    t = fs.psf_table("ideal", [2.0], (50.0, 50.2), halo=True, **kw)
    assert t.halo is not None and t.halo.psf.shape[:2] == (1, 1) and t.halo.attr("pitch_um") == pytest.approx(5 * 6.45)
    assert fs.psf_table("ideal", [2.0], (50.0, 50.2), **kw).halo is None
