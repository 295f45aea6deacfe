"""What a scene's image files must be: light (finite, >= 0, in [0, 1]) and, for a layer, an alpha
of its image's shape (scene TOML ``[[layers]]``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ..solve.checks import scale_hint


def check_radiance(img: np.ndarray, what: str) -> None:
    """A scene's image is light: finite, >= 0, floats in [0, 1] (integer images are scaled by their
    type's maximum before); anything else is a ConfigError that says how to fix it."""
    if not np.isfinite(img).all():
        bad = int((~np.isfinite(img)).sum())
        raise ConfigError(f"{what} holds {bad} non-finite value(s) (NaN or inf); replace them (e.g. np.nan_to_num) first.")
    top, bottom = float(img.max(initial=0.0)), float(img.min(initial=0.0))
    if top > 2.0:
        raise ConfigError(f"{what}: values reach {top:g}; scene images are floats in [0, 1] (or integer images)" + scale_hint(top))
    if bottom < -1e-3:  # resampling round-off aside
        raise ConfigError(f"{what}: values go down to {bottom:g}; a scene's light is >= 0 (rescale it to [0, 1], "
                          "or clip at 0).")


def load_alpha(spec: str, base_dir: str, shape: tuple[int, int]) -> np.ndarray:
    """A layer's alpha (.npy, H x W in [0, 1]) at the layer image's *shape* (resized with it where the
    image was resized; a different aspect is refused)."""
    p = Path(spec) if Path(spec).is_absolute() else Path(base_dir) / spec
    if not p.is_file():
        raise ConfigError(f"layer alpha {p} does not exist.")
    try:
        a = np.load(p, allow_pickle=False).astype(np.float64)
    except (OSError, ValueError, TypeError) as exc:
        raise ConfigError(f"layer alpha {p} is not a numeric .npy array ({exc}); save one with np.save.") from None
    if a.ndim != 2:
        raise ConfigError(f"layer alpha {p} has shape {a.shape}; give an H x W array.")
    if not np.isfinite(a).all() or a.min() < 0 or a.max() > 1:
        raise ConfigError(f"layer alpha {p} must be finite and in [0, 1] (0: transparent, 1: opaque).")
    if a.shape != tuple(shape):
        if abs(a.shape[1] / a.shape[0] - shape[1] / shape[0]) > 0.02 * shape[1] / shape[0]:
            raise ConfigError(f"layer alpha {p} has shape {a.shape}, its image {shape[0]} x {shape[1]}: give an alpha "
                              "of the image's shape.")
        from skimage import transform

        a = np.clip(transform.resize(a, shape, anti_aliasing=True), 0, 1)
    return a
