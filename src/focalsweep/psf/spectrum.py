"""Channel spectra: the sensor response Q_c(lambda) times the illuminant, as wavelength samples.

``narrowband``: a Gaussian of ``fwhm_nm`` (10 nm, the paper's case) around each channel's
centre wavelength (640 / 550 / 460 nm for r / g / b). ``broadband``: Bayer-like response curves
(Gaussians centred at 600 / 540 / 465 nm, FWHM 90 / 85 / 70 nm) over 400-700 nm under a flat
illuminant. The number of samples per channel is an accuracy knob. Samples are the midpoints of
equal-width bins over the support and the weights sum to 1 per channel.

Each spectrum also carries the same density on a fine grid (``FINE_STEP_NM``), every fine sample in
the bin of its nearest sample. The shared PSF path integrates over the fine samples while
propagating only at the bin samples: a diffractive lens's wavelength acts as a defocus, which it
folds into the psi grid (psf/quadrature.py, ``PSFSettings.fold_spectrum``). A spectrum given as
bare samples (no fine grid) is a sum of lines.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError

CENTRES_NM = {"r": 640.0, "g": 550.0, "b": 460.0}
FINE_STEP_NM = 0.1  # a tenth of a nanometre: at 550 nm and psi = 1/50 mm the fold moves psi by 3.6e-6 / mm per step
BAYER_NM = {"r": (600.0, 90.0), "g": (540.0, 85.0), "b": (465.0, 70.0)}


@dataclass(frozen=True)
class ChannelSpectrum:
    channel: str
    wavelengths_nm: tuple[float, ...]
    weights: tuple[float, ...]
    fine_nm: tuple[float, ...] = ()  # the density on a fine grid (sums to 1), or () for lines
    fine_weights: tuple[float, ...] = ()

    @property
    def continuous(self) -> bool:
        return len(self.fine_nm) > 0


def _gauss(lam, centre, fwhm):
    s = fwhm / (2 * np.sqrt(2 * np.log(2)))
    return np.exp(-0.5 * ((lam - centre) / s) ** 2)


def channel_spectra(channels: str = "rgb", kind: str = "narrowband", samples: int = 7,
                    fwhm_nm: float = 10.0, centres_nm: dict | None = None) -> list[ChannelSpectrum]:
    if samples < 1:
        raise ConfigError(f"wavelength samples must be >= 1, got {samples}.")
    out = []
    centres = {**CENTRES_NM, **(centres_nm or {})}
    for ch in channels:
        if ch not in CENTRES_NM:
            raise ConfigError(f"unknown channel {ch!r}; use r, g, b (or 'mono' = g).")
        if kind == "narrowband":
            c, fw = centres[ch], fwhm_nm
            half = 1.5 * fwhm_nm  # +-1.5 FWHM holds 99.96 % of a Gaussian
            lo, hi = c - half, c + half
        elif kind == "broadband":
            (c, fw), lo, hi = BAYER_NM[ch], 400.0, 700.0
        else:
            raise ConfigError(f"unknown spectrum {kind!r}; use narrowband or broadband.")
        if samples == 1 and kind == "narrowband":
            lam = np.array([c])
            w = np.array([1.0])
        else:
            edges = np.linspace(lo, hi, samples + 1)
            lam = 0.5 * (edges[1:] + edges[:-1])
            w = _gauss(lam, c, fw)
        w = w / w.sum()
        n_fine = max(1, int(round((hi - lo) / FINE_STEP_NM)))
        fe = np.linspace(lo, hi, n_fine + 1)
        fl = 0.5 * (fe[1:] + fe[:-1])
        fw_ = _gauss(fl, c, fw)
        fw_ = fw_ / fw_.sum()
        out.append(ChannelSpectrum(ch, tuple(float(v) for v in lam), tuple(float(v) for v in w),
                                   tuple(float(v) for v in fl), tuple(float(v) for v in fw_)))
    return out
