"""The order efficiencies a folded spectrum keeps, given back by the order model
(``PSFSettings.fold_efficiency``).

The shared grid folds each fine wavelength of a bin into the propagation at the bin's wavelength
(psf/quadrature.py): a diffractive lens's wavelength acts as a defocus, so every order lands where
it should (order m's power m lambda / (p lambda_r f) scales with lambda as the design order's
does). What the fold keeps from the bin's wavelength is each order's efficiency |c_m|^2, which
moves across a wide bin: three Bayer-like bins of 100 nm leave the tri-focal lens's blue 96 px
kernel 14-16 % too dark (relative L2 14-15 % against a 21-bin reference).

``fold_correction`` compares two order-by-order models of the same light (optics/orders.py): the
fine spectrum with its own efficiencies, and the fold's (each fine wavelength with its bin's
efficiencies), ring by ring around the centre at the sensor pitch, and returns their ratio per
pixel. Multiplied into a folded kernel it gives back the light the fold moved between orders.
Measured (docs/accuracy.md, bench/broadband.py): tri-focal, 1.5-9 m, r / g / b worst 0.40 / 0.27 /
1.78 % at 3 bins (from 1.73 / 0.77 / 15.10 %), 0.22 / 0.18 / 0.49 % at the default preset's 7, for
about 0.12 s per depth for three channels (the two models share where each order lands, and the far
orders, whose light at the window is the middle of a wide disc, are summed in closed form:
optics.orders.order_light_sets). What stays is the diffraction around the design focus, which the
geometric order model places only to within a ring.
"""

from __future__ import annotations

import numpy as np

GROUP_NM = 5.0  # the model's wavelength step: fine samples summed in groups of this width
MIN_EFFICIENCY = 1e-4  # the orders the comparison follows
SWEEP_SAMPLES = 3  # the model's sensor positions over the sweep


BROAD_NM = 100.0  # the correction applies to spectra wider than this (Bayer-like: 300 nm, at every bin count; a
# narrowband channel spans 30 nm, so its tables, even the fast preset's single bin, stay as propagated)


def broad_spectrum(spectrum) -> bool:
    """Whether ``spectrum`` spans enough wavelengths for the order efficiencies to move across its
    bins (Bayer-like channels, at any bin count: until 2026-12-25 only bins wider than 40 nm were
    corrected, and 9 bins of 33 nm left the novem-focal blue 2.1 % off where 7 corrected ones were
    1.3 %; corrected, 9 bins are 0.77 %). A narrowband channel (30 nm): never."""
    fine = np.asarray(spectrum.fine_nm, dtype=np.float64)
    return bool(spectrum.continuous and fine.size and fine.max() - fine.min() > BROAD_NM)


def _grouped(spectrum, bins_nm):
    """(wavelengths, weights, the bin wavelength each is folded into): the fine samples of
    ``spectrum`` summed in GROUP_NM groups that each stay in one bin (the nearest bin wavelength,
    the fold's rule: quadrature.fine_weights)."""
    fl = np.asarray(spectrum.fine_nm, dtype=np.float64)
    fw = np.asarray(spectrum.fine_weights, dtype=np.float64)
    lam = np.asarray(bins_nm, dtype=np.float64)
    owner = np.abs(fl[:, None] - lam[None, :]).argmin(axis=1)
    key = np.floor((fl - fl.min()) / GROUP_NM).astype(np.int64) * len(lam) + owner
    uniq, inv = np.unique(key, return_inverse=True)
    w = np.bincount(inv, fw)
    x = np.bincount(inv, fw * fl) / np.where(w > 0, w, 1.0)
    keep = w > 1e-9 * w.sum()
    return x[keep], w[keep] / w[keep].sum(), lam[(uniq % len(lam))[keep]]


def fold_correction(design, spectrum, bins_nm, depth_m: float, sensor_range_mm, *, pitch_um: float,
                    window_px: int) -> np.ndarray:
    """(window_px, window_px) factors that give a folded kernel of ``spectrum`` (a continuous
    ChannelSpectrum whose fine samples were folded into the propagated ``bins_nm``) each order's
    efficiency at its own wavelength: per one-pixel ring around the kernel's centre pixel, the order
    model's light at the fine wavelengths over the same with the bins' efficiencies (1 where the
    model puts none)."""
    from ..optics.orders import order_light_sets

    x, w, eff = _grouped(spectrum, bins_nm)
    p = pitch_um * 1e-3
    n = int(window_px)
    half = n // 2
    kw = {"radius_mm": (half + 1) * np.sqrt(2) * p, "bin_mm": p / 2, "sweep_samples": SWEEP_SAMPLES,
          "min_efficiency": MIN_EFFICIENCY}
    true, fold = order_light_sets(design, x, w, depth_m, sensor_range_mm, efficiency_sets=[None, eff], **kw)
    yy, xx = np.mgrid[:n, :n]
    ring = np.floor(np.hypot(yy - half, xx - half) + 0.5).astype(np.int64)  # ring k: radii k -+ 1/2 px
    # the model's radial bins are half a pixel: ring 0 is bin 0, ring k >= 1 bins 2k - 1 and 2k
    idx = np.concatenate([[0], 2 * np.arange(1, ring.max() + 2) - 1])
    t, f = (np.diff(np.concatenate([[0.0], np.cumsum(m.energy.sum(axis=1))])[idx]) for m in (true, fold))
    ratio = np.where(f > 1e-12, t / np.where(f > 1e-12, f, 1.0), 1.0)
    return ratio[ring]
