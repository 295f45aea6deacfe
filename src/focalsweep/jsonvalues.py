"""Values as strict JSON holds them (sidecars and records that other programs read)."""

from __future__ import annotations

import math
import os

import numpy as np


def json_safe(v):
    """*v* with non-finite floats as null (a bare NaN is not JSON: strict readers refuse the file),
    numpy scalars and arrays as numbers and lists, paths as text, and anything else as its text
    (as ``json.dumps(default=str)`` wrote it before)."""
    if isinstance(v, dict):
        return {str(k): json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [json_safe(x) for x in v]
    if isinstance(v, np.ndarray):
        return json_safe(v.tolist())
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, (str, int, float, bool)) or v is None:
        return v
    if isinstance(v, os.PathLike):
        return os.fspath(v)
    return str(v)
