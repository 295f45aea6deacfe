"""The paper's Fig. 2 claim as PSFs: green-channel swept PSFs per depth for one Fresnel lens and
the tri-focal lens, each with a 0.8 mm and a 0.5 mm sweep (``psf --plot`` draws them with
``metrics.plot_cross_sections`` and measures them with ``metrics.depth_variation``)."""

from __future__ import annotations

import numpy as np

from ..optics.designs import single_fresnel, tri_focal
from .engine import PSFEngine
from .optic import DOEOptic
from .settings import PSFSettings
from .spectrum import channel_spectra


def fig2_panels(*, depths_m, pitch_um: float, window_px: int = 48, centre_mm: float = 51.0) -> list[tuple]:
    """[(title, depths, psfs[depth, y, x])] for the four lens x sweep combinations of Fig. 2,
    sweeps centred on ``centre_mm``."""
    g = channel_spectra("g", "narrowband", 3)[0]
    st = PSFSettings(method="radial", radial_annuli=1500, oversample=2)
    panels = []
    for name, design in (("Fresnel lens", single_fresnel(50.0, 550.0)), ("tri-focal", tri_focal())):
        eng = PSFEngine(DOEOptic(design), settings=st)
        for sweep in (0.8, 0.5):
            s = (centre_mm - sweep / 2, centre_mm + sweep / 2)
            psfs = np.stack([eng.entry(g, d, s, pitch_um=pitch_um, window_px=window_px).psf for d in depths_m])
            panels.append((f"{name}, {sweep} mm sweep", list(depths_m), psfs))
    return panels
