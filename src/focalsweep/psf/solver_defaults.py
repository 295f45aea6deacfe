"""Deconvolution settings tuned per lens, carried by the lens's PSF tables.

One cross-channel weight cannot serve every lens: the tri-focal lens focuses green sharply and
spreads red and blue (their core kernels hold 17-25 % of the light), the novem-focal lens treats
the channels alike. ``bench/solver_defaults.py`` (optimize/solver_tuning.py) renders dead-leaves
captures (synthetic images no result here is reported on) through each built-in lens with the
physical render, deconvolves them over a grid of cross-channel references and weights, and records
the best in ``solver_defaults.json``, keyed by the optic's content hash. A table computed for such
a lens carries them (attribute ``solver_defaults``); ``focalsweep reconstruct`` and the demo use
them where the user sets none, and say so. Other lenses get the solver's general defaults.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

DATA = Path(__file__).with_name("solver_defaults.json")
FORMAT = "focalsweep solver defaults"
KEYS = ("reference", "gamma", "reference_sharpness")  # the settings a lens's defaults may set


@lru_cache(maxsize=1)
def _all() -> dict:
    if not DATA.is_file():
        return {}
    doc = json.loads(DATA.read_text())
    return doc.get("lenses", {}) if doc.get("format") == FORMAT else {}


def tuned_for(optic_hash: str | None) -> dict | None:
    """The tuned settings of the optic with this content hash (``reference``, ``gamma``,
    ``reference_sharpness``, and ``tuned_on``: how they were chosen), or None for a lens nobody
    tuned."""
    if not optic_hash:
        return None
    entry = _all().get(str(optic_hash))
    return dict(entry) if entry else None


def solver_settings(defaults: dict | None) -> dict:
    """The solver keywords of a table's ``solver_defaults`` (empty without)."""
    if not isinstance(defaults, dict):
        return {}
    return {k: defaults[k] for k in KEYS if k in defaults}
