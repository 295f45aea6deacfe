"""The one sensor model of simulated captures: shot and read noise, then counts.

Used by the scene simulator (``scene/simulate.py``) and by the simulated camera of the capture
layer (``capture/sim_camera.py``), so a simulated capture and a simulated bench frame of the same signal
have the same statistics.
"""

from __future__ import annotations

import numpy as np


def shot_and_read_noise(signal: np.ndarray, full_well_e: float, read_noise_e: float, rng: np.random.Generator) -> np.ndarray:
    """``signal`` in [0, 1] of full well -> the same scale with Poisson shot noise on
    ``signal * full_well_e`` electrons plus Gaussian read noise of ``read_noise_e`` electrons."""
    electrons = rng.poisson(np.clip(signal, 0, None) * full_well_e) + read_noise_e * rng.standard_normal(np.shape(signal))
    return electrons / full_well_e


def gaussian_noise(signal: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    return signal + sigma * rng.standard_normal(np.shape(signal))


def to_counts(signal: np.ndarray, bits: int, black_level: int, hot=None) -> np.ndarray:
    """``signal`` (1 = full scale) -> uint16 counts with ``black_level`` offset, clipped to the
    ``bits``-bit range; ``hot``: pixel indices (as for ``a[hot]``) stuck at the top count."""
    white = 2 ** int(bits) - 1
    counts = signal * (white - black_level) + black_level
    if hot is not None:
        counts[hot] = white
    return np.clip(np.rint(counts), 0, white).astype(np.uint16)
