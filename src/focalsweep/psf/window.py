"""Choosing a table's window by the light it holds.

A table's pixels are integrals over each pixel (psf/engine.py), so a centred crop of a wide table
is exactly the table a smaller window would have given: ``crop`` makes it, with the energy
outside recomputed. ``window_holding`` finds the smallest window that holds ``target`` of the
light that reaches any window (1 - energy_lost) for every channel and depth; ``focalsweep psf
--window auto`` computes the table once at ``--max-window`` and crops it there.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..errors import ConfigError
from .table import PSFTable, energy_warnings


def _held_all(table: PSFTable) -> np.ndarray:
    """(W, C, D): the light in every centred crop w = 1..W, as a fraction of the light entering the
    aperture, from one summed-area table (each crop's sum in four reads)."""
    if table.attr("energy_outside") is None:
        raise ConfigError("the table does not record energy_outside: make it with `focalsweep psf`.")
    W = table.psf.shape[-1]
    p = table.psf / table.psf.sum(axis=(-2, -1), keepdims=True)
    S = np.zeros(p.shape[:2] + (W + 1, W + 1))
    S[..., 1:, 1:] = p.cumsum(axis=-2).cumsum(axis=-1)
    w = np.arange(1, W + 1)
    o = W // 2 - w // 2
    e = o + w
    crops = S[..., e, e] - S[..., o, e] - S[..., e, o] + S[..., o, o]  # (C, D, W)
    return np.moveaxis(crops, -1, 0) * (1.0 - table.energy())


def crop(table: PSFTable, window_px: int) -> PSFTable:
    """The table a centred window_px window would have given (its energy outside recomputed)."""
    W = table.psf.shape[-1]
    if not 1 <= window_px <= W:
        raise ConfigError(f"a crop to {window_px} px must fit the table's {W} px window.")
    o = W // 2 - window_px // 2
    p = table.psf[..., o:o + window_px, o:o + window_px]
    outside = 1.0 - _held_all(table)[window_px - 1]
    attrs = {**table.attrs, "window_px": int(window_px), "energy_outside": outside.tolist(), "cropped_from_px": int(W)}
    spectra = table.attr("spectra") or [{"channel": c} for c in table.channels]
    attrs["energy_warnings"] = energy_warnings(spectra, outside, table.energy("energy_lost"), int(window_px))
    return PSFTable(p / p.sum(axis=(-2, -1), keepdims=True), table.depth_m, table.channels, attrs)


def window_holding(table: PSFTable, target: float = 0.995) -> tuple[int, float]:
    """(the smallest window holding ``target`` of the light that reaches any window, for every
    channel and depth, or the table's own if none does; the worst fraction that window holds)."""
    if not 0 < target <= 1:
        raise ConfigError(f"the energy target must be in (0, 1], got {target}.")
    frac = (_held_all(table) / (1.0 - table.energy("energy_lost"))).min(axis=(1, 2))  # worst entry per window
    ok = np.nonzero(frac >= target)[0]
    i = int(ok[0]) if ok.size else len(frac) - 1
    return i + 1, float(frac[i])


@dataclass(frozen=True)
class WindowChoice:
    """The window an energy target chose (pipeline.build_table): ``px``, the worst share ``held``
    of the light that reaches any window, the ``target``, and the window it was ``computed_at_px``."""

    px: int
    held: float
    target: float
    computed_at_px: int

    def as_dict(self) -> dict:
        return asdict(self)
