"""The sampling a PSF computation needs, against what its settings give: errors refuse, notes warn."""

from __future__ import annotations

import math

import numpy as np

from ..errors import ConfigError
from .settings import PSFSettings
from .spectrum import ChannelSpectrum


def check_sampling(optic, settings: PSFSettings, spectrum: ChannelSpectrum, depths_m, sweep_mm,
                   window_px: int, pitch_um: float, method: str) -> list[str]:
    """Sampling the engine needs, against what the settings give: errors raise, warnings return."""
    R = optic.aperture_radius_mm
    lam_min = min(spectrum.wavelengths_nm) * 1e-6
    d = np.atleast_1d(sweep_mm).astype(float)
    d_ref = float(d.mean())
    u = np.array([np.inf if not math.isfinite(x) else x * 1e3 for x in depths_m])
    P = np.concatenate([1 / uu + 1 / d for uu in u])
    dP = np.abs(P - 1 / d_ref).max()
    notes = []
    # residual defocus chirp at the rim must be sampled (2D: per pupil sample; radial: per annulus)
    step = (2 * R / settings.pupil_n) if method == "2d" else (R / settings.radial_annuli)
    f_loc = R * dP / lam_min  # cycles / mm
    if f_loc * step > 0.5:
        raise ConfigError(
            f"the pupil sampling ({step * 1e3:.2f} um) cannot follow the defocus chirp at the rim "
            f"({f_loc:.1f} cycles/mm needs <= {0.5 / f_loc * 1e3:.2f} um): raise "
            f"{'pupil_n' if method == '2d' else 'radial_annuli'} or narrow the depth/sweep range."
        )
    if method == "2d":
        # the window must fit inside one period of the sampled pupil's spectrum
        x_alias = lam_min * d.min() / (2 * step)
        half_window = window_px * pitch_um * 1e-3 / 2 * math.sqrt(2)
        if half_window > x_alias:
            raise ConfigError(
                f"the sensor window ({half_window:.3f} mm half-diagonal) exceeds the alias-free field "
                f"of a {settings.pupil_n}-sample pupil ({x_alias:.3f} mm): raise pupil_n or shrink the window."
            )
    sub = step / settings.subsamples * 1e3
    feat = optic.finest_feature_um()
    if math.isfinite(feat) and sub > feat:
        notes.append(
            f"sub-samples of {sub:.2f} um do not resolve the finest level ({feat:.2f} um); the "
            "area average is then approximate (raise subsamples; see bench/psf.py for the error)."
        )
    # intensity must be sampled finer than its band limit lambda d / (2 R) per fine sample
    fine = pitch_um * 1e-3 / settings.oversample
    nyq = lam_min * d.min() / (4 * R)
    if fine > nyq * 2:
        notes.append(
            f"{settings.oversample} samples per {pitch_um} um pixel ({fine * 1e3:.2f} um) undersample the "
            f"intensity (band limit {nyq * 1e3:.2f} um); pixel integration is approximate (raise oversample)."
        )
    return notes
