"""Render kernels that hold the light: an accurate core window inside a wide one (the halo).

What the optics did and what a user deconvolves with are separate choices. A capture is rendered
with the light that reaches each pixel (render.two_scale_kernels): the core table's entries (at
the scene's accuracy) replace the centre of a wide table's, which holds the halo; both are
fractions of the light entering the aperture, and what reaches no window is missing. The wide
table of a radial optic takes the core's settings (it is cheap); a 2D optic's takes the fast
preset with a pupil of at least 1024 samples, whose zero-padded FFT path makes wide windows
affordable (its 2.1 % error lands in the halo only).

A radial optic's halo can go further, coarsely sampled (``halo_builder``): pixels of 5 x 5 sensor
pixels out to the sensor's diagonal, beyond which a point anywhere in the field of view sends no
light onto the sensor; render.CoarseHaloKernels convolves it on the image binned by 5. The
tri-focal lens's red and blue light reaches that far: its orders -1 and 3 land in discs of about
two aperture radii (8 mm), the weaker orders beyond (|c_m|^2 falls only as 1 / m^2).
"""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError
from ..psf.builder import TableBuilder
from ..psf.settings import PSFSettings, preset
from ..psf.spectrum import channel_spectra
from .render import coarse_halo_kernels, two_scale_kernels


def radial_path(optic, settings: PSFSettings) -> bool:
    """Whether the engine takes the radial path for this optic and these settings."""
    return optic.rotationally_symmetric and settings.method != "2d"


def wide_settings(optic, settings: PSFSettings, *, pupil_n: int | None = None) -> PSFSettings:
    """The settings of a wide (halo) table for this optic, given the core's (``pupil_n``: the 2D
    pupil's samples, default at least 1024; the alias-free window scales with it, 256 px at 1024)."""
    if radial_path(optic, settings):
        return settings
    return preset("fast", pupil_n=pupil_n or max(1024, settings.pupil_n), precision=settings.precision)


def wide_builder(optic, *, channels: str, spectrum: str, sensor_range_mm, pitch_um: float, window_px: int,
                 settings: PSFSettings, device=None, pupil_n: int | None = None) -> TableBuilder:
    """A TableBuilder for the wide window of ``optic`` (``wide_settings``)."""
    st = wide_settings(optic, settings, pupil_n=pupil_n)
    return TableBuilder(optic, spectra=channel_spectra(channels, spectrum, st.wavelength_samples), sensor_range_mm=sensor_range_mm,
                        pitch_um=pitch_um, window_px=window_px, settings=st, device=device)


HALO_FACTOR = 5  # a coarse halo pixel is 5 x 5 sensor pixels


def halo_builder(optic, *, channels: str, spectrum: str, sensor_range_mm, pitch_um: float, radius_mm: float,
                 settings: PSFSettings, device=None, factor: int = HALO_FACTOR) -> TableBuilder:
    """A TableBuilder of the coarse halo of a radial optic: pixels ``factor`` (odd) times the
    sensor pitch, a square window of half-width ``radius_mm``: the sensor's diagonal, so that it
    holds all the light a point anywhere in the field of view sends onto the sensor (what lands
    farther reaches the sensor from no such point; the table's energy_outside minus energy_lost).
    Only the radial path reaches such windows cheaply (a 2D pupil would alias there)."""
    if not radial_path(optic, settings):
        raise ConfigError(f"{optic.name} takes the 2D path, whose pupil aliases beyond a few hundred pixels: "
                          "render its halo with a wide window at the sensor pitch (halo_window_px) instead.")
    if not (radius_mm > 0):
        raise ConfigError(f"the halo radius must be > 0 mm (the sensor's diagonal), got {radius_mm!r}.")
    n = int(np.ceil(radius_mm / (factor * pitch_um * 1e-3)))
    return TableBuilder(optic, spectra=channel_spectra(channels, spectrum, settings.wavelength_samples), sensor_range_mm=sensor_range_mm,
                        pitch_um=factor * pitch_um, window_px=2 * n + 1, settings=settings, device=device)


def render_kernels(core, wide, k: int):
    """The absolute render kernels of depth index k from a core and a wide table of one optic: a
    wide table at the core's pitch gives one array (render.two_scale_kernels), a coarser one (a
    whole odd multiple: halo_builder) gives render.CoarseHaloKernels."""
    pc, pw = core.attr("pitch_um"), wide.attr("pitch_um")
    ratio = 1.0 if pc is None or pw is None else pw / pc
    if abs(ratio - 1.0) < 1e-9:
        return two_scale_kernels(core.psf[:, k], core.energy()[:, k], wide.psf[:, k], wide.energy()[:, k])
    f = int(round(ratio))
    if abs(ratio - f) > 1e-6 or f % 2 == 0:
        raise ConfigError(f"a halo table at {pw} um does not tile the core's {pc} um pixels (an odd whole multiple is needed).")
    return coarse_halo_kernels(core.psf[:, k], core.energy()[:, k], wide.psf[:, k], wide.energy()[:, k], f)
