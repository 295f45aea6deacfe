"""Scenes: the plan is held to the work done; Eq. 2 rendering; capture files."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from focalsweep.cli import app
from focalsweep.errors import ConfigError
from focalsweep.io import read_capture, write_image
from focalsweep.psf import engine as psf_engine
from focalsweep.scene.plan import make_plan
from focalsweep.scene.render import blur
from focalsweep.scene.scene import Layer, Noise, Scene, SensorSpec, load_scene, scene_from_dict
from focalsweep.scene.simulate import Simulator, _smear

BASE = dict(image="skimage:astronaut", rows=48, lens="tri-focal", accuracy="fast", window_px=16)


def test_constant_depth_mono_needs_one_entry_per_channel(tmp_path, monkeypatch):
    for channels, n in (("mono", 1), ("rgb", 3)):
        monkeypatch.setenv("FOCALSWEEP_CACHE_DIR", str(tmp_path / channels))  # its own cache: nothing cached
        sc = Scene(**BASE, channels=channels, depth_m=2.7, halo="none")
        sim = Simulator(sc)
        img, meta = sim.run()
        assert len(sim.plan.psf_entries) == n
        assert sim.propagated == n
        assert img.shape == ((48, 48) if channels == "mono" else (48, 48, 3))


def test_no_noise_draws_no_random_numbers(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("a random generator was created for a noiseless scene")

    monkeypatch.setattr(np.random, "default_rng", boom)
    sim = Simulator(Scene(**BASE, depth_m=3.1, halo="none"))
    img, _ = sim.run()
    assert sim.random_draws == 0 and not sim.plan.noise
    assert all(name != "noise" for name, _ in sim.plan.stages)


def test_depths_already_in_the_table_trigger_no_propagation(monkeypatch):
    from focalsweep.psf.table import PSFTable

    psf = np.zeros((3, 2, 16, 16))
    psf[:, :, 8, 8] = 1.0
    table = PSFTable(psf, np.array([1.7, 4.2]), "rgb", {})

    def boom(*a, **k):
        raise AssertionError("propagated although the table has the entry")

    monkeypatch.setattr(psf_engine.PSFEngine, "entry", boom)
    sim = Simulator(Scene(**BASE, depth_m=4.2, halo="none"), table=table)
    img, _ = sim.run()
    assert sim.propagated == 0
    assert "0 to propagate, 3 already available" in sim.plan.explain()
    # a delta PSF: the capture is the scene itself
    from focalsweep.scene.scene import load_image

    np.testing.assert_allclose(img, load_image("skimage:astronaut", ".", 48), atol=1e-9)


def test_layers_occlude(tmp_path):
    H = W = 48
    near = np.zeros((H, W, 3))
    near[..., 0] = 1.0  # red
    far = np.zeros((H, W, 3))
    far[..., 2] = 1.0  # blue
    alpha = np.zeros((H, W))
    alpha[:, : W // 2] = 1.0
    np.save(tmp_path / "near.npy", near)
    np.save(tmp_path / "far.npy", far)
    np.save(tmp_path / "alpha.npy", alpha)
    sc = Scene(image="near.npy", lens="ideal", accuracy="fast", window_px=32, halo="none", base_dir=str(tmp_path),
               layers=(Layer("far.npy", None, 9.0), Layer("near.npy", "alpha.npy", 1.5)))
    sim = Simulator(sc)
    img, _ = sim.run()
    assert sim.plan.depths_m == [9.0, 1.5]
    left, right = img[:, :10], img[:, -10:]
    assert left[..., 0].mean() > 0.95 and left[..., 2].mean() < 0.05  # the near layer hides the far one
    assert right[..., 2].mean() > 0.95 and right[..., 0].mean() < 0.05
    load = dict(sim.plan.stages)["load"]  # the plan names the layers' images, not the scene's unused image
    assert "far.npy" in load and "near.npy (alpha alpha.npy)" in load, load
    sc2 = Scene(lens="ideal", accuracy="fast", window_px=32, halo="none", base_dir=str(tmp_path),
                layers=(Layer("far.npy", None, 9.0), Layer("near.npy", "alpha.npy", 1.5)))
    assert "astronaut" not in dict(make_plan(sc2, None).stages)["load"]
    np.save(tmp_path / "small.npy", far[:24])
    sc3 = Scene(lens="ideal", accuracy="fast", window_px=32, halo="none", base_dir=str(tmp_path),
                layers=(Layer("far.npy", None, 9.0), Layer("small.npy", None, 1.5)))
    with pytest.raises(ConfigError, match="same size"):
        Simulator(sc3).run()


def test_depth_map_is_binned(tmp_path):
    dm = np.full((48, 48), 9.0)
    dm[:, :24] = 1.5
    np.save(tmp_path / "d.npy", dm)
    sc = Scene(**{**BASE, "lens": "ideal"}, depth_map="d.npy", depth_bins=4, base_dir=str(tmp_path))
    plan = make_plan(sc, dm)
    assert sorted(plan.depths_m) == pytest.approx([1.5, 9.0])


def test_poisson_noise_statistics():
    raw = {**BASE, "lens": "ideal", "flat_field": False}  # the light as it falls: counts of electrons
    sc = Scene(**raw, depth_m=3.0, noise=Noise("poisson", full_well_e=1000.0, read_noise_e=0.0, seed=3))
    a, _ = Simulator(sc).run()
    b, _ = Simulator(Scene(**raw, depth_m=3.0)).run()
    diff = a - b
    assert abs(diff.mean()) < 2e-3
    # shot noise: variance = signal / full well
    assert np.var(diff) == pytest.approx(np.mean(b) / 1000.0, rel=0.1)


def test_tilt_shift_smears_along_the_shift():
    p = np.zeros((15, 15))
    p[7, 7] = 1
    s = _smear(p, (0.0, 4.0))
    assert s.sum() == pytest.approx(1.0)  # nothing reached the window's edge: no light lost
    assert (s[7] > 0).sum() >= 5 and (s[:, 7] > 0).sum() == 1


def test_raw_capture_roundtrip(tmp_path):
    sc = Scene(**{**BASE, "lens": "ideal"}, depth_m=3.0,
               sensor=SensorSpec(cfa="RGGB", bit_depth=12, black_level=64))
    raw, meta = Simulator(sc).run()
    assert raw.dtype == np.uint16 and raw.ndim == 2 and raw.max() <= 4095 and meta["cfa"] == "RGGB"
    write_image(tmp_path / "c.tif", raw, meta, preview=False)
    img, m2 = read_capture(tmp_path / "c.tif")
    ref, _ = Simulator(Scene(**{**BASE, "lens": "ideal"}, depth_m=3.0)).run()
    assert img.shape == ref.shape and m2["demosaiced"] == "bilinear"
    assert np.abs(img - ref).mean() < 0.03  # bilinear demosaicing + 12-bit quantization


def test_bad_scenes(tmp_path):
    with pytest.raises(ConfigError, match="exactly one"):
        Scene(**BASE)
    with pytest.raises(ConfigError, match="exactly one"):
        Scene(**BASE, depth_m=2.0, depth_map="x.npy")
    with pytest.raises(ConfigError, match="unknown scene key"):
        scene_from_dict({**BASE, "depth_m": 2.0, "colour": 1})
    with pytest.raises(ConfigError, match=r"\[noise\]: kind"):
        Scene(**BASE, depth_m=2.0, noise=Noise("speckle"))
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['sigmaa'\] in \[noise\]"):
        scene_from_dict({**BASE, "depth_m": 2.0, "noise": {"sigmaa": 1}})
    (tmp_path / "s.toml").write_text("image = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scene(tmp_path / "s.toml")


def test_cli_simulate_explain_and_run(tmp_path):
    (tmp_path / "s.toml").write_text(
        'image = "skimage:coffee"\nrows = 40\nlens = "ideal"\naccuracy = "fast"\nwindow_px = 8\ndepth_m = 2.0\n'
        '[noise]\nkind = "gaussian"\nsigma = 0.005\n'
    )
    runner = CliRunner()
    res = runner.invoke(app, ["simulate", str(tmp_path / "s.toml"), "--explain"])
    assert res.exit_code == 0 and "noise: Gaussian sigma 0.005" in res.output
    assert not (tmp_path / "captures").exists()
    res = runner.invoke(app, ["simulate", str(tmp_path / "s.toml"), "--out", str(tmp_path / "caps")])
    assert res.exit_code == 0, res.output
    img, meta = read_capture(tmp_path / "caps" / "s.tif")
    assert img.shape[0] == 40 and meta["noise"]["kind"] == "gaussian" and meta["simulated"]


@pytest.mark.parametrize("n", [5, 6])
def test_blur_centre_matches_the_solver(n):
    import scipy.fft as sf

    from focalsweep.solve.boundary import psf_to_otf

    img = np.zeros((12, 12))
    img[5, 6] = 1.0
    for pos in [(n // 2, n // 2), (n // 2, n // 2 + 1), (n // 2 - 1, n // 2)]:
        k = np.zeros((n, n))
        k[pos] = 1.0
        via_solver = sf.irfft2(sf.rfft2(img) * psf_to_otf(k, (12, 12)), s=(12, 12))
        np.testing.assert_allclose(blur(img, k), via_solver, atol=1e-12)


def test_blur_keeps_size_and_energy():
    img = np.random.default_rng(0).random((20, 30, 3))
    k = np.ones((5, 4)) / 20
    out = blur(img, k)
    assert out.shape == img.shape
    assert out.mean() == pytest.approx(img.mean(), rel=0.05)


def test_the_render_keeps_the_light_the_optics_delivers():
    """Energy: the blurred scene's sum is the scene's sum times the kernel's energy (1 - energy
    outside), for a scene dark at its borders; nothing wraps around (a point beside the left
    border leaves the right border dark)."""
    from focalsweep.scene.render import absolute_kernels

    rng = np.random.default_rng(5)
    img = np.zeros((64, 80, 3))
    img[20:40, 30:50] = rng.random((20, 20, 3))
    psf = rng.random((3, 15, 15))
    outside = np.array([0.1, 0.2, 0.05])
    k = absolute_kernels(psf, outside)
    np.testing.assert_allclose(k.sum(axis=(-2, -1)), 1 - outside)
    out = blur(img, k, normalize=False)
    np.testing.assert_allclose(out.sum(axis=(0, 1)), img.sum(axis=(0, 1)) * (1 - outside), rtol=1e-10)
    pt = np.zeros((32, 40))
    pt[16, 1] = 1.0
    spread = blur(pt, np.ones((7, 7)) / 49)
    assert np.abs(spread[:, -10:]).max() < 1e-15 and spread.sum() > 0.5  # FFT round-off only


def test_a_capture_is_as_bright_as_the_table_says():
    """The simulator renders with the table's PSF times 1 - energy_outside: a delta PSF whose
    table says 25 % of the light misses the window gives 0.75 x the scene, and says so."""
    from focalsweep.psf.table import PSFTable
    from focalsweep.scene.scene import load_image

    psf = np.zeros((3, 1, 16, 16))
    psf[:, :, 8, 8] = 1.0
    table = PSFTable(psf, np.array([4.2]), "rgb", {"energy_outside": [[0.25]] * 3, "energy_lost": [[0.05]] * 3})
    img, meta = Simulator(Scene(**BASE, depth_m=4.2, halo="none", flat_field=False), table=table).run()
    np.testing.assert_allclose(img, 0.75 * load_image("skimage:astronaut", ".", 48), atol=1e-9)
    # the light that misses the sensor is the order model's (the lens's far orders), not the table's
    e = {x["channel"]: x for x in meta["energy"]}
    missed = max(0.25 - x["no_window"] for x in e.values())
    assert all(x["outside_window"] == 0.25 and 0.03 < x["no_window"] < 0.1 for x in e.values()), e
    assert any(f"render window misses up to {missed:.1%}" in w for w in meta["warnings"]), meta["warnings"]


def test_two_scale_kernels_keep_the_core_and_the_halo():
    from focalsweep.scene.render import absolute_kernels, two_scale_kernels

    rng = np.random.default_rng(7)
    core, wide = rng.random((3, 8, 8)), rng.random((3, 20, 20))
    k = two_scale_kernels(core, [0.5, 0.4, 0.3], wide, [0.1, 0.2, 0.05])
    a_core, a_wide = absolute_kernels(core, [0.5, 0.4, 0.3]), absolute_kernels(wide, [0.1, 0.2, 0.05])
    np.testing.assert_array_equal(k[:, 6:14, 6:14], a_core)  # centre pixel 10 = 6 + 8 // 2
    np.testing.assert_array_equal(k[:, :6], a_wide[:, :6])
    with pytest.raises(ConfigError, match="must hold the core"):
        two_scale_kernels(wide, [0.1] * 3, core, [0.1] * 3)


def test_a_halo_window_brings_back_the_light_a_small_window_misses():
    """window_px = 16 misses most of a defocused ideal lens's light; halo_window_px = 64 renders
    the same 16 px core inside a 64 px window that holds it, and the capture is brighter by what
    the wide window adds (the scene is uniform, so its mean is the kernel's energy)."""
    img_flat = np.full((40, 40, 3), 0.5)
    base = dict(image="flat.npy", lens="ideal", accuracy="fast", depth_m=1.5, channels="rgb", flat_field=False)
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        np.save(Path(d) / "flat.npy", img_flat)
        small = Simulator(Scene(**base, window_px=16, halo="none", base_dir=d))
        a, ma = small.run()
        wide = Simulator(Scene(**base, window_px=16, halo_window_px=64, base_dir=d))
        b, mb = wide.run()
    def kept(meta):  # the light in the render kernel per channel, in r, g, b order
        e = {x["channel"]: 1 - x["outside_window"] for x in meta["energy"]}
        return np.array([e[c] for c in "rgb"])

    e_small, e_wide = kept(ma), kept(mb)
    assert (e_wide > e_small + 0.1).all() and (e_wide > 0.99).all()
    np.testing.assert_allclose(a[15:25, 15:25].mean(axis=(0, 1)), 0.5 * e_small, rtol=1e-5)
    np.testing.assert_allclose(b[15:25, 15:25].mean(axis=(0, 1)), 0.5 * e_wide, rtol=1e-5)  # FFT round-off
    assert "warnings" in ma and "warnings" not in mb
    with pytest.raises(ConfigError, match="halo_window_px"):
        Scene(**base, window_px=16, halo_window_px=8)


def _bin(k, f):
    """(C, n f, n f) -> (C, n, n): the sum of each f x f block."""
    C, n = k.shape[0], k.shape[-1] // f
    return k.reshape(C, n, f, n, f).sum(axis=(2, 4))


def _radial_kernel(n, f, sigma_core, r_ring):
    """A fine (1, n f, n f) kernel, centre pixel at the centre of the middle block: a sharp core
    and a wide ring, summing to 0.9 (light missing, as a table's)."""
    N = n * f
    y, x = np.mgrid[:N, :N] - N // 2
    r = np.hypot(x, y)
    k = np.exp(-0.5 * (r / sigma_core) ** 2) + 0.02 * np.exp(-0.5 * ((r - r_ring) / 6.0) ** 2)
    return (0.9 * k / k.sum())[None]


def test_coarse_halo_kernels_keep_the_light():
    """A fine kernel split into its 15 px core and the same kernel binned 5 x 5 as the halo: the
    halo's light inside the core window is removed by the share of each block the window covers,
    so the two scales hold the fine kernel's light (to the partial blocks' uniform-share
    assumption), and ``fine()`` gives it back at the sensor pitch."""
    from focalsweep.scene.render import coarse_halo_kernels

    f, n, M = 5, 41, 15
    K = _radial_kernel(n, f, 1.5, 60.0)
    c0 = K.shape[-1] // 2
    core = K[:, c0 - M // 2:c0 + M - M // 2, c0 - M // 2:c0 + M - M // 2]
    halo = _bin(K, f)
    two = coarse_halo_kernels(core, [1 - core.sum()], halo, [1 - halo.sum()], f)
    assert abs(two.energy()[0] - K.sum()) < 2e-4 * K.sum()
    fine = two.fine()
    assert fine.shape == K.shape and abs(fine.sum() - two.energy()[0]) < 1e-12
    np.testing.assert_allclose(fine[:, c0 - M // 2:c0 + M - M // 2, c0 - M // 2:c0 + M - M // 2], core,
                               rtol=0, atol=1e-15)  # blocks inside the core window hold the core alone
    with pytest.raises(ConfigError, match="odd"):
        coarse_halo_kernels(core, [0.1], halo, [0.1], 4)


def test_coarse_halo_blur_conserves_light_and_matches_the_fine_blur():
    """The two-scale blur (the core at the sensor pitch, the halo on the image binned 5 x 5): a
    point's light is the kernel's energy, nothing wraps, and a scene that varies slowly against a
    block comes out as the fine blur with ``fine()`` does (within 1 % of its range)."""
    from focalsweep.scene.render import blur, coarse_halo_kernels

    f, n, M = 5, 21, 15
    K = _radial_kernel(n, f, 1.5, 30.0)
    c0 = K.shape[-1] // 2
    core = K[:, c0 - M // 2:c0 + M - M // 2, c0 - M // 2:c0 + M - M // 2]
    two = coarse_halo_kernels(core, [1 - core.sum()], _bin(K, f), [1 - _bin(K, f).sum()], f)
    img = np.zeros((300, 300))
    img[150, 150] = 1.0
    out = blur(img, two, normalize=False)
    assert abs(out.sum() - two.energy()[0]) < 1e-9 and np.abs(out[:20]).max() < 1e-15 and np.abs(out[:, :20]).max() < 1e-15
    yy, xx = np.mgrid[:200, :200]
    smooth = 0.5 + 0.3 * np.sin(xx / 23.0) * np.cos(yy / 31.0)
    a, b = blur(smooth, two, normalize=False), blur(smooth, two.fine()[0], normalize=False)
    assert np.abs(a - b).max() < 0.01 * (b.max() - b.min())


@pytest.mark.slow
def test_tri_focal_render_holds_the_light_every_order_lands_on_the_sensor(device):
    """The tri-focal lens's red and blue light (designed at 550 nm only) spreads far beyond any
    kernel a solver takes: its 96 px core misses more than 60 % of it. The render kernel (core
    plus the coarse halo out to the gs3 sensor's diagonal) holds the light every diffraction order
    lands within the diagonal (optics/orders.py: 94.5 / 95.5 / 92.9 %), whatever the halo's
    sampling: the fast preset's 1000 annuli lose 5-10 points of red and blue to the area
    average (the wave converges to the order model as the annuli shrink: 4000 halve the gap),
    and the render gives that light back."""
    from focalsweep.optics.designs import tri_focal
    from focalsweep.optics.sensor import SENSORS
    from focalsweep.psf.builder import TableBuilder
    from focalsweep.psf.optic import DOEOptic
    from focalsweep.psf.settings import preset
    from focalsweep.psf.spectrum import channel_spectra
    from focalsweep.scene.kernels import halo_builder, render_kernels, sensor_share

    optic, sweep = DOEOptic(tri_focal()), (50.75, 51.25)
    st = preset("fast")
    core = TableBuilder(optic, spectra=channel_spectra("rgb", "narrowband", st.wavelength_samples), sensor_range_mm=sweep,
                        pitch_um=6.45, window_px=96, settings=st, device=device, cache=False).table([3.0])
    halos = {}
    for annuli in (1000, 4000):
        hb = halo_builder(optic, channels="rgb", spectrum="narrowband", sensor_range_mm=sweep, pitch_um=6.45,
                          radius_mm=SENSORS["gs3"].diagonal_mm, settings=preset("fast", radial_annuli=annuli), device=device)
        hb.cache_dir = None
        halos[annuli] = hb.table([3.0])
    halo = halos[1000]
    assert (halo.psf.shape[-1] // 2) * hb.pitch_um * 1e-3 >= SENSORS["gs3"].diagonal_mm
    k = render_kernels(core, halo, 0)
    orders = np.array([sensor_share(optic.design, (s["wavelengths_nm"], s["weights"]), 3.0, sweep, pitch_um=6.45)
                       for s in halo.attrs["spectra"]])
    assert (core.energy()[[0, 2], 0] > 0.6).all()  # the core misses most of the red and blue light
    np.testing.assert_allclose(k.energy(), orders, atol=1e-4)  # the render holds what the orders land on the sensor
    assert (orders > 0.92).all() and (orders < 0.96).all(), orders
    gap = {a: orders - (1 - h.energy()[:, 0]) for a, h in halos.items()}
    assert (gap[1000][[0, 2]] > 0.04).all(), gap  # the coarse wave loses red and blue light ...
    assert (np.abs(gap[4000][[0, 2]]) < 0.6 * gap[1000][[0, 2]]).all(), gap  # ... that finer annuli find where the orders put it


def test_a_table_of_another_lens_or_sweep_is_not_reused(tmp_path, monkeypatch):
    """A table that records another lens, pitch or sensor range is this scene's in no entry: the
    entries are computed and the capture's metadata says why; a table recording none is used, noted."""
    from focalsweep.psf.optic import resolve_optic
    from focalsweep.psf.table import PSFTable

    psf = np.zeros((3, 1, 16, 16))
    psf[:, :, 8, 8] = 1.0
    mine = {"optic_hash": resolve_optic("tri-focal").content_hash, "pitch_um": 6.45, "sensor_range_mm": [50.75, 51.25]}
    for attrs, reused, note in ((mine, True, None),
                                ({**mine, "optic_hash": resolve_optic("novem-focal").content_hash}, False, "optic_hash"),
                                ({**mine, "sensor_range_mm": [50.0, 50.5]}, False, "sensor_range_mm"),
                                ({}, True, "records no lens")):
        monkeypatch.setenv("FOCALSWEEP_CACHE_DIR", str(tmp_path / str(len(attrs)) / str(hash(str(attrs)))))  # nothing cached
        sim = Simulator(Scene(**BASE, depth_m=4.2, halo="none"), table=PSFTable(psf, np.array([4.2]), "rgb", attrs))
        _, meta = sim.run()
        assert (sim.propagated == 0) == reused, attrs
        warn = " ".join(meta.get("warnings", []))
        assert (note is None and "PSF table" not in warn) or (note is not None and note in warn), (attrs, warn)


def test_by_default_a_capture_holds_the_light_that_reaches_the_sensor(tmp_path):
    """The default render (halo = "sensor", as every simulated capture of the package: the demo,
    the benches, the optimizer): the tri-focal lens's light beyond a 16 px core is rendered out to
    the sensor's diagonal, and the flat-field gain makes a white target white. The core alone
    (halo = "none") loses that light, and the capture says how much."""
    np.save(tmp_path / "white.npy", np.full((48, 48, 3), 0.5))
    base = dict(image="white.npy", lens="tri-focal", accuracy="fast", window_px=16, depth_m=3.0, base_dir=str(tmp_path))
    sim = Simulator(Scene(**base))
    img, meta = sim.run()
    kept = {e["channel"]: 1 - e["outside_window"] for e in meta["energy"]}
    core = Simulator(Scene(**base, halo="none", flat_field=False))
    raw, meta_core = core.run()
    kept_core = {e["channel"]: 1 - e["outside_window"] for e in meta_core["energy"]}
    for c, ch in enumerate("rgb"):
        assert kept[ch] > kept_core[ch] + (0.2 if ch in "rb" else 0.05)  # red and blue spread far beyond 16 px
        assert meta["flat_field_gain"][c] == pytest.approx(1 / kept[ch])
        assert img[20:28, 20:28, c].mean() == pytest.approx(0.5, abs=1e-6)  # a white target comes out white
        assert raw[20:28, 20:28, c].mean() == pytest.approx(0.5 * kept_core[ch], rel=1e-6)
    assert "halo of" in meta["render"] and "flat-field" in meta["render"]
    assert any('render the halo (halo = "sensor")' in w for w in meta_core["warnings"])
    with pytest.raises(ConfigError, match="halo"):
        Scene(**base, halo="far")


@pytest.mark.slow
@pytest.mark.parametrize("accuracy", ["fast", "default"])
def test_a_novem_focal_point_puts_its_far_orders_into_the_capture(tmp_path, accuracy):
    """A point through the novem-focal lens (a 2D lens, whose propagation holds 256 px), rendered
    with the defaults: the capture holds the light every order lands on the sensor, 11-27 % of
    it outside a 256 px box (the far orders' veil, optics/orders.py), and what the capture lacks
    is the light that misses the sensor (``no_window``), the same at every preset to 1 point."""
    n = 3501  # the veil reaches 1730 px: the mirror-extended border stays out of its reach
    img = np.zeros((n, n, 3))
    img[n // 2, n // 2] = 1.0
    np.save(tmp_path / "point.npy", img)
    sim = Simulator(Scene(image="point.npy", lens="novem-focal", accuracy=accuracy, depth_m=3.0, flat_field=False,
                          base_dir=str(tmp_path)))
    out, meta = sim.run()
    c = n // 2
    box = out[c - 128:c + 128, c - 128:c + 128].sum(axis=(0, 1))
    total = out.sum(axis=(0, 1))
    e = {x["channel"]: x for x in meta["energy"]}
    held = np.array([1 - e[ch]["outside_window"] for ch in "rgb"])
    missed = np.array([e[ch]["no_window"] for ch in "rgb"])
    np.testing.assert_allclose(total, held, rtol=1e-6)
    share = 1 - box / total
    assert (share > 0.09).all() and (share < 0.29).all(), share
    np.testing.assert_allclose(held + missed, 1.0, atol=1e-4)  # nothing else is lost (the halo grid vs the order model's square)
    assert (missed > 0.03).all() and (missed < 0.09).all(), missed
    assert "warnings" not in meta or not any("misses up to" in w for w in meta["warnings"])
