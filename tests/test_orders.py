"""The order-by-order model of a diffractive lens (optics/orders.py) against closed forms, and the
propagated PSFs against it."""

from __future__ import annotations

import numpy as np
import pytest

from focalsweep.optics.designs import single_fresnel, tri_focal
from focalsweep.optics.orders import PolarLight, order_efficiencies, order_light, phase_depth


@pytest.mark.parametrize("alpha,levels", [(1.0, 16), (0.85, 16), (6.0, 16), (1.3, 4), (2.0, 8)])
def test_the_orders_share_all_the_light(alpha, levels):
    """Parseval: a phase-only profile's orders carry all the light."""
    assert abs(order_efficiencies(alpha, levels, np.arange(-20000, 20001)).sum() - 1) < 3e-4  # the tail: ~ 1 / M


def test_the_design_order_has_the_staircase_efficiency():
    """At its design wavelength an L-level profile of p waves puts sinc^2(p / L) into order p
    (16 levels: 0.987 at 2 pi, 0.950 at 4 pi, the paper's; 0.615 at 12 pi) and nothing into the
    orders that are not p modulo L; a fine staircase tends to the blazed profile, sinc^2(alpha - m)."""
    for p, want in ((1, 0.987), (2, 0.950), (6, 0.615)):
        eff = order_efficiencies(float(p), 16, np.arange(-40, 41))
        assert abs(eff[40 + p] - want) < 1e-3 and abs(eff[40 + p] - np.sinc(p / 16) ** 2) < 1e-12
        others = [m for m in range(-40, 41) if (m - p) % 16]
        assert eff[[40 + m for m in others]].max() < 1e-20
    m = np.arange(-3, 5)
    np.testing.assert_allclose(order_efficiencies(0.85, 4096, m), np.sinc(0.85 - m) ** 2, rtol=1e-5)


def test_the_phase_depth_follows_the_dispersion():
    lens = tri_focal()
    fc = lens.foci[0]
    assert phase_depth(lens, fc, fc.design_wavelength_nm) == pytest.approx(lens.phase_order)
    a = phase_depth(lens, fc, 640.0)
    want = lens.phase_order * (lens.index(640.0) - 1) * 550.0 / ((lens.index(550.0) - 1) * 640.0)
    assert a == pytest.approx(want) and 0.8 < a / lens.phase_order < 0.9


def test_each_order_lands_where_a_thin_lens_puts_it():
    """A Fresnel lens (f = 50 mm at 550 nm, R = 4 mm, 2 pi), the sensor at 50 mm, a point at
    infinity, light of 600 nm: order m is a lens of power m 600 / (550 f), so its light fills a
    disc of R |1 - m 600 / 550| (order 0 the aperture's shadow, order -1 diverging into 2.09 R,
    order 2 converging and spreading again into 1.18 R), evenly (a quarter of it within half the
    radius), holding its efficiency; at 550 nm order 1 focuses on the sensor."""
    lens = single_fresnel(50.0, 550.0, phase_order=1)
    R, lam = lens.aperture_radius_mm, 600.0
    eff = dict(zip(range(-2, 4), order_efficiencies(phase_depth(lens, lens.foci[0], lam), lens.levels, range(-2, 4))))
    for m in (0, -1, 2):
        radius = R * abs(1 - m * lam / 550.0)
        pl = order_light(lens, [lam], [1.0], np.inf, 50.0, radius_mm=3 * R, bin_mm=0.002, orders=[m])
        assert pl.total == pytest.approx(eff[m], rel=1e-9) and eff[m] > 1e-3
        assert pl.within(radius * 1.001) == pytest.approx(eff[m], rel=1e-3)
        assert pl.within(radius * 0.99) < eff[m] * 0.99
        assert pl.within(radius / 2) == pytest.approx(eff[m] / 4, rel=1e-2)
    focus = order_light(lens, [550.0], [1.0], np.inf, 50.0, radius_mm=1.0, bin_mm=0.002, orders=[1])
    assert focus.within(0.02) == pytest.approx(np.sinc(1 / 16) ** 2, rel=1e-6)


def test_a_sweep_spreads_the_focus_over_the_sensor_positions():
    """Order 1 of a point at infinity focused at 50 mm, the sensor swept over 49.5-50.5 mm: the
    blur radius is R |1 - s / f|, at most R / 100, spread evenly in s."""
    lens = single_fresnel(50.0, 550.0, phase_order=1)
    pl = order_light(lens, [550.0], [1.0], np.inf, (49.5, 50.5), radius_mm=0.1, bin_mm=0.0005, orders=[1], sweep_samples=100)
    total = pl.within(0.1)
    assert pl.within(0.0401) / total == pytest.approx(1.0, abs=1e-9)
    assert pl.within(0.02) / total > 0.5  # half the positions blur less than 20 um


