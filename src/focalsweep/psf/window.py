"""Choosing a table's window by the light it holds.

A table's pixels are integrals over each pixel (psf/engine.py), so a centred crop of a wide table
is exactly the table a smaller window would have given: ``crop`` makes it, with the energy
outside recomputed. ``window_holding`` finds the smallest window that holds ``target`` of the
light that reaches any window (1 - energy_lost) for every channel and depth; ``focalsweep psf
--window auto`` computes the table once at ``--max-window`` and crops it there.
"""

from __future__ import annotations

import json

import numpy as np

from ..errors import ConfigError
from .table import PSFTable, energy_warnings


def _attr(table: PSFTable, key: str) -> np.ndarray:
    v = table.attrs.get(key)
    if v is None:
        raise ConfigError(f"the table has no {key!r} attribute: make it with focalsweep 0.1 or later (focalsweep psf).")
    return np.asarray(json.loads(v) if isinstance(v, str) else v, dtype=float)


def _held(table: PSFTable, window_px: int) -> np.ndarray:
    """(C, D) light in the centred window_px crop, as a fraction of the light entering the aperture."""
    W = table.psf.shape[-1]
    o = W // 2 - window_px // 2
    keep = 1.0 - _attr(table, "energy_outside")
    return table.psf[..., o:o + window_px, o:o + window_px].sum(axis=(-2, -1)) / table.psf.sum(axis=(-2, -1)) * keep


def crop(table: PSFTable, window_px: int) -> PSFTable:
    """The table a centred window_px window would have given (its energy outside recomputed)."""
    W = table.psf.shape[-1]
    if not 1 <= window_px <= W:
        raise ConfigError(f"a crop to {window_px} px must fit the table's {W} px window.")
    o = W // 2 - window_px // 2
    p = table.psf[..., o:o + window_px, o:o + window_px]
    held = _held(table, window_px)
    psf = p / p.sum(axis=(-2, -1), keepdims=True)
    outside = 1.0 - held
    attrs = {**table.attrs, "window_px": int(window_px), "energy_outside": outside.tolist(), "cropped_from_px": int(W)}
    spectra = attrs.get("spectra")
    spectra = json.loads(spectra) if isinstance(spectra, str) else (spectra or [{"channel": c} for c in table.channels])
    attrs["energy_warnings"] = energy_warnings(spectra, outside, _attr(table, "energy_lost"), int(window_px))
    return PSFTable(psf, table.depth_m, table.channels, attrs)


def window_holding(table: PSFTable, target: float = 0.995) -> tuple[int, float]:
    """(the smallest window holding ``target`` of the light that reaches any window, for every
    channel and depth, or the table's own if none does; the worst fraction that window holds)."""
    if not 0 < target <= 1:
        raise ConfigError(f"the energy target must be in (0, 1], got {target}.")
    W = table.psf.shape[-1]
    reachable = 1.0 - _attr(table, "energy_lost")
    for w in range(1, W + 1):
        frac = float((_held(table, w) / reachable).min())
        if frac >= target:
            return w, frac
    return W, float((_held(table, W) / reachable).min())
