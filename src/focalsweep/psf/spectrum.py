"""Channel spectra: the sensor response Q_c(lambda) times the illuminant, as wavelength samples.

``narrowband``: a Gaussian of ``fwhm_nm`` (10 nm, the paper's case) around each channel's
centre wavelength (640 / 550 / 460 nm for r / g / b). ``broadband``: Bayer-like response curves
(Gaussians centred at 600 / 540 / 465 nm, FWHM 90 / 85 / 70 nm) over 400-700 nm under a flat
illuminant. The number of samples per channel is an accuracy knob. Samples are the midpoints of
equal-width bins over the support and the weights sum to 1 per channel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError

CENTRES_NM = {"r": 640.0, "g": 550.0, "b": 460.0}
BAYER_NM = {"r": (600.0, 90.0), "g": (540.0, 85.0), "b": (465.0, 70.0)}


@dataclass(frozen=True)
class ChannelSpectrum:
    channel: str
    wavelengths_nm: tuple[float, ...]
    weights: tuple[float, ...]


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
            c = centres[ch]
            if samples == 1:
                lam = np.array([c])
                w = np.array([1.0])
            else:
                half = 1.5 * fwhm_nm  # +-1.5 FWHM holds 99.96 % of a Gaussian
                edges = np.linspace(c - half, c + half, samples + 1)
                lam = 0.5 * (edges[1:] + edges[:-1])
                w = _gauss(lam, c, fwhm_nm)
        elif kind == "broadband":
            c, fw = BAYER_NM[ch]
            edges = np.linspace(400.0, 700.0, samples + 1)
            lam = 0.5 * (edges[1:] + edges[:-1])
            w = _gauss(lam, c, fw)
        else:
            raise ConfigError(f"unknown spectrum {kind!r}; use narrowband or broadband.")
        w = w / w.sum()
        out.append(ChannelSpectrum(ch, tuple(float(v) for v in lam), tuple(float(v) for v in w)))
    return out
