"""What the PSF engine propagates through: a lens's phase at any point and wavelength.

``DOEOptic`` wraps a :class:`~focalsweep.optics.doe.LensDesign` (phase from the quantized
height map with the material's dispersion: phi = 2 pi (n(lambda) - 1) h / lambda). ``IdealLens``
is a perfect thin lens (phase -k (sqrt(r^2 + f^2) - f), which focuses a point at infinity
exactly at f). Both have a circular aperture.

``equivalent_psi(psi, lam_nm, at_nm)``: the psi = 1/u + 1/d at wavelength ``at_nm`` whose paraxial
pupil phase pi r^2 (psi - P(lambda)) / lambda equals that of ``psi`` at ``lam_nm`` (P: the optic's
power). A diffractive lens's power grows with lambda (every order of every zone), so psi scales
with the wavelength; an achromatic lens keeps P. The shared PSF path uses it to integrate a
channel's spectrum while propagating at a few wavelengths (psf/quadrature.py): what is left is the
change of the zone efficiencies across a bin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..optics.doe import LensDesign


@dataclass(frozen=True)
class IdealLens:
    focal_length_mm: float = 50.0
    aperture_diameter_mm: float = 8.0
    name: str = "ideal"

    @property
    def aperture_radius_mm(self) -> float:
        return self.aperture_diameter_mm / 2

    rotationally_symmetric = True

    def lens_base(self, x_mm, y_mm):
        """The wavelength-independent part of the phase: the sag sqrt(r^2 + f^2) - f, mm."""
        r2 = np.asarray(x_mm) ** 2 + np.asarray(y_mm) ** 2
        f = self.focal_length_mm
        return r2 / (np.sqrt(r2 + f * f) + f)

    def phase_from_base(self, base, wavelength_nm: float):
        return -2 * math.pi / (wavelength_nm * 1e-6) * base

    def phase_rad(self, x_mm, y_mm, wavelength_nm: float):
        return self.phase_from_base(self.lens_base(x_mm, y_mm), wavelength_nm)

    def finest_feature_um(self) -> float:
        return math.inf

    def focal_lengths_mm(self, wavelength_nm: float) -> list[float]:
        """The focal length at a wavelength (an achromatic thin lens: the same at every one)."""
        return [self.focal_length_mm]

    def equivalent_psi(self, psi, lam_nm, at_nm):
        P = 1.0 / self.focal_length_mm
        return P + (psi - P) * (np.asarray(at_nm) / np.asarray(lam_nm))

    @property
    def content_hash(self) -> str:
        return f"ideal-f{self.focal_length_mm:g}-D{self.aperture_diameter_mm:g}"


@dataclass(frozen=True)
class DOEOptic:
    design: LensDesign

    @property
    def name(self) -> str:
        return self.design.name

    @property
    def aperture_radius_mm(self) -> float:
        return self.design.aperture_radius_mm

    @property
    def rotationally_symmetric(self) -> bool:
        f = self.design.fusion
        regions_share = len(set(f.focus_of_region())) == len(f.focus_of_region())
        return f.scheme == "rings" or (f.n_sectors == 1 and regions_share)

    def height_um(self, x_mm, y_mm):
        return self.design.height_um(x_mm, y_mm)

    def lens_base(self, x_mm, y_mm):
        """The wavelength-independent part of the phase: the glass height, um."""
        return self.height_um(x_mm, y_mm)

    def phase_from_base(self, base, wavelength_nm: float):
        n = self.design.index(wavelength_nm)
        return 2 * math.pi * (n - 1) * base * 1e-3 / (wavelength_nm * 1e-6)

    def phase_rad(self, x_mm, y_mm, wavelength_nm: float):
        return self.phase_from_base(self.lens_base(x_mm, y_mm), wavelength_nm)

    def finest_feature_um(self) -> float:
        return self.design.fabrication_report()["finest_level_um"]

    def focal_lengths_mm(self, wavelength_nm: float) -> list[float]:
        """Each focus's first-order focal length at a wavelength: f0 lambda0 / lambda (a diffractive
        lens's power grows with the wavelength)."""
        return [fc.focal_length_mm * fc.design_wavelength_nm / float(wavelength_nm) for fc in self.design.foci]

    def equivalent_psi(self, psi, lam_nm, at_nm):
        return psi * (np.asarray(at_nm) / np.asarray(lam_nm))

    @property
    def content_hash(self) -> str:
        return self.design.content_hash


def as_optic(obj):
    if isinstance(obj, LensDesign):
        return DOEOptic(obj)
    return obj


def resolve_optic(spec: str):
    """'ideal' (50 mm, 8 mm aperture), a built-in design name, or a design TOML."""
    if spec == "ideal":
        return IdealLens(50.0, 8.0)
    from ..optics.designs import resolve_design

    return DOEOptic(resolve_design(spec))
