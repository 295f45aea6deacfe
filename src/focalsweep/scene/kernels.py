"""Render kernels that hold the light: an accurate core window inside a wide one (the halo).

What the optics did and what a user deconvolves with are separate choices. A capture is rendered
with the light that reaches each pixel (render.two_scale_kernels): the core table's entries (at
the scene's accuracy) replace the centre of a wide table's, which holds the halo; both are
fractions of the light entering the aperture, and what reaches no window is missing. The wide
table of a radial optic takes the core's settings (it is cheap); a 2D optic's takes the fast
preset with a pupil of at least 1024 samples, whose zero-padded FFT path makes wide windows
affordable (its 2.1 % error lands in the halo only).
"""

from __future__ import annotations

import numpy as np

from ..psf.builder import TableBuilder
from ..psf.settings import PSFSettings, preset
from ..psf.spectrum import channel_spectra
from .render import two_scale_kernels


def radial_path(optic, settings: PSFSettings) -> bool:
    """Whether the engine takes the radial path for this optic and these settings."""
    return optic.rotationally_symmetric and settings.method != "2d"


def wide_settings(optic, settings: PSFSettings) -> PSFSettings:
    """The settings of a wide (halo) table for this optic, given the core's."""
    if radial_path(optic, settings):
        return settings
    return preset("fast", pupil_n=max(1024, settings.pupil_n), precision=settings.precision)


def wide_builder(optic, *, channels: str, spectrum: str, sweep_mm, pitch_um: float, window_px: int,
                 settings: PSFSettings, device=None) -> TableBuilder:
    """A TableBuilder for the wide window of ``optic`` (``wide_settings``)."""
    st = wide_settings(optic, settings)
    return TableBuilder(optic, spectra=channel_spectra(channels, spectrum, st.wavelength_samples), sweep_mm=sweep_mm,
                        pitch_um=pitch_um, window_px=window_px, settings=st, device=device)


def render_kernels(core, wide, k: int) -> np.ndarray:
    """The absolute render kernels of depth index k from a core and a wide table of one optic."""
    return two_scale_kernels(core.psf[:, k], core.energy()[:, k], wide.psf[:, k], wide.energy()[:, k])
