"""Sensors: pixel pitch, colour filter arrays (Bayer mosaics) and demosaicing."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.ndimage as ndi

from ..errors import ConfigError

PATTERNS = ("RGGB", "BGGR", "GRBG", "GBRG")
_INDEX = {"R": 0, "G": 1, "B": 2}


@dataclass(frozen=True)
class Sensor:
    name: str
    width_px: int
    height_px: int
    pixel_pitch_um: float
    cfa: str | None = "RGGB"
    bit_depth: int = 12

    @property
    def diagonal_mm(self) -> float:
        """Corner to corner: light a point sends farther reaches the sensor from no point of the field of view."""
        return float(np.hypot(self.width_px, self.height_px) * self.pixel_pitch_um * 1e-3)


SENSORS = {
    # PointGrey GS3-14S5C: the paper's camera
    "gs3": Sensor("gs3", 1384, 1036, 6.45, "RGGB", 12),
    # the paper's synthetic studies
    "synthetic": Sensor("synthetic", 1384, 1036, 5.0, None, 16),
}
DEFAULT_SENSOR = "gs3"  # the paper's camera: the sensor a table or a render assumes when none is named


def diagonal_at_pitch_mm(pitch_um: float, sensor: str | None = None) -> float:
    """The diagonal of ``sensor``'s pixel array (default DEFAULT_SENSOR; a name not in SENSORS
    takes it too) at ``pitch_um``: the half-width beyond which a point anywhere in the field of
    view sends no light onto the sensor."""
    s = SENSORS.get(sensor or DEFAULT_SENSOR, SENSORS[DEFAULT_SENSOR])
    return s.diagonal_mm * pitch_um / s.pixel_pitch_um


def cfa_masks(shape, pattern: str) -> np.ndarray:
    """(3, H, W) 0/1 masks of the R, G, B sites of a 2x2 Bayer *pattern*."""
    pattern = pattern.upper()
    if pattern not in PATTERNS:
        raise ConfigError(f"unknown CFA pattern {pattern!r}; use one of {', '.join(PATTERNS)}.")
    H, W = shape
    m = np.zeros((3, H, W), dtype=np.float64)
    for k, ch in enumerate(pattern):
        dy, dx = divmod(k, 2)
        m[_INDEX[ch], dy::2, dx::2] = 1.0
    return m


def mosaic(rgb: np.ndarray, pattern: str) -> np.ndarray:
    """H x W x 3 -> H x W raw mosaic."""
    masks = cfa_masks(rgb.shape[:2], pattern)
    return np.einsum("chw,hwc->hw", masks, rgb)


def demosaic_bilinear(raw: np.ndarray, pattern: str) -> np.ndarray:
    """Bilinear demosaicing (normalized convolution): H x W raw -> H x W x 3."""
    masks = cfa_masks(raw.shape, pattern)
    k = np.array([[0.25, 0.5, 0.25], [0.5, 1.0, 0.5], [0.25, 0.5, 0.25]])
    out = np.empty(raw.shape + (3,))
    for c in range(3):
        num = ndi.convolve(raw * masks[c], k, mode="mirror")
        den = ndi.convolve(masks[c], k, mode="mirror")
        out[..., c] = num / den
    return out
