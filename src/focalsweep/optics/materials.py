"""Refractive index of lens materials (Sellmeier equations).

Fused silica: I. H. Malitson, "Interspecimen comparison of the refractive index of fused
silica", J. Opt. Soc. Am. 55, 1205 (1965), valid 0.21-3.71 um. N-BK7: Schott data sheet.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError


@dataclass(frozen=True)
class Sellmeier:
    """n^2(lambda) = 1 + sum_i B_i lambda^2 / (lambda^2 - C_i), lambda in um, C_i in um^2."""

    name: str
    B: tuple[float, float, float]
    C: tuple[float, float, float]
    valid_um: tuple[float, float]
    source: str

    def index(self, wavelength_nm):
        lam_um = np.asarray(wavelength_nm, dtype=np.float64) / 1000.0
        lo, hi = self.valid_um
        if np.any(lam_um < lo) or np.any(lam_um > hi):
            raise ConfigError(
                f"wavelength {wavelength_nm} nm is outside the {self.name} dispersion data "
                f"({lo * 1000:.0f}-{hi * 1000:.0f} nm); use a wavelength inside that range."
            )
        l2 = lam_um**2
        n2 = 1.0 + sum(b * l2 / (l2 - c) for b, c in zip(self.B, self.C))
        n = np.sqrt(n2)
        return float(n) if n.ndim == 0 else n


MATERIALS: dict[str, Sellmeier] = {
    "fused_silica": Sellmeier(
        "fused_silica",
        (0.6961663, 0.4079426, 0.8974794),
        (0.0684043**2, 0.1162414**2, 9.896161**2),
        (0.21, 3.71),
        "Malitson 1965",
    ),
    "n-bk7": Sellmeier(
        "n-bk7",
        (1.03961212, 0.231792344, 1.01046945),
        (0.00600069867, 0.0200179144, 103.560653),
        (0.3, 2.5),
        "Schott N-BK7 data sheet",
    ),
}


def material(name: str) -> Sellmeier:
    try:
        return MATERIALS[name.lower()]
    except KeyError:
        raise ConfigError(
            f"unknown material {name!r}; known materials: {', '.join(sorted(MATERIALS))}."
        ) from None


def refractive_index(name: str, wavelength_nm):
    """Refractive index of material *name* at *wavelength_nm* (scalar or array)."""
    return material(name).index(wavelength_nm)