def test_a_sector_turns_where_its_order_inverts():
    """Two half-disc sectors, f = 50 mm (0-180 degrees) and 25 mm (180-360), the sensor at 50 mm,
    a point at infinity, the design wavelength: the first focuses, the second's design order
    converges at 25 mm and lands past it inverted (k = -1), in the upper half-plane, a half-disc
    of R holding its half of the aperture's light times sinc^2(1 / 16)."""
    from focalsweep.optics.doe import Focus, LensDesign
    from focalsweep.optics.fusion import Fusion

    lens = LensDesign(name="halves", foci=(Focus(50.0, 550.0), Focus(25.0, 550.0)), fusion=Fusion("sectors", n_sectors=2),
                      phase_order=1)
    pl = order_light(lens, [550.0], [1.0], np.inf, 50.0, radius_mm=6.0, bin_mm=0.01)
    eta = np.sinc(1 / 16) ** 2
    outer = pl.energy[pl.edges_mm[:-1] > 0.05]  # beyond the focus of the first half
    upper, lower = outer[:, :180].sum(), outer[:, 180:].sum()
    assert upper == pytest.approx(eta / 2, rel=2e-3) and lower < 1e-3, (upper, lower)
    assert pl.within(0.02) == pytest.approx(eta / 2, rel=1e-3)
    assert pl.within(lens.aperture_radius_mm * 1.001) == pytest.approx(eta, rel=1e-3)


def test_the_grid_holds_the_polar_light():
    lens = tri_focal()
    pl = order_light(lens, [640.0], [1.0], 3.0, (50.75, 51.25), radius_mm=16.0, bin_mm=0.016)
    assert isinstance(pl, PolarLight)
    g = pl.on_grid(2 * 347 + 1, 5 * 6.45e-3)
    assert pl.within(11.15) - 0.01 < g.sum() < pl.within(11.2 * np.sqrt(2)) + 1e-3
    np.testing.assert_allclose(g, g[::-1, ::-1], atol=2e-4 * g.max())  # a ring lens: symmetric


def test_the_propagated_core_holds_what_the_orders_put_there(device):
    """Wave optics against the order model: the tri-focal lens's 97 px window (the paper's sweep,
    3 m) holds, per channel, the light the orders land there, to 1 point; the red and blue
    design-order discs cover far more than the window, so most of their light is outside."""
    from focalsweep.psf.builder import TableBuilder
    from focalsweep.psf.optic import DOEOptic
    from focalsweep.psf.settings import preset
    from focalsweep.psf.spectrum import channel_spectra

    lens, sweep = tri_focal(), (50.75, 51.25)
    st = preset("fast")
    t = TableBuilder(DOEOptic(lens), spectra=channel_spectra("rgb", "narrowband", st.wavelength_samples),
                     sensor_range_mm=sweep, pitch_um=6.45, window_px=97, settings=st, device=device, cache=False).table([3.0])
    for c, sp in enumerate(t.attrs["spectra"]):
        pl = order_light(lens, sp["wavelengths_nm"], sp["weights"], 3.0, sweep, radius_mm=1.0, bin_mm=0.002)
        ray = pl.on_grid(97, 6.45e-3).sum()
        wave = 1 - t.energy()[c, 0]
        assert abs(wave - ray) < 0.01, (sp["channel"], wave, ray)
    assert (1 - t.energy()[[0, 2], 0] < 0.25).all()


def test_the_prefix_sum_binning_is_the_pairwise_binning():
    """_edge_bins (sorted terms and prefix sums per pupil bin) against binning every (term, edge)
    pair in turn, the way the model did until 2026-12-25: the same sums to rounding, for terms
    inside, across and beyond the pupil's edge, and the centre edge."""
    from focalsweep.optics.orders import N_PUPIL, _edge_bins

    rng = np.random.default_rng(7)
    c = np.concatenate([10 ** rng.uniform(-3, 3, 400), [0.0, 1e18, 2.5]])  # pupil bins per mm^2
    w = [rng.uniform(0, 1, c.size), rng.uniform(0, 1, c.size)]
    e2 = (np.arange(41) * 0.05) ** 2
    ref = []
    for wt in w:
        S = np.zeros((len(e2), N_PUPIL + 1))
        for ct, wc in zip(c, wt):
            x = np.minimum(e2 * ct, N_PUPIL)
            i = np.minimum(x.astype(np.int64), N_PUPIL - 1)
            f = x - i
            np.add.at(S, (np.arange(len(e2)), i), wc * (1 - f))
            np.add.at(S, (np.arange(len(e2)), i + 1), wc * f)
        ref.append(S)
    for got, want, wt in zip(_edge_bins(c, w, e2), ref, w):
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-10)  # prefix-sum differences: rounding near 1e-12
        np.testing.assert_allclose(got.sum(axis=1), wt.sum(), rtol=1e-12)  # every edge holds every term's light
